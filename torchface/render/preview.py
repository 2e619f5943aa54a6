"""A fast CPU renderer for previews: a compiled z-buffer, eyes and an inner mouth.

:func:`torchface.render.raster.render_mesh` shades every pixel in torch, too slow for the
two renders of every preview frame (docs/tracking.md, "Measurements and history"). This
module trades exactness of shading for speed, where a preview does not need it:

* **Rasterisation**: the same z-buffer (pixel centres at ``+0.5``, edge functions, nearest
  triangle wins, two-sided), compiled (:func:`~torchface.render.zbuffer.zbuffer`), in the face box.
* **Shading** per vertex (Lambert + Blinn-Phong, view space), one colour per triangle
  (:func:`~torchface.render.zbuffer.shade_faces`): a triangle is a few pixels at preview size.
* **Eyes and mouth.** With the rig's 68 iBUG landmarks: a sclera, iris and pupil inside each
  projected lid contour (36-41, 42-47), a dark cavity inside the inner lips (60-67), where face
  rigs leave holes or skin; painted only where no mesh lies in front (within a quarter of the
  eye's width: a nose seen from the side hides the far eye). ``gaze`` moves the irises.

Example:
    >>> from torchface.builtin import load_builtin_rig
    >>> from torchface.render.preview import PreviewRenderer
    >>> from torchface.geometry.camera import fit_camera
    >>> rig = load_builtin_rig()
    >>> r = PreviewRenderer(rig)
    >>> img, mask = r.render(rig.neutral, fit_camera(rig.neutral, 128), (128, 128))
    >>> img.shape, img.dtype, bool(mask.any())
    ((128, 128, 3), dtype('uint8'), True)
"""

from __future__ import annotations

import numpy as np

from torchface.render.zbuffer import blend, paint_faces, shade_faces, zbuffer

__all__ = ["PreviewRenderer", "EYE_CONTOURS", "INNER_MOUTH"]

#: iBUG-68 lid contours of the subject's right and left eye (image left and right)
EYE_CONTOURS = ((36, 37, 38, 39, 40, 41), (42, 43, 44, 45, 46, 47))
#: iBUG-68 inner-lip contour
INNER_MOUTH = (60, 61, 62, 63, 64, 65, 66, 67)

SCLERA = (232, 226, 218)
IRIS = (70, 48, 32)
PUPIL = (12, 10, 10)
MOUTH = (62, 22, 26)
LASH = (74, 52, 46)


def _np(x, dtype=None):
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    x = np.asarray(x)
    return x.astype(dtype, copy=False) if dtype is not None else x


