"""The read-out's view of one person: the neutral reference and the head-pose correction.

The read-out's inputs have the person's neutral taken out (:class:`ReadoutReference`, made
from the neutral frames by :func:`neutral_reference`), and its reading on frames without a
shape follows the head's pitch and yaw with a person-dependent slope, taken out by
:func:`pose_correction` (fitted per clip on the calibration frames; docs/tracking.md,
"Head pose and the read-out").
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from torchface.video.landmarks.schemes import EYE_CORNERS, FACE_POINTS

__all__ = ["ReadoutReference", "align_3d", "head_direction", "neutral_reference",
           "pose_correction", "POSE_QUANTILE", "POSE_SPREAD"]


def align_3d(points: Tensor, ref: Tensor) -> Tensor:
    """``(T, P, 3)`` each frame's points similarity-aligned (rotation, uniform scale,
    translation; no reflection) to ``ref (P, 3)``, both centred (orthogonal Procrustes): in
    ``ref``'s units, dtype and device of ``points``."""
    from torchface.video.fitting.orientation import project_to_rotation

    x = points - points.mean(-2, keepdim=True)
    rc = ref - ref.mean(-2, keepdim=True)
    M = x.transpose(-1, -2) @ rc
    rot = project_to_rotation(M)
    # tr(rot^T M): the singular values, the last one signed as the rotation needs
    scale = (rot * M).sum((-1, -2)) / (x * x).sum((-1, -2)).clamp_min(1e-12)
    return scale[..., None, None] * (x @ rot)


def _raw(landmarks: Tensor, fitted: Tensor, point_ids: Tensor, ref3: Tensor):
    """The residual ``(T, K, 2)`` and the aligned points ``(T, 468, 3)``, before the
    neutral is taken out (both over the inter-ocular unit)."""
    a, b = EYE_CORNERS["mediapipe478"]  # the same points in both MediaPipe schemes
    iod = (landmarks[:, a, :2] - landmarks[:, b, :2]).norm(dim=-1).clamp_min(1e-9)
    res = (landmarks[:, point_ids, :2] - fitted) / iod[:, None, None]
    pts = align_3d(landmarks[:, :FACE_POINTS, :3], ref3)
    return res, pts / (ref3[a] - ref3[b]).norm()


@dataclass
class ReadoutReference:
    """The person's neutral in the read-out's terms: the mean residual ``(K, 2)`` and the
    mean aligned points ``(468, 3)`` over the neutral frames (:func:`neutral_reference`);
    and, where the run made one, the read-out's head-pose correction (:func:`pose_correction`):
    ``pose_centre (N, 2)`` and ``pose_slope (N, 2)`` per shape, and ``pose_range (2, 2)`` the
    least and greatest head direction it was fitted on, to which a frame's is clamped
    (``None``: no correction)."""

    residual: Tensor
    points: Tensor
    frames: int = 0
    pose_centre: Tensor | None = None
    pose_slope: Tensor | None = None
    pose_range: Tensor | None = None

    _ARRAYS = ("residual", "points", "pose_centre", "pose_slope", "pose_range")

    def arrays(self) -> dict:
        """Its tensors as NumPy arrays named ``readout_<field>`` (those that are set), as a
        ``track_state.npz`` keeps them."""
        return {f"readout_{k}": getattr(self, k).cpu().numpy() for k in self._ARRAYS
                if getattr(self, k) is not None}

    @classmethod
    def from_arrays(cls, arrays) -> ReadoutReference | None:
        """The reference kept by :meth:`arrays` in ``arrays`` (a dict or an ``np.load``
        file), or ``None`` when it holds none."""
        names = arrays.files if hasattr(arrays, "files") else arrays.keys()
        have = {k: torch.from_numpy(arrays[f"readout_{k}"]) for k in cls._ARRAYS
                if f"readout_{k}" in names}
        return cls(**have) if "residual" in have else None


#: the frames below this quantile of a shape's read-out are the ones its pose correction is
#: fitted on (those least likely to hold the shape)
POSE_QUANTILE = 0.5
#: the least spread (radians, about 1 degree) of the head's direction the correction takes as
#: information: a head that turns less than this gets a slope shrunk towards 0
POSE_SPREAD = 0.0175


