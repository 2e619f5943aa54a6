r"""A run's calibration as one value, fitted once from the calibration frames.

:func:`calibrate` takes the first frames of a clip and the solver and returns a
:class:`Calibration`: the camera (given, from the file, or the focal length estimated), the
person's neutral, the read-out's reference of that neutral with its head-pose correction,
and the fused rotation's offset. The tracker applies it to the solver and passes it to the
read-out and the rotation; ``track_state.npz`` is its file (:meth:`Calibration.save`,
:meth:`Calibration.load`), which ``--resume`` and ``--neutral`` read back.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

__all__ = ["Calibration", "calibrate", "calibration_window", "estimate_focal", "focal_from_fov",
           "FOCAL_GRID", "READOUT_POSE_FRAMES", "NO_NEUTRAL_ACTIVATION"]

#: focal lengths tried, in units of max(W, H)
FOCAL_GRID = (0.5, 0.65, 0.8, 1.0, 1.25, 1.6, 2.0, 2.6, 3.5)
#: calibration frames (evenly spaced) the read-out's head-pose correction is fitted on; a
#: calibration with fewer face frames gets none (docs/tracking.md, "Head pose and the read-out")
READOUT_POSE_FRAMES = 64
#: the least expressive calibration frames summing to more weight than this (against the
#: rig's neutral) trigger the no-neutral warning (docs/tracking.md, "A clip without a neutral")
NO_NEUTRAL_ACTIVATION = 14.0
#: calibration frames the fused rotation's offset is fitted on
ROTATION_FRAMES = 32


@dataclass
class Calibration:
    """What a run learned from its calibration frames.

    Attributes:
        neutral: ``(K, 3)`` the person's neutral landmarks (rig frame, rig units).
        camera: ``(3, 3)`` intrinsics (pixels), or ``None`` (a neutral from another clip:
            the camera is resolved as for a fresh run).
        focal_source: ``"given"``, ``"file"``, ``"estimated"`` or ``"default"``.
        neutral_frames: the frames the neutral was estimated from (``None``: given).
        neutral_activation: how expressive those frames look against the rig's neutral.
        readout_reference: :class:`~torchface.video.fitting.readout.ReadoutReference`
            (with the head-pose correction where one was fitted), or ``None``.
        rotation_offset: ``(3, 3)`` float64, the fused rotation's offset, or ``None``.
    """

    neutral: Tensor
    camera: Tensor | None = None
    focal_source: str = "default"
    neutral_frames: Tensor | None = None
    neutral_activation: float = float("nan")
    readout_reference: object = None
    rotation_offset: Tensor | None = None

    def save(self, path, *, scheme: str, fps: float, image_size, options: dict) -> None:
        """Write ``track_state.npz`` (atomically: a killed write leaves the old file).

        Args:
            scheme, fps, image_size: the run's (kept beside the calibration).
            options: the run's options as JSON (:meth:`TrackOptions.to_json`).
        """
        from torchface.io.atomic import atomic_path

        extra = {} if self.readout_reference is None else self.readout_reference.arrays()
        if self.rotation_offset is not None:
            extra["rotation_offset"] = self.rotation_offset.cpu().numpy()
        if self.camera is not None:
            extra["camera"] = self.camera.cpu().numpy()
        with atomic_path(path) as tmp:
            np.savez(tmp, neutral=self.neutral.cpu().numpy(), **extra,
                     focal_source=np.str_(self.focal_source),
                     neutral_activation=np.float64(self.neutral_activation),
                     scheme=np.str_(scheme), fps=np.float64(fps),
                     image_size=np.asarray(image_size, np.int64),
                     options_json=np.str_(json.dumps(options)))

    @classmethod
    def load(cls, path, dtype=torch.float32, *, camera: bool = True) -> Calibration:
        """Read a ``track_state.npz`` (``camera=False``: leave the camera out, for a neutral
        taken from another clip).

        Raises:
            OSError: the file cannot be read; KeyError / ValueError: it is not a
            ``track_state.npz`` (no ``neutral``, damaged arrays).
        """
        from torchface.video.fitting.readout import ReadoutReference

        with np.load(path, allow_pickle=False) as st:
            cam = torch.from_numpy(np.array(st["camera"])) if camera and "camera" in st.files \
                else None
            return cls(
                neutral=torch.from_numpy(np.array(st["neutral"])).to(dtype), camera=cam,
                focal_source=str(st["focal_source"]) if "focal_source" in st.files else "given",
                neutral_activation=float(st["neutral_activation"])
                if "neutral_activation" in st.files else float("nan"),
                readout_reference=ReadoutReference.from_arrays(st),
                rotation_offset=torch.from_numpy(np.array(st["rotation_offset"]))
                if "rotation_offset" in st.files else None)


def focal_from_fov(fov_deg: float, image_size) -> float:
    """Focal length in pixels of a horizontal field of view ``fov_deg`` over ``W`` pixels."""
    fov = float(fov_deg)
    if not 1.0 <= fov <= 179.0:
        raise ValueError(f"field of view must be within 1..179 degrees, got {fov_deg}")
    return 0.5 * float(image_size[0]) / math.tan(math.radians(fov) / 2)


def calibration_window(items, options) -> list:
    """The calibration frames: the first ``options.calibration_frames`` (or up to the neutral
    frames) counted from the first face on (a face may appear late), read from ``items``
    (``(frame, time_s, points or None)``); the iterator goes on after them.

    Raises:
        ValueError: the source has no frames.
    """
    o = options
    need = o.calibration_frames
    if o.neutral_frame is not None:
        need = max(need, int(o.neutral_frame) + 1)
    if o.neutral_frames is not None:
        need = max(need, o.neutral_frames[1])
    explicit = o.neutral_frame is not None or o.neutral_frames is not None
    pending, first_face = [], None
    for item in items:
        pending.append(item)
        if first_face is None and item[2] is not None:
            first_face = len(pending) - 1
        if len(pending) >= need + (0 if explicit else (first_face or 0)) and (
                first_face is not None or explicit):
            break
    if not pending:
        raise ValueError("the source has no frames")
    return pending


def estimate_focal(solver, points: Tensor, image_size, max_frames: int = 48) -> float:
    """The focal length (pixels) that best explains frames ``points (T, P, D)`` (faces).

    Tries :data:`FOCAL_GRID` x ``max(W, H)``; at each the frames are fitted by one rigid face
    (:meth:`~torchface.video.fitting.solver.SequenceSolver.rigid_residual`) and the error
    kept; a parabola through the best three (in log focal) refines the minimum. The solver's
    camera is left at the result.
    """
    if points.shape[0] > max_frames:
        points = points[torch.linspace(0, points.shape[0] - 1, max_frames).long()]
    base = max(image_size)
    cx, cy = (float(v) / 2 for v in image_size)
    errs = []
    for g in FOCAL_GRID:
        f = g * base
        solver.set_camera(torch.tensor([[f, 0, cx], [0, f, cy], [0, 0, 1]]))
        errs.append(solver.rigid_residual(points))
    k = int(np.argmin(errs))
    logf = np.log(np.asarray(FOCAL_GRID) * base)
    best = float(logf[k])
    if 0 < k < len(errs) - 1:
        a, b, c = errs[k - 1], errs[k], errs[k + 1]
        den = a - 2 * b + c
        if den > 0:
            h = (logf[k + 1] - logf[k - 1]) / 2
            best = float(logf[k] + np.clip(0.5 * h * (a - c) / den, -h, h))
    f = float(np.exp(best))
    solver.set_camera(torch.tensor([[f, 0, cx], [0, f, cy], [0, 0, 1]]))
    return f


def _readout_reference(solver, readout, P, frames, first_index, neutral_frame):
    """The person's neutral in the read-out's terms from the neutral frames' fit, or
    ``(None, why)``."""
    from torchface.video.fitting.readout import neutral_reference

    if solver.neutral_frames is not None:
        wanted = [int(f) for f in torch.as_tensor(solver.neutral_frames).flatten()]
    elif neutral_frame is not None:
        wanted = [int(neutral_frame)]
    else:
        return None, "off: no neutral frames (fit='alternate')"
    where = {f: j for j, f in enumerate(frames)}
    pos = [where[f] for f in wanted if f in where]
    try:
        return neutral_reference(solver, torch.from_numpy(P[pos]), readout.ref3), None
    except ValueError as exc:
        return None, f"off: {exc}"


def _readout_pose_correction(solver, readout, reference, P, valid,
                             max_frames: int = READOUT_POSE_FRAMES) -> None:
    """The read-out's head-pose correction (:func:`~torchface.video.fitting.readout.
    pose_correction`) from ``max_frames`` evenly spaced calibration frames with all points
    (none with fewer), kept in ``reference``."""
    from torchface.video.fitting.readout import head_direction, pose_correction

    idx = np.nonzero(valid & np.isfinite(P).all(-1).all(-1))[0]
    if idx.size < max_frames:
        return
    idx = idx[np.linspace(0, idx.size - 1, max_frames).round().astype(int)]
    pts = torch.from_numpy(P[idx])
    r = solver.solve(pts)
    with torch.no_grad():
        fitted = solver.project_fitted(r["pose"], r["weights"])
        read = readout(pts, fitted, r["weights"], reference)
    d = head_direction(r["pose"].double())
    reference.pose_centre, reference.pose_slope = pose_correction(read.double(), d)
    reference.pose_range = torch.stack([d.min(0).values, d.max(0).values])


def rotation_offset(solver, points: Tensor, max_frames: int = ROTATION_FRAMES):
    """The fused rotation's offset ``(3, 3)`` from (up to ``max_frames`` evenly spaced)
    calibration face frames ``points (n, P, 3)``, or ``(None, why)`` when none has depth."""
    from torchface.geometry.camera import axis_angle_to_matrix
    from torchface.video.fitting.orientation import (
        MIN_POINTS,
        network_rotation,
        ray_rotation,
    )
    from torchface.video.fitting.orientation import rotation_offset as offset_of

    net_pts = torch.as_tensor(points, dtype=torch.float64)[:, solver.point_ids]
    keep = torch.isfinite(net_pts).all(-1).sum(-1) >= MIN_POINTS
    if int(keep.sum()) == 0:
        return None, "fit: no calibration frame has the network's depth"
    idx = torch.nonzero(keep).flatten()
    if idx.numel() > max_frames:
        idx = idx[torch.linspace(0, idx.numel() - 1, max_frames).long()]
    pose = solver.solve(points[idx])["pose"].double()
    net = ray_rotation(pose[:, 3:]) @ network_rotation(net_pts[idx],
                                                       solver.lifter.rig_neutral.double())
    return offset_of(axis_angle_to_matrix(pose[:, :3]), net), None


def calibrate(solver, P: np.ndarray, valid: np.ndarray, frames: list, options, *,
              estimate: bool, focal_source: str, readout=None, rotation: bool = False):
    """Fit a run's :class:`Calibration` on its calibration frames, once.

    Args:
        solver: the run's :class:`~torchface.video.fitting.solver.SequenceSolver` (left
            calibrated: its camera and neutral set).
        P: ``(n, points, dim)`` float32 landmarks of the calibration frames (NaN missing);
            valid: ``(n,)`` which have a face; frames: their frame indices.
        options: the run's :class:`~torchface.video.tracking.options.TrackOptions`.
        estimate: estimate the focal length; focal_source: where the camera came from.
        readout: the run's :class:`~torchface.video.fitting.readout.Readout` (or ``None``).
        rotation: fit the fused rotation's offset.

    Returns:
        ``(calibration, notes)``: notes holds ``readout`` / ``rotation`` strings where one of
        them had to be switched off (with why).

    Raises:
        ValueError: the neutral frame has no face.
    """
    notes = {}
    Pt, vt = torch.from_numpy(P), torch.from_numpy(valid)
    if options.neutral_frame is not None and not valid.any():
        raise ValueError(f"neutral frame {options.neutral_frame} has no face")
    if estimate:
        estimate_focal(solver, Pt[vt], solver.image_size)
        focal_source = "estimated"
    solver.calibrate(Pt, vt, options.neutral_frame, frames[0],
                     neutral_frames=options.neutral_frames)
    reference = None
    if readout is not None:
        reference, why = _readout_reference(solver, readout, P, frames, frames[0],
                                            options.neutral_frame)
        if why:
            notes["readout"] = why
        elif options.readout_pose:
            _readout_pose_correction(solver, readout, reference, P, valid)
    offset = None
    if rotation:
        offset, why = rotation_offset(solver, Pt[vt])
        if why:
            notes["rotation"] = why
    cal = Calibration(neutral=solver.lifter.neutral, camera=solver.camera,
                      focal_source=focal_source, neutral_frames=solver.neutral_frames,
                      neutral_activation=float(solver.neutral_activation),
                      readout_reference=reference, rotation_offset=offset)
    return cal, notes
