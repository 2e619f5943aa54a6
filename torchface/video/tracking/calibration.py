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
        focal_source: ``"given"``, ``"file"``, ``"estimated"`` (from the frames), ``"prior"``
            (the frames do not constrain it: the field-of-view prior's median) or
            ``"default"``.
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


#: the focal length's prior, log-normal (docs/tracking.md, "The focal estimate when the head
#: barely moves"): its median in units of max(W, H) (45 degrees across the long side: a focal
#: length too short reads perspective as expression, one too long costs little) and the
#: standard deviation of log focal (95 %: 0.5-2.9 x, 90-19 degrees)
FOCAL_PRIOR_MEDIAN = 1.2
FOCAL_PRIOR_SIGMA = 0.45
#: the rigid residual's relative rise counted as one standard deviation (the landmark
#: network's own clip / mirror disagreement on a moving head is 0.5-2 %)
FOCAL_NOISE = 0.01
#: the data's information on log focal, over the prior's, below which the prior's median is
#: the estimate (the network's landmarks of heads turning +-15 degrees: 0.45-1.15; the ICT
#: rig's own 68 points, 1.5 px noise, the tests' head motion: 2.3 and more)
FOCAL_MIN_INFORMATION = 1.6
#: the share of the landmarks (the most rigid, by the solver's rigidity weights) the focal
#: length is scored on
FOCAL_RIGID_SHARE = 0.5


def focal_prior(image_size) -> float:
    """The prior's median focal length (pixels): :data:`FOCAL_PRIOR_MEDIAN` x ``max(W, H)``."""
    return FOCAL_PRIOR_MEDIAN * float(max(image_size))


def fov_of_focal(focal: float, image_size) -> float:
    """Horizontal field of view (degrees) of a focal length ``focal`` (pixels) over ``W``
    pixels (the inverse of :func:`focal_from_fov`)."""
    return math.degrees(2 * math.atan(0.5 * float(image_size[0]) / float(focal)))


@dataclass(frozen=True)
class FocalEvidence:
    """What the calibration frames say about the focal length (:func:`focal_evidence`).

    Attributes:
        focal: pixels, the estimate: the MAP of error and prior (``source == "data"``) or the
            prior's median (``source == "prior"``, the data do not constrain it).
        source: ``"data"`` or ``"prior"``.
        least_error: pixels, where the error alone is least (its spline through the grid: the
            estimate without the prior).
        prior: pixels, the prior's median.
        grid: pixels, the focal lengths tried; errors: the rigid residual (pixels) at each.
        curvature: of the relative error ``e / min(e) - 1`` in log focal, over the prior's
            plausible range (``d^2 / d(log f)^2``).
        information: the data's information on log focal over the prior's
            (``curvature / FOCAL_NOISE`` against ``2 / FOCAL_PRIOR_SIGMA^2``); below
            :data:`FOCAL_MIN_INFORMATION` the prior's median is taken.
        rise: the relative error's largest rise over the plausible range.
        sigma_log: the posterior's standard deviation of log focal (the prior's where
            ``source == "prior"``).
        frames: calibration frames used.
    """

    focal: float
    source: str
    least_error: float
    prior: float
    grid: tuple
    errors: tuple
    curvature: float
    information: float
    rise: float
    sigma_log: float
    frames: int

    def fov(self, image_size) -> float:
        """The estimate's horizontal field of view (degrees)."""
        return fov_of_focal(self.focal, image_size)

    def as_dict(self) -> dict:
        """Plain numbers (lists for ``grid`` / ``errors``), for ``run.json``."""
        d = dict(self.__dict__)
        d["grid"], d["errors"] = list(self.grid), list(self.errors)
        return d


def _relative_curve(grid: np.ndarray, errs: np.ndarray):
    """``(x, r)``: log focal and the relative error ``e / min(e) - 1`` of the finite points."""
    ok = np.isfinite(errs) & (errs > 0)
    x, e = np.log(grid[ok]), errs[ok]
    return x, (e / e.min() - 1 if e.size else e)


def _curvature(x: np.ndarray, r: np.ndarray, centre: float, half: float) -> tuple:
    """``(curvature, rise)`` of ``r(x)`` over ``|x - centre| <= half`` (a least-squares
    parabola; all points where fewer than 4 lie inside): a curve that only tilts (the still
    head's) has none."""
    inside = np.abs(x - centre) <= half + 1e-9
    if inside.sum() < 4:
        inside = np.ones_like(inside)
    xi, ri = x[inside] - centre, r[inside]
    c2 = np.polyfit(xi, ri, 2)[0]
    return max(0.0, 2.0 * float(c2)), float(ri.max() - ri.min())


def focal_evidence(solver, points: Tensor, image_size, max_frames: int = 48) -> FocalEvidence:
    """How well frames ``points (T, P, D)`` (faces) constrain the focal length, and the
    estimate that follows (docs/tracking.md, "The focal estimate when the head barely moves").

    At each of :data:`FOCAL_GRID` x ``max(W, H)`` the frames' image points are fitted by one
    rigid face (:meth:`~torchface.video.fitting.solver.SequenceSolver.rigid_residual` on the
    most rigid :data:`FOCAL_RIGID_SHARE` of the points; the network's depth left out). In log
    focal ``x`` the relative error ``r = e / min(e) - 1`` and the prior (log-normal, median
    :data:`FOCAL_PRIOR_MEDIAN` x ``max(W, H)``, sigma :data:`FOCAL_PRIOR_SIGMA`) make
    ``J(x) = r(x) / FOCAL_NOISE + ((x - mu) / sigma)^2``.
    The data's information is the curvature of ``r`` over the prior's plausible range
    (``mu +- 2 sigma``) divided by :data:`FOCAL_NOISE`, against the prior's ``2 / sigma^2``;
    where it is below :data:`FOCAL_MIN_INFORMATION` (a flat or merely tilted curve: a head
    that barely moves) the estimate is the prior's median, else the minimum of ``J``. The
    solver's camera is left at the estimate.
    """
    from scipy.interpolate import CubicSpline

    if points.shape[0] > max_frames:
        points = points[torch.linspace(0, points.shape[0] - 1, max_frames).long()]
    # image points only: the network's depth is a weak-perspective guess (no focal length in
    # it) that pulls the estimate towards the longest focal length tried
    points = points[..., :2]
    if FOCAL_RIGID_SHARE < 1:
        # the most rigid points only: expression the rigid face cannot follow biases the
        # error's least towards longer focal lengths
        rigidity = solver.lifter.rigidity.detach().float().cpu()
        cut = torch.quantile(rigidity, 1 - FOCAL_RIGID_SHARE)
        points = points.clone()
        points[:, solver.point_ids.cpu()[rigidity < cut]] = float("nan")
    base = float(max(image_size))
    cx, cy = (float(v) / 2 for v in image_size)
    grid = np.asarray(FOCAL_GRID, np.float64) * base
    errs = []
    for f in grid:
        solver.set_camera(_intrinsics(f, cx, cy))
        errs.append(float(solver.rigid_residual(points)) if points.shape[0] else math.nan)
    errs = np.asarray(errs, np.float64)
    prior = focal_prior(image_size)
    mu, sig = math.log(prior), FOCAL_PRIOR_SIGMA
    x, r = _relative_curve(grid, errs)
    least, curvature, rise, info = math.nan, 0.0, 0.0, 0.0
    focal, source, sigma_log = prior, "prior", sig
    if x.size >= 3:
        xs = np.linspace(x[0], x[-1], 1024)
        rs = CubicSpline(x, r)(xs) if x.size >= 4 else np.interp(xs, x, r)
        least = float(np.exp(xs[int(np.argmin(rs))]))
        curvature, rise = _curvature(x, r, mu, 2 * sig)
        info = curvature / FOCAL_NOISE / (2 / sig**2)
        if info >= FOCAL_MIN_INFORMATION:
            J = rs / FOCAL_NOISE + ((xs - mu) / sig) ** 2
            focal, source = float(np.exp(xs[int(np.argmin(J))])), "data"
            sigma_log = math.sqrt(2.0 / (curvature / FOCAL_NOISE + 2 / sig**2))
    solver.set_camera(_intrinsics(focal, cx, cy))
    return FocalEvidence(focal=focal, source=source, least_error=least, prior=prior,
                         grid=tuple(float(g) for g in grid),
                         errors=tuple(float(e) for e in errs), curvature=curvature,
                         information=float(info), rise=rise, sigma_log=sigma_log,
                         frames=int(points.shape[0]))


def _intrinsics(f: float, cx: float, cy: float) -> Tensor:
    return torch.tensor([[f, 0, cx], [0, f, cy], [0, 0, 1]])


def estimate_focal(solver, points: Tensor, image_size, max_frames: int = 48) -> float:
    """The focal length (pixels) for face frames ``points (T, P, D)``: :func:`focal_evidence`'s
    estimate (the MAP of the rigid-fit error and a field-of-view prior, or the prior's median
    where the frames do not constrain it). The solver's camera is left at the result, and
    the :class:`FocalEvidence` kept as ``solver.focal_evidence``."""
    ev = focal_evidence(solver, points, image_size, max_frames)
    solver.focal_evidence = ev
    return ev.focal


def _readout_reference(solver, readout, P, frames, neutral_frame):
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
        evidence = getattr(solver, "focal_evidence", None)
        # "prior": the frames do not constrain the focal length (a still head), its prior taken
        focal_source = "prior" if evidence is not None and evidence.source == "prior" \
            else "estimated"
    solver.calibrate(Pt, vt, options.neutral_frame, frames[0],
                     neutral_frames=options.neutral_frames)
    reference = None
    if readout is not None:
        reference, why = _readout_reference(solver, readout, P, frames,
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
