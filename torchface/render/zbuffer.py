"""The preview's compiled kernels: a z-buffer rasteriser and per-triangle shading (numba).

The torch renderer (:func:`torchface.render.raster.rasterize`) expands every triangle into the
pixels of its bounding box as tensors: exact and batched, but most of its time goes to building
and masking candidate arrays. Here the same rasterisation (pixel centres at ``+0.5``, edge
functions with a small tolerance, the nearest triangle wins, ties to the lower index,
two-sided) is a plain loop over triangles and their bounding-box pixels, compiled by numba
(``cache=True``: compiled once per installation, then loaded; ``nogil=True``: the preview's
threads render in parallel), many times faster (docs/tracking.md, "Measurements and history").

Depth: the rasteriser interpolates ``q`` linearly in screen space and keeps the smallest,
``q = depth`` for an orthographic camera and ``q = -1 / depth`` for a pinhole camera (``1/Z``
is linear in screen space, so the perspective depth is exact).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["zbuffer", "shade_faces", "paint_faces", "blend"]


@njit(cache=True, nogil=True)
def _rasterize(u, v, q, faces, ids, qbuf, depth, perspective):  # pragma: no cover - compiled
    h, w = ids.shape
    eps = -1e-5
    for f in range(faces.shape[0]):
        i0, i1, i2 = faces[f, 0], faces[f, 1], faces[f, 2]
        u0, u1, u2 = u[i0], u[i1], u[i2]
        v0, v1, v2 = v[i0], v[i1], v[i2]
        q0, q1, q2 = q[i0], q[i1], q[i2]
        if not math.isfinite(u0 + u1 + u2 + v0 + v1 + v2 + q0 + q1 + q2):
            continue
        area = (u1 - u0) * (v2 - v0) - (u2 - u0) * (v1 - v0)
        if abs(area) <= 1e-12:
            continue
        # the bounding box's pixel centres (at +0.5), clamped to the image; the corners are
        # clamped to just outside it first, so that far-away points cannot overflow an int
        xa = max(math.ceil(min(max(min(u0, u1, u2), -1.0), w + 1.0) - 0.5), 0)
        xb = min(math.floor(min(max(max(u0, u1, u2), -1.0), w + 1.0) - 0.5), w - 1)
        ya = max(math.ceil(min(max(min(v0, v1, v2), -1.0), h + 1.0) - 0.5), 0)
        yb = min(math.floor(min(max(max(v0, v1, v2), -1.0), h + 1.0) - 0.5), h - 1)
        if xb < xa or yb < ya:
            continue
        inv = 1.0 / area
        a0, b0, c0 = (v1 - v2) * inv, (u2 - u1) * inv, (u1 * v2 - u2 * v1) * inv
        a1, b1, c1 = (v2 - v0) * inv, (u0 - u2) * inv, (u2 * v0 - u0 * v2) * inv
        for y in range(ya, yb + 1):
            cy = y + 0.5
            r0 = b0 * cy + c0
            r1 = b1 * cy + c1
            for x in range(xa, xb + 1):
                cx = x + 0.5
                w0 = a0 * cx + r0
                w1 = a1 * cx + r1
                w2 = 1.0 - w0 - w1
                if w0 >= eps and w1 >= eps and w2 >= eps:
                    d = w0 * q0 + w1 * q1 + w2 * q2
                    if d < qbuf[y, x]:
                        qbuf[y, x] = d
                        ids[y, x] = f
                        depth[y, x] = -1.0 / d if perspective else d


@njit(cache=True, nogil=True)
def _shade(vv, faces, color, light, half, ambient, diffuse, specular, shininess,
           out):  # pragma: no cover - compiled
    nv = vv.shape[0]
    n = np.zeros((nv, 3))
    for f in range(faces.shape[0]):
        i0, i1, i2 = faces[f, 0], faces[f, 1], faces[f, 2]
        ex, ey, ez = vv[i1, 0] - vv[i0, 0], vv[i1, 1] - vv[i0, 1], vv[i1, 2] - vv[i0, 2]
        gx, gy, gz = vv[i2, 0] - vv[i0, 0], vv[i2, 1] - vv[i0, 1], vv[i2, 2] - vv[i0, 2]
        cx, cy, cz = ey * gz - ez * gy, ez * gx - ex * gz, ex * gy - ey * gx
        for i in (i0, i1, i2):
            n[i, 0] += cx
            n[i, 1] += cy
            n[i, 2] += cz
    vc = np.empty((nv, 3))
    per_vertex = color.shape[0] == nv
    for i in range(nv):
        norm = max(math.sqrt(n[i, 0] ** 2 + n[i, 1] ** 2 + n[i, 2] ** 2), 1e-12)
        s = -1.0 / norm if n[i, 2] < 0 else 1.0 / norm  # two-sided, viewed along +z
        nx, ny, nz = n[i, 0] * s, n[i, 1] * s, n[i, 2] * s
        lam = max(nx * light[0] + ny * light[1] + nz * light[2], 0.0)
        spec = max(nx * half[0] + ny * half[1] + nz * half[2], 0.0) ** shininess
        k = i if per_vertex else 0
        for c in range(3):
            vc[i, c] = color[k, c] * (ambient + diffuse * lam) + specular * spec
    for f in range(faces.shape[0]):
        i0, i1, i2 = faces[f, 0], faces[f, 1], faces[f, 2]
        for c in range(3):
            x = (vc[i0, c] + vc[i1, c] + vc[i2, c]) / 3.0
            out[f, c] = np.uint8(min(max(x, 0.0), 1.0) * 255.0 + 0.5)


@njit(cache=True, nogil=True)
def _paint(ids, colors, image):  # pragma: no cover - compiled
    for y in range(ids.shape[0]):
        for x in range(ids.shape[1]):
            f = ids[y, x]
            if f >= 0:
                for c in range(3):
                    image[y, x, c] = colors[f, c]


@njit(cache=True, nogil=True)
def _blend(dst, src, mask, alpha):  # pragma: no cover - compiled
    for y in range(mask.shape[0]):
        for x in range(mask.shape[1]):
            if mask[y, x]:
                for c in range(3):
                    dst[y, x, c] = np.uint8(alpha * src[y, x, c] + (1.0 - alpha) * dst[y, x, c]
                                            + 0.5)


def _array(x, dtype):
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.ascontiguousarray(x, dtype=dtype)


def zbuffer(screen, faces, image_size, *, perspective: bool = False, validate: bool = True):
    """Z-buffer rasterisation of triangles in screen space.

    Args:
        screen: ``(V, 3)`` ``u`` (column), ``v`` (row) in pixels and depth (smaller is nearer;
            the camera-frame depth for a pinhole camera), as a camera's ``screen`` gives (a
            tensor or an array).
        faces: ``(F, 3)`` triangles (int).
        image_size: ``(W, H)``.
        perspective: interpolate ``1/depth`` (exact for a pinhole camera) instead of the
            depth; triangles with a corner at depth ``<= 1e-6`` are skipped.
        validate: check that ``faces`` index ``screen``'s vertices (a caller that checked
            them once, as :class:`~torchface.render.preview.PreviewRenderer` does, skips it;
            an index out of range is then undefined behaviour).

    Returns:
        ``(face_ids, depth)``: ``(H, W)`` int32, ``-1`` where no triangle covers the pixel
        centre, and ``(H, W)`` float64 depth (``inf`` on background).

    Raises:
        ValueError: bad shapes.
    """
    w, h = (int(s) for s in image_size)
    scr = _array(screen, np.float64)
    f = _array(faces, np.int64)
    if scr.ndim != 2 or scr.shape[1] != 3:
        raise ValueError(f"screen must be (V, 3), got {scr.shape}")
    if f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"faces must be (F, 3), got {f.shape}")
    if validate and f.size and (f.min() < 0 or f.max() >= scr.shape[0]):
        raise ValueError(f"faces index vertices outside 0..{scr.shape[0] - 1}")
    ids = np.full((h, w), -1, np.int32)
    qbuf = np.full((h, w), np.inf)
    depth = np.full((h, w), np.inf)
    z = scr[:, 2]
    if perspective:
        with np.errstate(divide="ignore", invalid="ignore"):
            q = np.where(z > 1e-6, -1.0 / z, np.nan)
    else:
        q = np.ascontiguousarray(z)
    if f.shape[0]:
        _rasterize(np.ascontiguousarray(scr[:, 0]), np.ascontiguousarray(scr[:, 1]), q, f,
                   ids, qbuf, depth, bool(perspective))
    return ids, depth


def shade_faces(view_vertices, faces, color, light_dir, *, ambient: float = 0.22,
                diffuse: float = 0.72, specular: float = 0.12,
                shininess: float = 24.0) -> np.ndarray:
    """One colour per triangle: Lambert + Blinn-Phong on area-weighted vertex normals (in view
    space, two-sided, viewed along ``+z``), the mean of the corners' colours.

    Args:
        view_vertices: ``(V, 3)`` view-space positions (``x`` right, ``y`` up, ``z`` towards
            the viewer).
        faces: ``(F, 3)`` triangles.
        color: ``(3,)`` or ``(V, 3)`` RGB 0..1.
        light_dir: ``(3,)`` direction towards the light (view space).
        ambient, diffuse, specular, shininess: Phong terms.

    Returns:
        ``(F, 3)`` uint8 RGB.
    """
    vv = _array(view_vertices, np.float64)
    f = _array(faces, np.int64)
    col = _array(color, np.float64).reshape(-1, 3)
    light = _array(light_dir, np.float64)
    light = light / np.linalg.norm(light)
    half = light + np.array([0.0, 0.0, 1.0])
    half /= np.linalg.norm(half)
    out = np.empty((f.shape[0], 3), np.uint8)
    _shade(vv, f, col, light, half, float(ambient), float(diffuse), float(specular),
           float(shininess), out)
    return out


def paint_faces(ids: np.ndarray, colors: np.ndarray, image: np.ndarray) -> None:
    """``image[y, x] = colors[ids[y, x]]`` where ``ids >= 0``, in place.

    Args:
        ids: ``(H, W)`` int triangle ids (:func:`zbuffer`).
        colors: ``(F, 3)`` uint8 (:func:`shade_faces`).
        image: ``(H, W, 3)`` uint8 (a view into a larger image is fine).
    """
    _paint(ids, np.ascontiguousarray(colors, np.uint8), image)


def blend(dst: np.ndarray, src: np.ndarray, mask: np.ndarray, alpha: float) -> None:
    """``dst = alpha src + (1 - alpha) dst`` where ``mask``, in place (uint8, rounded).

    Args:
        dst, src: ``(H, W, 3)`` uint8; mask: ``(H, W)`` bool; alpha: opacity of ``src``.
    """
    _blend(dst, src, mask, float(alpha))