class PreviewRenderer:
    """Fast shaded renders of one rig's meshes, with eyes and an inner mouth.

    Everything that depends only on the topology (the vertex-face incidence, the landmark
    contours) is prepared once here; :meth:`render` is then called per frame.

    Args:
        rig: a :class:`~torchface.core.rig.BlendshapeRig` (its ``faces`` and, for the eyes and
            the mouth, ``landmarks["ibug68"]``).
        color: ``(3,)`` RGB 0..255 skin colour, or ``(V, 3)`` per-vertex colours (0..1 or
            0..255).
        eyes: paint eyes and the inner mouth (needs the iBUG-68 landmarks; without them the
            mesh is rendered alone).
        light_dir: direction towards the light in view space (``+x`` right, ``+y`` up, ``+z``
            towards the viewer).
        channels: ``"rgb"`` or ``"bgr"`` (OpenCV's order: frames from ``cv2`` are drawn over
            and written without conversions), the order of every image :meth:`render` takes
            and gives; colours given here are RGB either way.

    Raises:
        ValueError: the rig has no triangles (or triangles of vertices it has not), an unknown
            ``channels``.
    """

    def __init__(self, rig, *, color=(204, 168, 148), eyes: bool = True,
                 light_dir=(-0.35, 0.45, 1.0), ambient: float = 0.22, diffuse: float = 0.72,
                 specular: float = 0.12, shininess: float = 24.0, channels: str = "rgb") -> None:
        if channels not in ("rgb", "bgr"):
            raise ValueError(f"channels must be 'rgb' or 'bgr', got {channels!r}")
        order = [0, 1, 2] if channels == "rgb" else [2, 1, 0]
        self.channels = channels
        self.palette = {name: tuple(np.asarray(rgb)[order].tolist()) for name, rgb in
                        (("sclera", SCLERA), ("iris", IRIS), ("pupil", PUPIL),
                         ("mouth", MOUTH), ("lash", LASH))}
        self.faces = _np(rig.faces).astype(np.int64)
        if self.faces.ndim != 2 or self.faces.shape[0] == 0:
            raise ValueError("the rig has no triangles to render")
        nv = int(rig.neutral.shape[0])
        self.num_vertices = nv
        if self.faces.min() < 0 or self.faces.max() >= nv:
            raise ValueError(f"the rig's faces index vertices outside 0..{nv - 1}")
        col = np.asarray(_np(color), np.float32)
        if col.size and col.max() <= 1.0 + 1e-6:
            col = col * 255.0
        if col.ndim == 2 and col.shape[0] != nv:
            raise ValueError(f"per-vertex color must be (V={nv}, 3), got {col.shape}")
        self.color = np.ascontiguousarray((col / 255.0)[..., order])
        self.light = np.asarray(light_dir, np.float64)
        self.ambient, self.diffuse = float(ambient), float(diffuse)
        self.specular, self.shininess = float(specular), float(shininess)
        lm = getattr(rig, "landmarks", {}) or {}
        self.landmarks = _np(lm["ibug68"]).astype(np.int64) if (eyes and "ibug68" in lm) \
            else None

    def render(self, vertices, camera, image_size, *, background=None, gaze=None,
               alpha: float = 1.0, inplace: bool = False):
        """Render one mesh of the rig.

        Args:
            vertices: ``(V, 3)`` world positions (rig units), tensor or array.
            camera: :class:`~torchface.geometry.camera.OrthographicCamera` or
                :class:`~torchface.geometry.camera.PinholeCamera`.
            image_size: ``(W, H)`` in pixels.
            background: ``(H, W, 3)`` uint8 image to draw over (in the renderer's
                ``channels`` order), ``(3,)`` 0..255 (same order), or ``None`` for white.
            gaze: ``(2, 2)`` per eye (subject's right, left) the iris offset ``(right, up)``
                as a fraction of the eye's half width (e.g. from eye yaw/pitch); ``None``
                looks straight ahead.
            alpha: opacity of the face over ``background`` (1 = opaque).
            inplace: draw into ``background`` itself (an ``(H, W, 3)`` uint8 array, a view
                into a larger image is fine) instead of a copy.

        Returns:
            ``(image, mask)``: ``(H, W, 3)`` uint8 (``channels`` order) and the ``(H, W)``
            bool pixels the face (mesh, eyes or mouth) covers.

        Raises:
            ValueError: ``vertices`` not ``(V, 3)`` of this rig, a background of another size
                (or, with ``inplace``, not a uint8 array).
        """
        import torch

        from torchface.geometry.camera import PinholeCamera, as_image_size

        w, h = as_image_size(image_size)
        vt = torch.as_tensor(vertices).detach()
        if vt.ndim != 2 or tuple(vt.shape) != (self.num_vertices, 3):
            raise ValueError(f"vertices must be ({self.num_vertices}, 3), got "
                             f"{tuple(vt.shape)}")
        vt = vt.to("cpu", torch.float32)
        screen = camera.screen(vt, (w, h)).numpy()
        persp = isinstance(camera, PinholeCamera)
        if inplace:
            if not (isinstance(background, np.ndarray) and background.dtype == np.uint8
                    and background.shape == (h, w, 3)):
                raise ValueError(f"inplace needs a ({h}, {w}, 3) uint8 background array")
            out = background
        else:
            out = _canvas(background, w, h)
        mask = np.zeros((h, w), bool)
        # work inside the face's bounding box only (a face is often a small part of a frame)
        finite = np.isfinite(screen).all(1)
        if persp:
            finite &= screen[:, 2] > 1e-6
        if not finite.any():
            return out, mask
        lo = np.floor(screen[finite, :2].min(0)).astype(int) - 1
        hi = np.ceil(screen[finite, :2].max(0)).astype(int) + 2
        x0, y0 = max(int(lo[0]), 0), max(int(lo[1]), 0)
        x1, y1 = min(int(hi[0]), w), min(int(hi[1]), h)
        if x1 <= x0 or y1 <= y0:
            return out, mask
        local = screen - np.array([x0, y0, 0], np.float32)
        ids, depth = zbuffer(local, self.faces, (x1 - x0, y1 - y0), perspective=persp,
                             validate=False)  # checked against the rig once
        # view axes: x right, y up, z towards the viewer
        colors = shade_faces(camera.view(vt).numpy(), self.faces, self.color, self.light,
                             ambient=self.ambient, diffuse=self.diffuse,
                             specular=self.specular, shininess=self.shininess)

        crop = out[y0:y1, x0:x1]
        cmask = ids >= 0
        face_img = crop.copy() if alpha < 1.0 else crop
        paint_faces(ids, colors, face_img)
        if self.landmarks is not None:
            self._paint_features(face_img, cmask, depth, local[self.landmarks],
                                 vt.numpy()[self.landmarks], gaze)
        if alpha < 1.0:
            blend(crop, face_img, cmask, alpha)
        mask[y0:y1, x0:x1] = cmask
        return out, mask

    def _paint_features(self, img, mask, depth, lm, lm3, gaze) -> None:
        """Eyes and the inner mouth inside their projected contours (in place).

        ``lm``: ``(68, 3)`` screen points; ``lm3``: ``(68, 3)`` world points (rig units) for
        the depth tolerance.
        """
        pal = self.palette
        holes = _holes(mask)
        for side, contour in enumerate(EYE_CONTOURS):
            c = list(contour)
            width3 = float(np.linalg.norm(lm3[c[0]] - lm3[c[3]]))
            region = _region(lm[c], mask, depth, 0.25 * width3, holes)
            if region is None:
                continue
            ys, xs, is_open = region
            if not is_open:
                # closed lids: the lash line
                img[ys, xs] = pal["lash"]
                mask[ys, xs] = True
                continue
            pts = lm[c, :2]
            half = 0.5 * float(np.linalg.norm(pts[0] - pts[3]))
            centre = pts.mean(0)
            off = np.zeros(2, np.float32) if gaze is None else \
                np.asarray(_np(gaze), np.float32).reshape(2, 2)[side]
            cx = centre[0] + off[0] * half
            cy = centre[1] - off[1] * half
            r_iris = 0.42 * half
            r2 = (xs + 0.5 - cx) ** 2 + (ys + 0.5 - cy) ** 2
            col = np.empty((xs.size, 3), np.uint8)
            col[:] = pal["sclera"]
            col[r2 <= r_iris ** 2] = pal["iris"]
            col[r2 <= (0.45 * r_iris) ** 2] = pal["pupil"]
            img[ys, xs] = col
            mask[ys, xs] = True
        c = list(INNER_MOUTH)
        width3 = float(np.linalg.norm(lm3[c[0]] - lm3[c[4]]))
        region = _region(lm[c], mask, depth, 0.25 * width3, holes)
        if region is not None:
            ys, xs, _ = region
            img[ys, xs] = pal["mouth"]
            mask[ys, xs] = True


