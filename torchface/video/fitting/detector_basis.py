r"""A detector-aware basis: the rig's shapes as the landmark network reports them.

A face-mesh network reports some motions short (lids, brows, lip corners: docs/tracking.md,
"Against the detector's compression"), so the rig's own deltas fitted to its landmarks read a
full blink as a partial one. Here each shape is rendered at full weight (frontal, as
:func:`~torchface.video.landmarks.schemes.render_neutral` renders the neutral), the network
run on the render with the crop it found on the neutral, and the image motion of each landmark
against the neutral's, mapped back to rig units at the point's depth, becomes that shape's delta
at the landmark (its depth component stays the rig's). The result is cached on disk next to the
correspondence (keyed by the rig, the scheme and the model file).
"""

from __future__ import annotations

import os

import numpy as np
import torch
from torch import Tensor

__all__ = ["detector_deltas", "detector_neutral_offset", "shape_gains"]

_MEMORY: dict = {}
VERSION = "detector-basis-v1"


def detector_deltas(rig, scheme: str, point_ids, vertex_ids, *, models_dir=None,
                    cache: bool = True) -> Tensor:
    """``(N, K, 3)`` deltas of the rig's shapes at the landmarks, as the network sees them.

    Args:
        rig: a :class:`~torchface.core.rig.BlendshapeRig` with triangles.
        scheme: ``"mediapipe468"`` or ``"mediapipe478"``.
        point_ids, vertex_ids: ``(K,)`` the correspondence
            (:func:`~torchface.video.landmarks.schemes.scheme_vertices`).
        models_dir: model cache folder; cache: use and fill the memory / disk caches.

    Returns:
        ``(N, K, 3)`` in rig units, dtype and device of the rig. A shape the network loses the
        face on keeps the rig's own deltas.

    Raises:
        ValueError: a scheme without a network, a rig without triangles.
        ModelNotInstalledError: the network is missing.
    """
    pts, verts, sha = _inputs(rig, scheme, point_ids, vertex_ids, models_dir)
    key = _cache_key(rig, pts, verts, sha)
    disk = _cache_dir() / f"basis_{scheme}_{key}.npy"
    rig_d = rig.deltas[:, torch.as_tensor(verts, device=rig.device)]
    found = _cached(key, disk) if cache else None
    if found is not None:
        return found.to(rig_d)

    view = _NeutralView(rig, scheme, verts, models_dir)
    neutral, rot = view.neutral, view.rot
    out = rig_d.detach().cpu().double().clone().numpy()
    canon_rig = out @ rot.T  # (N, K, 3) in the render's frame: right, up, towards the viewer
    from torchface.video.landmarks.schemes import render_neutral

    for i in range(rig.num_shapes):
        shown = neutral + rig.deltas[i].detach().cpu().double().numpy()
        img, _, _, _ = render_neutral(rig, vertices=shown)
        lm, score, _ = view.detect(img, view.roi, 2)
        if score < 0.5:
            continue
        canon = canon_rig[i].copy()
        canon[:, :2] = view.to_rig_plane(lm[pts, :2] - view.base[pts, :2])
        out[i] = canon @ rot
    result = torch.from_numpy(out)
    if cache:
        _store(key, disk, result)
    return result.to(rig_d)


def detector_neutral_offset(rig, scheme: str, point_ids, vertex_ids, *, models_dir=None,
                            cache: bool = True) -> Tensor:
    """``(K, 3)`` where the network reports the rig's own neutral landmarks, minus the rig's
    landmark vertices, in rig units: the network's static offset on this rig's face (in the
    image plane of a frontal render; depth 0). What a fit of the rig's identity modes to a
    person's neutral starts from
    (:meth:`~torchface.video.fitting.solver.SequenceSolver.identity_neutral`),
    so the network's offset is not asked of the modes.

    Raises: as :func:`detector_deltas`.
    """
    pts, verts, sha = _inputs(rig, scheme, point_ids, vertex_ids, models_dir)
    key = "offset_" + _cache_key(rig, pts, verts, sha)
    disk = _cache_dir() / f"neutral_offset_{scheme}_{key[7:]}.npy"
    found = _cached(key, disk) if cache else None
    if found is not None:
        return found.to(rig.neutral)
    view = _NeutralView(rig, scheme, verts, models_dir)
    canon = np.zeros((len(pts), 3))
    canon[:, :2] = view.to_rig_plane(view.base[pts, :2] - view.p0[:, :2])
    result = torch.from_numpy(canon @ view.rot)
    if cache:
        _store(key, disk, result)
    return result.to(rig.neutral)


def _inputs(rig, scheme: str, point_ids, vertex_ids, models_dir):
    """Check a rig and scheme for the network; ``(point ids, vertex ids, model sha256)``."""
    from torchface.video.landmarks.models import model_sha256
    from torchface.video.landmarks.schemes import SCHEME_MODEL

    if scheme not in SCHEME_MODEL:
        raise ValueError(f"no landmark network for scheme {scheme!r}")
    if rig.faces.numel() == 0:
        raise ValueError("the rig has no triangles: it cannot be rendered")
    pts = np.asarray(torch.as_tensor(point_ids).cpu(), np.int64)
    verts = np.asarray(torch.as_tensor(vertex_ids).cpu(), np.int64)
    file = "mesh" if scheme == "mediapipe468" else "landmarker"
    return pts, verts, model_sha256(file, models_dir)