def head_direction(pose: Tensor) -> Tensor:
    """``(T, 2)`` the ``x, y`` camera-frame components of the head's forward axis (the rig's
    ``+z`` turned by the pose; about ``sin(yaw)`` and ``-sin(pitch)``) for ``(T, 6)`` poses
    (axis-angle radians first). Dtype and device follow ``pose``."""
    from torchface.geometry.camera import axis_angle_to_matrix

    return axis_angle_to_matrix(pose[:, :3])[:, :2, 2]


def pose_correction(read: Tensor, direction: Tensor, quantile: float = POSE_QUANTILE,
                    spread: float = POSE_SPREAD) -> tuple[Tensor, Tensor]:
    """The read-out's dependence on the head's direction, within one clip, to take out.

    On frames without a shape, the read-out of it still follows the head's pitch and yaw a
    little, with a slope that differs from person to person (so no fixed term in the pose
    can take it out; docs/tracking.md, "The read-out's pose correction"). For each shape this
    fits a line from ``direction`` to ``read`` over the frames where the shape reads lowest
    (below its ``quantile``), which are the ones least likely to hold it; the correction
    ``read - (direction - centre) @ slope`` is then zero on average over those frames.
    Choosing the frames on the reading itself (not again on the line's residual) won on the
    training renders.

    Args:
        read: ``(T, N)`` the read-out's weights of a clip's frames (before clamping).
        direction: ``(T, 2)`` the head's direction on those frames (:func:`head_direction`).
        quantile: the share of frames, lowest first, each shape's line is fitted on.
        spread: radians; the line's slope is shrunk towards 0 where the head's direction
            spreads less than this over those frames (a still head says nothing of it).

    Returns:
        ``(centre (N, 2), slope (N, 2))`` in the dtype and on the device of ``read``.

    Raises:
        ValueError: shapes that do not match, or fewer than 4 frames.
    """
    if read.ndim != 2 or direction.shape != (read.shape[0], 2):
        raise ValueError(f"read (T, N) and direction (T, 2) expected, got {tuple(read.shape)} "
                         f"and {tuple(direction.shape)}")
    if read.shape[0] < 4:
        raise ValueError(f"a pose correction needs at least 4 frames, got {read.shape[0]}")
    d = direction.to(read)
    low = read <= torch.quantile(read, quantile, dim=0, keepdim=True)  # (T, N)
    w = low.to(read) / low.sum(0, keepdim=True).clamp_min(1)
    centre = w.T @ d  # (N, 2)
    dc = d[:, None, :] - centre[None]  # (T, N, 2)
    rc = read - (w * read).sum(0, keepdim=True)
    cov = torch.einsum("tn,tni,tnj->nij", w, dc, dc)
    cov = cov + spread ** 2 * torch.eye(2, dtype=read.dtype, device=read.device)
    rhs = torch.einsum("tn,tni,tn->ni", w, dc, rc)
    slope = torch.linalg.solve(cov, rhs[..., None])[..., 0]
    return centre, slope


def neutral_reference(solver, points: Tensor, ref3: Tensor) -> ReadoutReference:
    """The person's neutral in the read-out's terms: the neutral frames ``points
    (T, 478, 3)`` fitted by ``solver`` (a calibrated
    :class:`~torchface.video.fitting.solver.SequenceSolver`), and the means over them of the
    residual
    and of the aligned points (frames with a missing point left out).

    Raises:
        ValueError: no frame with all points.
    """
    pts = torch.as_tensor(points)
    ok = torch.isfinite(pts).all(-1).all(-1)
    if not bool(ok.any()):
        raise ValueError("no neutral frame has all the network's points")
    pts = pts[ok]
    r = solver.solve(pts.to(solver.lifter.neutral.dtype))
    with torch.no_grad():
        fitted = solver.project_fitted(r["pose"], r["weights"])
    x = pts.double()
    res, aligned = _raw(x, fitted.double(), solver.point_ids.to(x.device).long(),
                        torch.as_tensor(ref3).to(x))
    return ReadoutReference(res.mean(0), aligned.mean(0), int(ok.sum()))