def _canvas(background, w: int, h: int) -> np.ndarray:
    """``(H, W, 3)`` uint8 to draw on: white, a colour, or a copy of an image."""
    if background is None:
        return np.full((h, w, 3), 255, np.uint8)
    bg = _np(background)
    if bg.ndim == 1:
        out = np.empty((h, w, 3), np.uint8)
        out[:] = np.clip(bg, 0, 255).astype(np.uint8)
        return out
    if bg.shape[:2] != (h, w):
        raise ValueError(f"background image must be ({h}, {w}, 3), got {bg.shape}")
    return np.array(bg, np.uint8, copy=True)


def _holes(mask):
    """``(H, W)`` bool: uncovered pixels enclosed by the mesh (eye sockets, an open mouth of
    a rig that leaves them open), i.e. not connected to the image border."""
    import cv2

    h, w = mask.shape
    holes = np.zeros((h, w), bool)
    rows, cols = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
    if rows.size == 0:
        return holes
    y0, y1 = max(rows[0] - 1, 0), min(rows[-1] + 2, h)
    x0, x1 = max(cols[0] - 1, 0), min(cols[-1] + 2, w)
    free = np.ascontiguousarray(~mask[y0:y1, x0:x1]).astype(np.uint8)
    n, lab = cv2.connectedComponents(free, connectivity=4)
    if n <= 2:
        return holes
    edge = np.unique(np.concatenate([lab[0], lab[-1], lab[:, 0], lab[:, -1]]))
    inner = np.ones(n, bool)
    inner[edge] = False
    inner[0] = False  # label 0 is the mesh
    holes[y0:y1, x0:x1] = inner[lab]
    return holes