def _cache_dir():
    from torchface.video.landmarks.schemes import default_cache_dir

    return default_cache_dir()


class _NeutralView:
    """The rig's neutral rendered frontally and run through the network: its landmarks
    (``base``, with the crop ``roi`` they settle on), the render's frame ``rot`` and the
    pixels-per-rig-unit scale at each landmark vertex (``to_rig_plane``)."""

    def __init__(self, rig, scheme: str, verts: np.ndarray, models_dir) -> None:
        from torchface.video.landmarks.detector import Roi, landmark_model
        from torchface.video.landmarks.schemes import (
            EYE_CORNERS,
            SCHEME_MODEL,
            _face_frame,
            _full_ibug68,
            render_neutral,
        )

        self._roi_cls = Roi
        self.neutral = neutral = rig.neutral.detach().cpu().double().numpy()
        ibug = _full_ibug68(rig)
        self.rot, _, _ = _face_frame(neutral, None if ibug is None else ibug.cpu().numpy())
        self.model = landmark_model(models_dir, SCHEME_MODEL[scheme])
        self.corners = EYE_CORNERS[scheme]
        image, to_pixels, _, face_px = render_neutral(rig)
        if ibug is not None:
            p = to_pixels(neutral[ibug.cpu().numpy()])[:, :2]
            roi = Roi.from_points(p, p[36], p[45])
        else:
            s = image.shape[0]
            roi = Roi(center=(s / 2, s / 2), size=face_px * 1.6, angle=0.0)
        self.base, _, self.roi = self.detect(image, roi, 3)
        at = neutral[verts]
        eps = 1e-3
        self.p0 = to_pixels(at)
        self.px_per_unit = np.linalg.norm(to_pixels(at + eps * self.rot[0])[:, :2]
                                          - self.p0[:, :2], axis=1) / eps

    def detect(self, image, roi, passes: int):
        """Run the network ``passes`` times, each on the crop the last one found."""
        from torchface.video.landmarks.schemes import FACE_POINTS

        a, b = self.corners
        for _ in range(passes):
            lm, score = self.model.run(image, roi)
            roi = self._roi_cls.from_points(lm[:FACE_POINTS, :2], lm[a, :2], lm[b, :2])
        return lm, score, roi

    def to_rig_plane(self, duv: np.ndarray) -> np.ndarray:
        """``(K, 2)`` image motion (pixels, ``v`` down) -> the render frame's right and up,
        rig units."""
        duv = np.asarray(duv, np.float64)
        return np.stack([duv[:, 0] / self.px_per_unit, -duv[:, 1] / self.px_per_unit], 1)


def _cache_key(rig, pts: np.ndarray, verts: np.ndarray, model_sha: str) -> str:
    """The caches' key: the rig's neutral and deltas, the correspondence, the model file."""
    import hashlib

    h = hashlib.sha1(VERSION.encode())
    for a in (rig.neutral, rig.deltas):
        h.update(a.detach().cpu().float().contiguous().numpy().tobytes())
    h.update(pts.tobytes() + verts.tobytes() + model_sha.encode())
    return h.hexdigest()[:20]


def _cached(key: str, disk) -> Tensor | None:
    """The basis of ``key`` from memory or from ``disk``, or ``None``."""
    if key in _MEMORY:
        return _MEMORY[key]
    if disk.is_file():
        try:
            out = torch.from_numpy(np.load(disk))
            _MEMORY[key] = out
            return out
        except (OSError, ValueError):
            pass
    return None


def _store(key: str, disk, result: Tensor) -> None:
    """Keep ``result`` in memory and on ``disk`` (written atomically; a failure only skips the
    disk)."""
    _MEMORY[key] = result
    try:
        disk.parent.mkdir(parents=True, exist_ok=True)
        tmp = disk.with_suffix(".tmp.npy")
        np.save(tmp, result.numpy())
        os.replace(tmp, disk)
    except OSError:
        pass


def shape_gains(rig_deltas: Tensor, seen: Tensor, lo: float = 0.25, hi: float = 1.0) -> Tensor:
    """``(N,)`` how far the network reports each shape moving, relative to the rig.

    The least-squares scale of the image-plane motion ``seen (N, K, 3)`` onto the rig's
    ``rig_deltas (N, K, 3)``, over the points a shape moves most (over 30 % of its largest
    motion), clamped to ``[lo, hi]``: a scale only, so the rig's directions (and no render
    noise) stay in the basis.
    """
    a, b = rig_deltas[..., :2], seen.to(rig_deltas)[..., :2]
    n = a.norm(dim=-1)
    big = (n > 0.3 * n.amax(-1, keepdim=True)) & (n > 0)
    num = ((a * b).sum(-1) * big).sum(-1)
    den = ((a * a).sum(-1) * big).sum(-1).clamp_min(1e-12)
    return (num / den).clamp(lo, hi)
