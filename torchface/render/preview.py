"""A fast CPU renderer for previews: a vectorised NumPy z-buffer, eyes and an inner mouth.

:func:`torchface.render.raster.render_mesh` shades every pixel in torch (smooth normals,
Phong) and takes about 30 ms for a 9k-vertex face at 360 x 360 on one core: two of them per
preview frame (the overlay and the rig panel) leave a video preview at about 10 frames/s.
This module trades exactness of shading for speed, where a preview does not need it:

* **Rasterisation** is the same z-buffer (pixel centres at ``+0.5``, edge functions, the
  nearest triangle wins, two-sided), but in NumPy float32 with per-triangle plane
  coefficients, so a candidate pixel costs a few multiply-adds. Triangles are grouped by the
  size of their bounding box and expanded on a fixed ``k x k`` stencil by broadcasting (almost
  every triangle of a face at preview size covers a few pixels), only the rare large ones
  through a ragged expansion. The depth test is one ``np.minimum.at`` over 64-bit keys
  ``(quantised depth << 24) | triangle`` (ties go to the lower index).
* **Shading** is per vertex (Lambert + Blinn-Phong on area-weighted normals, in view space)
  and one colour per triangle, the mean of its corners: at preview size a triangle is a few
  pixels, so it reads as smooth shading at a fraction of the cost.
* **Eyes and mouth.** Face rigs either leave holes where the eyeballs and the mouth cavity
  are (the ICT FaceKit face region: white holes) or cover them with skin (the built-in rig:
  bumps), and neither shows a blink or an open mouth clearly. With the rig's 68 iBUG
  landmarks the renderer paints, inside each projected lid contour (points 36-41, 42-47), a
  sclera, an iris and a pupil, and inside the inner-lip contour (60-67) a dark mouth cavity.
  The contours move with the lids and lips, so a blink closes the eye and an open mouth
  shows dark, not background. A contour is painted only where nothing of the mesh lies in
  front of it (the depth buffer, with a tolerance of a quarter of the eye's width), so a nose
  seen from the side still hides the far eye. ``gaze`` moves the irises.

Example:
    >>> import torch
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

__all__ = ["PreviewRenderer", "rasterize_numpy", "EYE_CONTOURS", "INNER_MOUTH"]

#: iBUG-68 lid contours of the subject's right and left eye (image left and right)
EYE_CONTOURS = ((36, 37, 38, 39, 40, 41), (42, 43, 44, 45, 46, 47))
#: iBUG-68 inner-lip contour
INNER_MOUTH = (60, 61, 62, 63, 64, 65, 66, 67)

SCLERA = (232, 226, 218)
IRIS = (70, 48, 32)
PUPIL = (12, 10, 10)
MOUTH = (62, 22, 26)
LASH = (74, 52, 46)

_STENCILS = np.array([1, 2, 3, 4, 6, 8])
_ID_BITS = 24
_Q_BITS = 24  # float32 keeps 24 bits


def _np(x, dtype=None):
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    x = np.asarray(x)
    return x.astype(dtype, copy=False) if dtype is not None else x


def rasterize_numpy(screen, faces, image_size, *, perspective: bool = False, _faces_t=None):
    """Z-buffer rasterisation of triangles in screen space (NumPy, float32).

    Args:
        screen: ``(V, 3)`` ``u`` (column), ``v`` (row) in pixels and depth (smaller is nearer;
            the camera-frame depth for a pinhole camera), as a camera's ``screen`` gives (a
            tensor or an array).
        faces: ``(F, 3)`` triangles (``F < 2**24``).
        image_size: ``(W, H)``.
        perspective: interpolate ``1/Z`` (exact for a pinhole camera) instead of the depth.

    Returns:
        ``(face_ids, depth)``: ``(H, W)`` int32, ``-1`` where no triangle covers the pixel
        centre, and ``(H, W)`` float32 depth (``inf`` on background).

    Raises:
        ValueError: bad shapes.
    """
    w, h = (int(s) for s in image_size)
    scr = _np(screen, np.float32)
    f = _np(faces).astype(np.int64, copy=False)
    if scr.ndim != 2 or scr.shape[1] != 3:
        raise ValueError(f"screen must be (V, 3), got {scr.shape}")
    if f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"faces must be (F, 3), got {f.shape}")
    if f.shape[0] >= 1 << _ID_BITS:
        raise ValueError(f"at most {1 << _ID_BITS} triangles, got {f.shape[0]}")
    ids = np.full(h * w, -1, np.int32)
    depth = np.full(h * w, np.inf, np.float32)
    if f.shape[0] == 0:
        return ids.reshape(h, w), depth.reshape(h, w)
    # corner-major, contiguous: (3, F) per coordinate
    st = np.ascontiguousarray(scr.T)
    ft = np.ascontiguousarray(f.T) if _faces_t is None else _faces_t
    u, v, z = (np.take(st[i], ft) for i in range(3))
    if perspective:
        with np.errstate(divide="ignore", invalid="ignore"):
            q = np.where(z > 1e-6, -1.0 / z, np.nan).astype(np.float32)
    else:
        q = z
    x0 = np.ceil(np.minimum(np.minimum(u[0], u[1]), u[2]) - 0.5)
    x1 = np.floor(np.maximum(np.maximum(u[0], u[1]), u[2]) - 0.5)
    y0 = np.ceil(np.minimum(np.minimum(v[0], v[1]), v[2]) - 0.5)
    y1 = np.floor(np.maximum(np.maximum(v[0], v[1]), v[2]) - 0.5)
    with np.errstate(invalid="ignore"):
        x0 = np.clip(x0, 0, None)
        y0 = np.clip(y0, 0, None)
        x1 = np.clip(x1, None, w - 1)
        y1 = np.clip(y1, None, h - 1)
        area = (u[1] - u[0]) * (v[2] - v[0]) - (u[2] - u[0]) * (v[1] - v[0])
        ok = (x1 >= x0) & (y1 >= y0) & (np.abs(area) > 1e-12) & np.isfinite(area) & \
            np.isfinite(q[0] + q[1] + q[2])
    sel = np.flatnonzero(ok)
    if sel.size == 0:
        return ids.reshape(h, w), depth.reshape(h, w)
    x0, y0 = x0[sel].astype(np.int32), y0[sel].astype(np.int32)
    x1, y1 = x1[sel].astype(np.int32), y1[sel].astype(np.int32)
    bw, bh = x1 - x0 + 1, y1 - y0 + 1
    # size classes: small triangles are expanded on a rectangular stencil by broadcasting
    # (one coefficient per row, pixel offsets per column: no per-candidate gathers)
    ns = len(_STENCILS)
    cls_w = np.searchsorted(_STENCILS, bw)
    cls_h = np.searchsorted(_STENCILS, bh)
    big = (cls_w >= ns) | (cls_h >= ns)
    code = np.where(big, ns * ns, cls_h * ns + cls_w)
    order = np.argsort(code, kind="stable")
    sel = sel[order]
    x0, y0, x1, y1, bw, bh, code = (a[order] for a in (x0, y0, x1, y1, bw, bh, code))
    u, v, q, area = u[:, sel], v[:, sel], q[:, sel], area[sel]
    # barycentric weights as planes a*x + b*y + c in pixel coordinates
    inv = (1.0 / area).astype(np.float32)
    a0 = (v[1] - v[2]) * inv
    b0 = (u[2] - u[1]) * inv
    c0 = (u[1] * v[2] - u[2] * v[1]) * inv
    a1 = (v[2] - v[0]) * inv
    b1 = (u[0] - u[2]) * inv
    c1 = (u[2] * v[0] - u[0] * v[2]) * inv
    # the interpolated depth quantity is a plane too: q0 + w1 (q1 - q0) + w2 (q2 - q0)
    dq1, dq2 = q[1] - q[0], q[2] - q[0]
    a2, b2, c2 = -a0 - a1, -b0 - b1, 1.0 - c0 - c1
    qa = a1 * dq1 + a2 * dq2
    qb = b1 * dq1 + b2 * dq2
    qc = q[0] + c1 * dq1 + c2 * dq2
    qlo, qhi = float(q.min()), float(q.max())
    qmax = (1 << _Q_BITS) - 1
    qscale = np.float32(qmax / max(qhi - qlo, 1e-12))
    # fold the quantisation into the plane: key depth = qa' x + qb' y + qc'
    qa, qb, qc = qa * qscale, qb * qscale, (qc - np.float32(qlo)) * qscale
    eps = np.float32(-1e-5)
    one = np.float32(1.0) - eps
    pix_parts, key_parts = [], []
    tid = sel.astype(np.int64)
    starts = np.flatnonzero(np.r_[True, code[1:] != code[:-1]])
    ends = np.r_[starts[1:], code.size]
    big_range = (0, 0)
    for lo, hi in zip(starts.tolist(), ends.tolist(), strict=True):
        c = int(code[lo])
        if c == ns * ns:
            big_range = (lo, hi)
            continue
        g = slice(lo, hi)
        ky, kx = int(_STENCILS[c // ns]), int(_STENCILS[c % ns])
        X = x0[g, None] + np.arange(kx, dtype=np.int32)  # (G, kx)
        Y = y0[g, None] + np.arange(ky, dtype=np.int32)  # (G, ky)
        cx = (X.astype(np.float32) + np.float32(0.5))[:, None, :]
        cy = Y.astype(np.float32) + np.float32(0.5)
        w0 = a0[g, None, None] * cx + (b0[g, None] * cy + c0[g, None])[:, :, None]
        w1 = a1[g, None, None] * cx + (b1[g, None] * cy + c1[g, None])[:, :, None]
        inside = (w0 >= eps) & (w1 >= eps) & (w0 + w1 <= one)
        inside &= (X <= x1[g, None])[:, None, :] & (Y <= y1[g, None])[:, :, None]
        kq = qa[g, None, None] * cx + (qb[g, None] * cy + qc[g, None])[:, :, None]
        pix = (Y * w)[:, :, None] + X[:, None, :]
        pix_parts.append(pix[inside])
        kq = kq[inside].clip(0, qmax).astype(np.int64)
        t = np.broadcast_to(tid[g, None, None], inside.shape)[inside]
        key_parts.append((kq << _ID_BITS) | t)
    if code[-1] == ns * ns:
        g = np.arange(*big_range)
        counts = bw[g].astype(np.int64) * bh[g]
        t = np.repeat(g, counts)
        starts = np.cumsum(counts) - counts
        local = np.arange(t.size, dtype=np.int64) - np.repeat(starts, counts)
        bwr = np.repeat(bw[g], counts)
        px = (x0[t] + local % bwr).astype(np.int32)
        py = (y0[t] + local // bwr).astype(np.int32)
        cx = px.astype(np.float32) + 0.5
        cy = py.astype(np.float32) + 0.5
        w0 = a0[t] * cx + b0[t] * cy + c0[t]
        w1 = a1[t] * cx + b1[t] * cy + c1[t]
        inside = (w0 >= eps) & (w1 >= eps) & (w0 + w1 <= one)
        t, px, py, cx, cy = t[inside], px[inside], py[inside], cx[inside], cy[inside]
        kq = (qa[t] * cx + qb[t] * cy + qc[t]).clip(0, qmax).astype(np.int64)
        pix_parts.append(py * w + px)
        key_parts.append((kq << _ID_BITS) | tid[t])
    empty = np.iinfo(np.int64).max
    keys = np.full(h * w, empty, np.int64)
    if pix_parts:
        np.minimum.at(keys, np.concatenate(pix_parts), np.concatenate(key_parts))
    covered = keys != empty
    kc = keys[covered]
    ids[covered] = (kc & ((1 << _ID_BITS) - 1)).astype(np.int32)
    dq = (kc >> _ID_BITS).astype(np.float32) / qscale + np.float32(qlo)
    if perspective:
        with np.errstate(divide="ignore"):
            depth[covered] = -1.0 / dq
    else:
        depth[covered] = dq
    return ids.reshape(h, w), depth.reshape(h, w)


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

    Raises:
        ValueError: the rig has no triangles.
    """

    def __init__(self, rig, *, color=(204, 168, 148), eyes: bool = True,
                 light_dir=(-0.35, 0.45, 1.0), ambient: float = 0.22, diffuse: float = 0.72,
                 specular: float = 0.12, shininess: float = 24.0) -> None:
        import scipy.sparse as sp

        self.faces = _np(rig.faces).astype(np.int64)
        self._faces_t = np.ascontiguousarray(self.faces.T)
        if self.faces.ndim != 2 or self.faces.shape[0] == 0:
            raise ValueError("the rig has no triangles to render")
        nv = int(rig.neutral.shape[0])
        self.num_vertices = nv
        nf = self.faces.shape[0]
        # vertex normal = sum of the adjacent faces' area-weighted normals
        self._incidence = sp.csr_matrix(
            (np.ones(3 * nf, np.float32), (self.faces.T.reshape(-1), np.tile(np.arange(nf), 3))),
            shape=(nv, nf))
        col = np.asarray(_np(color), np.float32)
        if col.size and col.max() <= 1.0 + 1e-6:
            col = col * 255.0
        if col.ndim == 2 and col.shape[0] != nv:
            raise ValueError(f"per-vertex color must be (V={nv}, 3), got {col.shape}")
        self.color = col / 255.0
        light = np.asarray(light_dir, np.float32)
        self.light = light / np.linalg.norm(light)
        self.ambient, self.diffuse = float(ambient), float(diffuse)
        self.specular, self.shininess = float(specular), float(shininess)
        lm = getattr(rig, "landmarks", {}) or {}
        self.landmarks = _np(lm["ibug68"]).astype(np.int64) if (eyes and "ibug68" in lm) \
            else None

    # ----------------------------------------------------------------------------------
    def _shade(self, view_verts: np.ndarray) -> np.ndarray:
        """``(F, 3)`` float32 colour of each triangle (0..1) from view-space vertices."""
        f = self.faces
        v0, v1, v2 = view_verts[f[:, 0]], view_verts[f[:, 1]], view_verts[f[:, 2]]
        fn = np.cross(v1 - v0, v2 - v0)
        n = self._incidence @ fn
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        # two-sided, orthographic view along +z for the shading
        n *= np.where(n[:, 2:3] < 0, -1.0, 1.0).astype(np.float32)
        lam = np.clip(n @ self.light, 0.0, None)
        half = self.light + np.array([0, 0, 1], np.float32)
        half /= np.linalg.norm(half)
        spec = np.clip(n @ half, 0.0, None) ** self.shininess
        base = self.color if self.color.ndim == 2 else self.color[None]
        vc = base * (self.ambient + self.diffuse * lam)[:, None] + self.specular * spec[:, None]
        return np.clip((vc[f[:, 0]] + vc[f[:, 1]] + vc[f[:, 2]]) * (1.0 / 3.0), 0.0, 1.0)

    def render(self, vertices, camera, image_size, *, background=None, gaze=None,
               alpha: float = 1.0):
        """Render one mesh of the rig.

        Args:
            vertices: ``(V, 3)`` world positions (rig units), tensor or array.
            camera: :class:`~torchface.geometry.camera.OrthographicCamera` or
                :class:`~torchface.geometry.camera.PinholeCamera`.
            image_size: ``(W, H)`` in pixels.
            background: ``(H, W, 3)`` uint8 RGB image to draw over, ``(3,)`` RGB 0..255, or
                ``None`` for white.
            gaze: ``(2, 2)`` per eye (subject's right, left) the iris offset ``(right, up)``
                as a fraction of the eye's half width (e.g. from eye yaw/pitch); ``None``
                looks straight ahead.
            alpha: opacity of the face over ``background`` (1 = opaque).

        Returns:
            ``(image, mask)``: ``(H, W, 3)`` uint8 RGB and the ``(H, W)`` bool pixels the face
            (mesh, eyes or mouth) covers.

        Raises:
            ValueError: ``vertices`` not ``(V, 3)`` of this rig, a background of another size.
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
        if background is None:
            out = np.full((h, w, 3), 255, np.uint8)
        else:
            bg = _np(background)
            if bg.ndim == 1:
                out = np.empty((h, w, 3), np.uint8)
                out[:] = np.clip(bg, 0, 255).astype(np.uint8)
            else:
                if bg.shape[:2] != (h, w):
                    raise ValueError(f"background image must be ({h}, {w}, 3), got {bg.shape}")
                out = np.array(bg, np.uint8, copy=True)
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
        ids, depth = rasterize_numpy(local, self.faces, (x1 - x0, y1 - y0), perspective=persp,
                                     _faces_t=self._faces_t)
        vv = camera.view(vt).numpy()  # view axes: x right, y up, z towards the viewer
        colors = (self._shade(vv.astype(np.float32)) * 255.0 + 0.5).astype(np.uint8)

        crop = out[y0:y1, x0:x1]
        cmask = ids >= 0
        face_img = crop.copy() if alpha < 1.0 else crop
        face_img[cmask] = colors[ids[cmask]]
        if self.landmarks is not None:
            self._paint_features(face_img, cmask, depth, local[self.landmarks],
                                 vt.numpy()[self.landmarks], gaze)
        if alpha < 1.0:
            import cv2

            blend = cv2.addWeighted(face_img, float(alpha), crop, 1.0 - float(alpha), 0.0)
            np.copyto(crop, blend, where=cmask[..., None])
        mask[y0:y1, x0:x1] = cmask
        return out, mask

    # ----------------------------------------------------------------------------------
    def _paint_features(self, img, mask, depth, lm, lm3, gaze) -> None:
        """Eyes and the inner mouth inside their projected contours (in place).

        ``lm``: ``(68, 3)`` screen points; ``lm3``: ``(68, 3)`` world points (rig units) for
        the depth tolerance.
        """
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
                img[ys, xs] = LASH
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
            col[:] = SCLERA
            col[r2 <= r_iris ** 2] = IRIS
            col[r2 <= (0.45 * r_iris) ** 2] = PUPIL
            img[ys, xs] = col
            mask[ys, xs] = True
        c = list(INNER_MOUTH)
        width3 = float(np.linalg.norm(lm3[c[0]] - lm3[c[4]]))
        region = _region(lm[c], mask, depth, 0.25 * width3, holes)
        if region is not None:
            ys, xs, _ = region
            img[ys, xs] = MOUTH
            mask[ys, xs] = True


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