def _region(pts, mask, depth, tol, holes):
    """Pixels inside a projected contour ``pts (K, 3)`` (screen ``u, v`` and depth) that no
    part of the mesh hides (the mesh is absent there or lies no more than ``tol`` depth units
    in front of the contour), together with the mesh's holes around the contour.

    Returns ``(ys, xs, is_open)`` or ``None`` when nothing shows; ``is_open`` is False for a
    collapsed contour (closed lids or lips).
    """
    import cv2

    h, w = mask.shape
    if not np.isfinite(pts).all():
        return None
    uv = pts[:, :2].astype(np.float64)
    area = 0.5 * abs(float(np.dot(uv[:, 0], np.roll(uv[:, 1], -1))
                           - np.dot(uv[:, 1], np.roll(uv[:, 0], -1))))
    width = float(np.ptp(uv[:, 0]))
    # holes count within a margin around the contour (a socket is wider than its landmarks)
    pad = 0.2 * width + 1.0
    x0, y0 = np.floor(uv.min(0) - pad).astype(int)
    x1, y1 = np.ceil(uv.max(0) + pad).astype(int)
    x0, y0 = max(int(x0), 0), max(int(y0), 0)
    x1, y1 = min(int(x1), w - 1), min(int(y1), h - 1)
    if x1 <= x0 or y1 <= y0:
        return None
    m = np.zeros((y1 - y0 + 1, x1 - x0 + 1), np.uint8)
    # pixel centres are at +0.5; fillPoly's sub-pixel grid (shift 4) samples integer points
    poly = np.round((uv - [x0 + 0.5, y0 + 0.5]) * 16).astype(np.int32)
    cv2.fillPoly(m, [poly], 1, lineType=cv2.LINE_8, shift=4)
    inside = m.astype(bool)
    d = depth[y0:y1 + 1, x0:x1 + 1]
    front = float(pts[:, 2].min())
    with np.errstate(invalid="ignore"):
        inside &= ~np.isfinite(d) | (d >= front - tol)
    near = holes[y0:y1 + 1, x0:x1 + 1]
    if near.any():
        # only the hole components the contour touches
        n, lab = cv2.connectedComponents(near.astype(np.uint8), connectivity=4)
        touched = np.unique(lab[inside | _dilate(m.astype(bool))])
        touched = touched[touched > 0]
        if touched.size:
            inside |= np.isin(lab, touched)
    ys, xs = np.nonzero(inside)
    if ys.size == 0:
        return None
    # a contour narrower than about a pixel and a half is closed
    is_open = area >= 1.5 * max(width, 1.0)
    return ys + y0, xs + x0, is_open


def _dilate(m):
    out = m.copy()
    out[1:] |= m[:-1]
    out[:-1] |= m[1:]
    out[:, 1:] |= m[:, :-1]
    out[:, :-1] |= m[:, 1:]
    return out
