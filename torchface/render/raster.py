"""A small headless software renderer: z-buffered triangle rasterisation and Phong shading.

Pure torch (CPU or GPU), batched, no OpenGL context, no window: it serves the figures of the
demo and the report, the known-truth clips of the benchmarks and the face-mesh model's view
of a rig (the tracking preview has its own compiled renderer, :mod:`torchface.render.preview`,
since this one is too slow for every frame: docs/tracking.md, "Measurements and history").

Conventions: the rig's and the camera's are :mod:`torchface.geometry.camera`'s (``+y`` up,
``+z`` out of the face towards the viewer, ``+x`` the subject's left, so it appears on the right
of a frontal image; image sizes ``(W, H)``). Images are ``(H, W, 3)`` ``uint8``, row 0 at the
top. The cameras are :class:`~torchface.geometry.camera.PinholeCamera` (a pose and
intrinsics) and :class:`~torchface.geometry.camera.OrthographicCamera` (a front view, framed
by :func:`~torchface.geometry.camera.fit_camera`); both are importable from here too. Either
maps points to screen coordinates ``(u, v, depth)`` with ``camera.screen(points,
image_size)``, which :func:`rasterize` takes.

Example:
    >>> import torch
    >>> from torchface.render.raster import render_mesh
    >>> v = torch.tensor([[-1., -1, 0], [1, -1, 0], [0, 1, 0]])
    >>> img = render_mesh(v, torch.tensor([[0, 1, 2]]), image_size=(64, 64))
    >>> img.shape, img.dtype
    (torch.Size([64, 64, 3]), torch.uint8)
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch import Tensor

from torchface.geometry.camera import (
    OrthographicCamera,
    PinholeCamera,
    as_image_size,
    fit_camera,
)

__all__ = [
    "OrthographicCamera",  # from torchface.geometry.camera
    "PinholeCamera",  # from torchface.geometry.camera
    "fit_camera",  # from torchface.geometry.camera
    "Fragments",
    "rasterize",
    "vertex_normals",
    "render_mesh",
    "overlay",
    "draw_points",
]

DEFAULT_COLOR = (0.80, 0.66, 0.58)  # a neutral skin tone, linear 0..1
DEFAULT_BACKGROUND = (1.0, 1.0, 1.0)


@dataclass
class Fragments:
    """Rasteriser output for a batch of ``B`` images of ``H x W`` pixels.

    Attributes:
        face_ids: ``(B, H, W)`` int64 index of the visible triangle, ``-1`` for background.
        bary: ``(B, H, W, 3)`` barycentric coordinates of the pixel centre in that triangle
            (perspective-corrected for a pinhole camera; zeros on background).
        depth: ``(B, H, W)`` depth along the view (``-z`` of the camera frame, rig units);
            ``inf`` on background.
    """

    face_ids: Tensor
    bary: Tensor
    depth: Tensor
    extra: dict = field(default_factory=dict)

    @property
    def mask(self) -> Tensor:
        """``(B, H, W)`` bool: pixels covered by the mesh."""
        return self.face_ids >= 0


def _batched(vertices: Tensor) -> tuple[Tensor, bool]:
    if not isinstance(vertices, Tensor):
        vertices = torch.as_tensor(vertices)
    if not vertices.is_floating_point():
        vertices = vertices.float()
    if vertices.ndim == 2 and vertices.shape[-1] == 3:
        return vertices[None], False
    if vertices.ndim == 3 and vertices.shape[-1] == 3:
        return vertices, True
    raise ValueError(f"vertices must be (V, 3) or (B, V, 3), got {tuple(vertices.shape)}")


def vertex_normals(vertices: Tensor, faces: Tensor) -> Tensor:
    """Area-weighted unit vertex normals.

    Args:
        vertices: ``(..., V, 3)``.
        faces: ``(F, 3)`` int64, counter-clockwise seen from outside.

    Returns:
        ``(..., V, 3)`` unit normals (zero for vertices in no triangle).
    """
    v0, v1, v2 = (vertices[..., faces[:, i], :] for i in range(3))
    fn = torch.linalg.cross(v1 - v0, v2 - v0, dim=-1)  # length = 2 * area
    n = torch.zeros_like(vertices)
    for i in range(3):
        n.index_add_(-2, faces[:, i], fn)
    return torch.nn.functional.normalize(n, dim=-1, eps=1e-12)


def rasterize(
    screen: Tensor,
    faces: Tensor,
    image_size: int | tuple[int, int],
    *,
    perspective: bool = False,
) -> Fragments:
    """Z-buffer rasterisation of triangles already in screen space.

    Every triangle is expanded into the pixel centres of its bounding box, tested with edge
    functions, and the nearest one per pixel wins (``scatter_reduce`` ``amin``): all
    vectorised, no Python loop over triangles. Triangles are two-sided.

    Args:
        screen: ``(B, V, 3)`` (or ``(V, 3)``) ``u, v, depth`` from a camera's ``screen``.
        faces: ``(F, 3)`` int64 triangles.
        image_size: ``(W, H)`` (or an ``int``).
        perspective: interpolate barycentrics perspective-correctly (``depth`` must be the
            camera-frame depth, as :class:`PinholeCamera` gives).

    Returns:
        :class:`Fragments` with a batch dimension.
    """
    w, h = as_image_size(image_size)
    screen, _ = _batched(screen)
    faces = torch.as_tensor(faces, device=screen.device).long()
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"faces must be (F, 3), got {tuple(faces.shape)}")
    b, dev = screen.shape[0], screen.device
    face_ids = torch.full((b * h * w,), -1, dtype=torch.long, device=dev)
    bary_out = torch.zeros(b * h * w, 3, dtype=screen.dtype, device=dev)
    zbuf = torch.full((b * h * w,), math.inf, dtype=screen.dtype, device=dev)
    nf = faces.shape[0]
    if nf == 0:
        return Fragments(face_ids.view(b, h, w), bary_out.view(b, h, w, 3), zbuf.view(b, h, w))
    tri = screen.detach()[:, faces]  # (B, F, 3 corners, 3)
    tri = tri.reshape(b * nf, 3, 3)
    u, v, z = tri[..., 0], tri[..., 1], tri[..., 2]
    # pixel centres sit at integer + 0.5
    x0 = torch.ceil(u.amin(1) - 0.5).clamp(min=0).long()
    x1 = torch.floor(u.amax(1) - 0.5).clamp(max=w - 1).long()
    y0 = torch.ceil(v.amin(1) - 0.5).clamp(min=0).long()
    y1 = torch.floor(v.amax(1) - 0.5).clamp(max=h - 1).long()
    area = (u[:, 1] - u[:, 0]) * (v[:, 2] - v[:, 0]) - (u[:, 2] - u[:, 0]) * (v[:, 1] - v[:, 0])
    ok = (x1 >= x0) & (y1 >= y0) & (area.abs() > 1e-12) & torch.isfinite(area)
    if perspective:
        ok &= (z > 1e-6).all(1)
    sel = ok.nonzero().flatten()
    if sel.numel() == 0:
        return Fragments(face_ids.view(b, h, w), bary_out.view(b, h, w, 3), zbuf.view(b, h, w))
    bw = (x1 - x0 + 1)[sel]
    bh = (y1 - y0 + 1)[sel]
    counts = bw * bh
    rep = torch.repeat_interleave(torch.arange(sel.numel(), device=dev), counts)
    starts = torch.cumsum(counts, 0) - counts
    local = torch.arange(rep.numel(), device=dev) - starts[rep]
    bwr = bw[rep]
    px = x0[sel][rep] + local % bwr
    py = y0[sel][rep] + local // bwr
    t = sel[rep]  # flat (batch * F) triangle index of each candidate
    cu = px.to(screen.dtype) + 0.5
    cv = py.to(screen.dtype) + 0.5
    tu, tv = u[t], v[t]
    a = area[t]
    # edge functions: weight of corner i is the signed area opposite to it
    w0 = ((tu[:, 1] - cu) * (tv[:, 2] - cv) - (tu[:, 2] - cu) * (tv[:, 1] - cv)) / a
    w1 = ((tu[:, 2] - cu) * (tv[:, 0] - cv) - (tu[:, 0] - cu) * (tv[:, 2] - cv)) / a
    w2 = 1.0 - w0 - w1
    eps = -1e-6
    inside = (w0 >= eps) & (w1 >= eps) & (w2 >= eps)
    t, px, py = t[inside], px[inside], py[inside]
    bc = torch.stack([w0[inside], w1[inside], w2[inside]], -1)
    tz = z[t]
    if perspective:
        # screen-space weights interpolate 1/Z linearly
        inv = (bc / tz).sum(-1)
        depth = 1.0 / inv
        bc = bc / tz * depth[:, None]
    else:
        depth = (bc * tz).sum(-1)
    pix = (t // nf) * (h * w) + py * w + px
    zbuf.scatter_reduce_(0, pix, depth, reduce="amin")
    win = depth <= zbuf[pix]
    face_ids[pix[win]] = t[win] % nf
    bary_out[pix[win]] = bc[win]
    return Fragments(face_ids.view(b, h, w), bary_out.view(b, h, w, 3), zbuf.view(b, h, w))


def _color_tensor(x, name: str, dtype, device) -> Tensor:
    t = torch.as_tensor(x, dtype=dtype, device=device)
    if t.is_floating_point() and t.numel() and t.max() > 1.0 + 1e-6:
        t = t / 255.0  # 0..255 given
    if t.shape[-1] != 3:
        raise ValueError(f"{name} must end in 3 (RGB), got {tuple(t.shape)}")
    return t


def _background(background, b: int, h: int, w: int, dt, dev) -> Tensor:
    """``(B, H, W, 3)`` float 0..1: the canvas, from a colour or an image (a composite)."""
    if background is None:
        background = DEFAULT_BACKGROUND
    bg = torch.as_tensor(background, device=dev)
    if bg.ndim >= 3:
        bg = bg.to(dt) / 255.0 if not bg.is_floating_point() or bg.max() > 1.0 else bg.to(dt)
        if bg.shape[-3:-1] != (h, w):
            raise ValueError(f"background image must be ({h}, {w}, 3), got {tuple(bg.shape)}")
        out = bg.expand(b, h, w, 3).clone() if bg.ndim == 3 else bg.clone()
        if out.shape[0] != b:
            raise ValueError(f"background batch {out.shape[0]} != vertices batch {b}")
        return out
    bg = _color_tensor(bg.to(dt), "background", dt, dev)
    return bg.expand(b, h, w, 3).clone()


def _shade(frags: Fragments, faces: Tensor, view_verts: Tensor, normals: Tensor, col: Tensor,
           out: Tensor, *, persp: bool, light_dir, ambient: float, diffuse: float,
           specular: float, shininess: float) -> None:
    """Phong-shade the covered pixels of ``frags`` into ``out (B, H, W, 3)``, in place."""
    dt, dev = out.dtype, out.device
    bi, yi, xi = frags.mask.nonzero(as_tuple=True)
    fid = frags.face_ids[bi, yi, xi]
    bc = frags.bary[bi, yi, xi]  # (P, 3)
    corner = faces[fid]  # (P, 3)
    n = (normals[bi[:, None], corner] * bc[..., None]).sum(1)
    n = torch.nn.functional.normalize(n, dim=-1, eps=1e-12)
    if persp:
        # view direction from the surface point to the eye
        pv = (view_verts[bi[:, None], corner] * bc[..., None]).sum(1)
        view = torch.nn.functional.normalize(-pv, dim=-1)
    else:
        view = torch.tensor([0.0, 0.0, 1.0], dtype=dt, device=dev).expand_as(n)
    # two-sided: a back face is lit as if seen from the front
    facing = (n * view).sum(-1, keepdim=True)
    n = torch.where(facing < 0, -n, n)
    light = torch.nn.functional.normalize(torch.as_tensor(light_dir, dtype=dt, device=dev),
                                          dim=0)
    lam = (n @ light).clamp_min(0.0)
    half = torch.nn.functional.normalize(light + view, dim=-1)
    spec = (n * half).sum(-1).clamp_min(0.0) ** shininess
    if col.ndim == 2:
        base = (col[corner] * bc[..., None]).sum(1)
    else:
        base = col.expand(n.shape[0], 3)
    shade = base * (ambient + diffuse * lam)[:, None] + specular * spec[:, None]
    out[bi, yi, xi] = shade.clamp(0.0, 1.0)


def render_mesh(
    vertices: Tensor,
    faces: Tensor,
    *,
    image_size: int | tuple[int, int] = 256,
    camera: OrthographicCamera | PinholeCamera | None = None,
    color=DEFAULT_COLOR,
    background=DEFAULT_BACKGROUND,
    light_dir=(-0.35, 0.45, 1.0),
    ambient: float = 0.22,
    diffuse: float = 0.72,
    specular: float = 0.12,
    shininess: float = 24.0,
    return_mask: bool = False,
):
    """Render a shaded mesh (Lambert diffuse + Blinn-Phong specular, smooth vertex normals).

    Args:
        vertices: ``(V, 3)`` or ``(B, V, 3)`` world positions (rig units).
        faces: ``(F, 3)`` int64 triangles.
        image_size: ``(W, H)`` in pixels (or an ``int``, square).
        camera: :class:`OrthographicCamera` / :class:`PinholeCamera`; ``None`` fits an
            orthographic frontal camera to the whole batch (:func:`fit_camera`).
        color: ``(3,)`` RGB in 0..1 (or 0..255), or ``(V, 3)`` per-vertex colours
            (interpolated across triangles).
        background: ``(3,)`` RGB, or an image ``(H, W, 3)`` / ``(B, H, W, 3)`` (``uint8``
            or float 0..1) to draw the mesh over (a composite).
        light_dir: direction towards the light in view space (``+x`` right, ``+y`` up,
            ``+z`` towards the viewer).
        ambient, diffuse, specular, shininess: Phong terms.
        return_mask: also return the ``(H, W)`` / ``(B, H, W)`` bool coverage mask.

    Returns:
        ``uint8`` image ``(H, W, 3)`` (or ``(B, H, W, 3)`` for batched vertices), on the
        device of ``vertices``; with ``return_mask`` a tuple ``(image, mask)``.

    Raises:
        ValueError: bad shapes.
    """
    w, h = as_image_size(image_size)
    verts, batched = _batched(vertices)
    verts = verts.detach()
    dev = verts.device
    dt = verts.dtype if verts.dtype in (torch.float32, torch.float64) else torch.float32
    verts = verts.to(dt)
    faces = torch.as_tensor(faces, device=dev).long()
    if faces.numel() and (faces.min() < 0 or faces.max() >= verts.shape[1]):
        raise ValueError(f"faces index vertices outside 0..{verts.shape[1] - 1}")
    if camera is None:
        camera = fit_camera(verts, (w, h))
    if not isinstance(camera, (OrthographicCamera, PinholeCamera)):
        raise ValueError(f"camera must be OrthographicCamera or PinholeCamera, got "
                         f"{type(camera)}")
    persp = isinstance(camera, PinholeCamera)
    frags = rasterize(camera.screen(verts, (w, h)), faces, (w, h), perspective=persp)
    # normals in view space (x right, y up, z towards the viewer; the eye at the origin for a
    # pinhole camera)
    view_verts = camera.view(verts)
    normals = vertex_normals(view_verts, faces)  # (B, V, 3)
    col = _color_tensor(color, "color", dt, dev)
    if col.ndim == 2 and col.shape[0] != verts.shape[1]:
        raise ValueError(
            f"per-vertex color must be (V={verts.shape[1]}, 3), got {tuple(col.shape)}"
        )
    out = _background(background, verts.shape[0], h, w, dt, dev)
    mask = frags.mask
    if mask.any():
        _shade(frags, faces, view_verts, normals, col, out, persp=persp, light_dir=light_dir,
               ambient=ambient, diffuse=diffuse, specular=specular, shininess=shininess)
    img = (out * 255.0 + 0.5).clamp(0, 255).to(torch.uint8)
    if not batched:
        img, mask = img[0], mask[0]
    return (img, mask) if return_mask else img


def overlay(image, render, mask=None, alpha: float = 0.6):
    """Blend a render over an image (e.g. a video frame) where the mesh covers it.

    Args:
        image: ``(..., H, W, 3)`` uint8 tensor or ndarray.
        render: same shape, uint8.
        mask: ``(..., H, W)`` bool coverage (from ``render_mesh(..., return_mask=True)``);
            ``None`` treats pixels that differ from the image as covered.
        alpha: opacity of the render.

    Returns:
        ``(..., H, W, 3)`` uint8, the type (tensor/ndarray) of ``image``.
    """
    is_np = not isinstance(image, Tensor)
    img = torch.as_tensor(image)
    ren = torch.as_tensor(render, device=img.device)
    if img.shape != ren.shape:
        raise ValueError(f"image {tuple(img.shape)} and render {tuple(ren.shape)} differ")
    if mask is None:
        mask = (img != ren).any(-1)
    m = torch.as_tensor(mask, device=img.device).to(torch.float32)[..., None] * float(alpha)
    out = img.float() * (1 - m) + ren.float() * m
    out = (out + 0.5).clamp(0, 255).to(torch.uint8)
    return out.numpy() if is_np else out


def draw_points(image, points, *, color=(255, 40, 40), radius: int = 2):
    """Draw filled square dots (e.g. landmarks) on an image.

    Args:
        image: ``(H, W, 3)`` uint8 tensor or ndarray (not modified).
        points: ``(K, 2)`` pixel ``(u, v)`` positions (column, row).
        color: RGB 0..255.
        radius: half size of a dot in pixels.

    Returns:
        A copy of ``image`` with the dots, same type.
    """
    is_np = not isinstance(image, Tensor)
    out = torch.as_tensor(image).clone()
    h, w = out.shape[:2]
    pts = torch.as_tensor(points, dtype=torch.float64).reshape(-1, 2).round().long()
    c = torch.as_tensor(color, dtype=out.dtype)
    for dx in range(-radius, radius + 1):
        for dy in range(-radius, radius + 1):
            x = pts[:, 0] + dx
            y = pts[:, 1] + dy
            ok = (x >= 0) & (x < w) & (y >= 0) & (y < h)
            out[y[ok], x[ok]] = c
    return out.numpy() if is_np else out
