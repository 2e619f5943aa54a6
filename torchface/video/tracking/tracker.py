r"""Frame-by-frame expression reproduction: a face video (or landmark track) -> weights per frame.

Per frame: landmarks -> head pose and weights
(:class:`~torchface.video.fitting.solver.SequenceSolver`,
by default a joint fit of both to the image). Then, over the sequence
(:class:`SequenceTracker`):

* **The camera.** The focal length is the one given (``focal``, or ``fov`` in degrees), else
  the intrinsics a landmark file carries, else estimated from the sequence: the face's shape is
  the same in every frame, and only the right focal length lets one shape explain how the
  landmarks move as the head turns and nears; the frames of the calibration window are fitted
  at focal lengths from 0.5 to 3.5 x ``max(W, H)`` and the one of least reprojection error is
  kept (:meth:`SequenceTracker.estimate_focal`). ``estimate_focal=False``: ``max(W, H)``.
* **The person's neutral** is estimated once from the first ``calibration_frames`` frames
  (:meth:`~torchface.video.fitting.solver.SequenceSolver.neutral_from`: the expression fitted is
  taken
  out of each frame's lifted landmarks, and the median over the least expressive frames kept),
  or from the frames ``neutral_frames=(a, b)``, or frame ``neutral_frame``, or given
  (``neutral``). A warning says when even the least expressive frames look expressive (a clip
  without a neutral face: give one).
* **Head rotation.** For the MediaPipe schemes the fit's rotation is averaged with the one
  the network's own 3D points give, shifted onto the fit's over the calibration frames
  (:mod:`torchface.video.fitting.orientation`; ``rotation="fit"``: the fit's alone).
* **Smoothing without lag.** A Whittaker smoother (:func:`~torchface.video.fitting.smoothing.
  whittaker_smooth`, symmetric in time, ``smooth`` its time scale in frames; 0 switches it off)
  on the weights and the pose; weights clamped back into the box afterwards.
* **Frames without a face** are flagged (``face_found = False``) and take no part in the
  smoothing fit. Inside a gap their weights and pose are *interpolated* between the face frames
  around it when the next face appears within the look-ahead window, otherwise *held*; before
  the first face the weights are 0 and the pose a frontal face at a nominal distance. A frame
  with some NaN landmarks is a frame with those points missing, not a face-less frame.
* **Streaming.** :class:`SequenceTracker` yields :class:`TrackChunk` s of ``chunk_size``
  frames and keeps only the look-ahead window in memory (landmarks and per-frame results, never
  the images); :func:`track` collects them into one :class:`TrackResult`.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import torch

from torchface.video.fitting.smoothing import _fill, smoothing_margin
from torchface.video.fitting.solver import SequenceSolver, correspondence
from torchface.video.landmarks.schemes import EYE_CORNERS, SCHEMES
from torchface.video.landmarks.streams import LANDMARK_SUFFIXES, LandmarkStream
from torchface.video.tracking.results import TrackChunk, TrackInfo, TrackResult

__all__ = [
    "track",
    "track_iter",
    "SequenceTracker",
    "SequenceSolver",
    "TrackResult",
    "TrackChunk",
    "TrackInfo",
    "SCHEME_POINTS",
    "EYE_CORNERS",
    "LANDMARK_SUFFIXES",
]

#: landmark count of each scheme (:data:`torchface.video.landmarks.schemes.SCHEMES`)
SCHEME_POINTS = SCHEMES
#: the least expressive calibration frames summing to more weight than this (fitted against
#: the rig's neutral) trigger the no-neutral warning. A weak test: another ICT identity alone
#: gives 2-3.5 (tests/test_sequence.py), real people 8-11 whether the clip rests or not
#: (py-feat's single_face.mp4 10.7, WolfgangLanger_Pexels.mp4, which never rests, 8.7), so it
#: fires only far beyond those; TrackInfo.neutral_activation carries the value
NO_NEUTRAL_ACTIVATION = 14.0
#: what ``rotation=`` takes: the fused rotation (:mod:`torchface.video.fitting.orientation`) or the
#: fit's alone
ROTATIONS = ("fused", "fit")
#: calibration frames (evenly spaced) the read-out's head-pose correction is fitted on; a
#: calibration with fewer face frames gets none (too few frames without each shape to fit a
#: line on: a 36-frame clip holding a lowered brow in 20 of them read 0.12 at rest and 0.50
#: held with one, 0.05 and 0.73 without)
READOUT_POSE_FRAMES = 64
#: focal lengths tried, in units of max(W, H)
FOCAL_GRID = (0.5, 0.65, 0.8, 1.0, 1.25, 1.6, 2.0, 2.6, 3.5)

_correspondence = correspondence  # the name synthetic.py and older code import


def focal_from_fov(fov_deg: float, image_size) -> float:
    """Focal length in pixels of a horizontal field of view ``fov_deg`` over ``W`` pixels."""
    fov = float(fov_deg)
    if not 1.0 <= fov <= 179.0:
        raise ValueError(f"field of view must be within 1..179 degrees, got {fov_deg}")
    return 0.5 * float(image_size[0]) / math.tan(math.radians(fov) / 2)


class SequenceTracker:
    """One tracking run over a sequence: iterate over it for its :class:`TrackChunk` s.

    Args: as :func:`track`, plus
        chunk_size: frames per yielded chunk (and per solver batch).
        start: first frame to yield (``--resume``); earlier frames are read again only for
            the smoother's look-behind (and the calibration when ``neutral`` is not given).
        neutral: ``(K, 3)`` a neutral estimated before (skips the calibration).
        readout_reference: with ``neutral``, the same run's
            :class:`~torchface.video.fitting.readout.ReadoutReference` (``TrackInfo.
            readout_reference``), so the read-out stays on (``--resume``).
        rotation_offset: with ``neutral``, the same run's ``(3, 3)``
            ``TrackInfo.rotation_offset``, so the fused rotation stays on (``--resume``).
        readout_pose: take the read-out's dependence on the head's direction out, fitted on
            the calibration frames (:func:`~torchface.video.fitting.readout.pose_correction`;
            default;
            a calibration with fewer than :data:`READOUT_POSE_FRAMES` face frames gets none).

    Attributes:
        info: the run's :class:`TrackInfo` (complete once the first chunk is out).
        solver: the :class:`~torchface.video.fitting.solver.SequenceSolver`.

    Raises:
        ValueError: bad options, an unreadable source, a rig without the needed landmarks.
    """

    def __init__(self, source, rig, *, smooth=1.0, neutral_frame=None, neutral_frames=None,
                 solver="exact", lam=None, gamma=0.0, focal=None, fov=None, scheme=None,
                 iterations=3, chunk_size=256, calibration_frames=300, start=0, neutral=None,
                 tracker=None, fit="joint", refit=True, estimate_focal=True,
                 basis="gain", neutral_model="free", readout="auto",
                 readout_reference=None, rotation="fused", rotation_offset=None,
                 readout_pose=True) -> None:
        if smooth < 0:
            raise ValueError(f"smooth must be >= 0, got {smooth}")
        if chunk_size < 1:
            raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
        if rotation not in ROTATIONS:
            raise ValueError(f"rotation must be one of {ROTATIONS}, got {rotation!r}")
        if neutral_frames is not None:
            a, b = (int(v) for v in neutral_frames)
            if not 0 <= a < b:
                raise ValueError(f"neutral_frames must be A:B with 0 <= A < B, got {a}:{b}")
            neutral_frames = (a, b)
        self.rig = rig = as_rig(rig)
        self.smooth = float(smooth)
        self.chunk_size = int(chunk_size)
        self.start = int(start)
        self.neutral_frame, self.neutral_frames = neutral_frame, neutral_frames
        self.calibration_frames = max(int(calibration_frames), 1)
        self.readout_pose = bool(readout_pose)
        self.stream = LandmarkStream(source, scheme, tracker)
        scheme = self.stream.resolve_scheme(rig, correspondence)
        size = self.stream.image_size
        if focal is not None and fov is not None:
            raise ValueError("give focal or fov, not both")
        camera, origin = None, "default"
        if fov is not None:
            focal, origin = focal_from_fov(fov, size), "given"
        elif focal is not None:
            origin = "given"
        elif self.stream.camera is not None:
            camera, origin = self.stream.camera, "file"
        self.solver = SequenceSolver(rig, scheme, size, focal=focal, camera=camera, lam=lam,
                                     gamma=gamma, solver=solver, iterations=iterations,
                                     fit=fit, refit=refit, basis=basis,
                                     neutral_model=neutral_model)
        self._estimate = origin == "default" and bool(estimate_focal) and neutral is None
        self.margin = smoothing_margin(self.smooth)
        self.info = TrackInfo(fps=self.stream.fps, image_size=size, scheme=scheme,
                              camera=self.solver.camera, length=self.stream.length,
                              focal_source=origin, margin=self.margin, solver=self.solver,
                              frame_source=self.stream.frame_source)
        self._neutral = None if neutral is None else torch.as_tensor(neutral, dtype=rig.dtype)
        self._readout = self._resolve_readout(readout, scheme, readout_reference)
        # the resumed run's reference; otherwise made at calibration
        self._reference = readout_reference if (self._readout is not None
                                                and self._neutral is not None) else None
        self.info.readout_reference = self._reference
        self._dim = 3 if scheme.startswith("mediapipe") else 2
        self._offset = None  # the fused rotation's offset (3, 3), made at calibration
        if rotation == "fit":
            self.info.rotation = "fit"
        elif self._dim != 3:
            self.info.rotation = f"fit: the {scheme} points have no depth"
        elif self._neutral is not None and rotation_offset is None:
            self.info.rotation = "fit: a neutral was given without its rotation offset"
        else:
            self.info.rotation = "fused"
            if rotation_offset is not None:
                self._offset = torch.as_tensor(rotation_offset, dtype=torch.float64)
        self.info.rotation_offset = self._offset
        self._points = SCHEMES[scheme]
        # the look-behind / look-ahead window of per-frame results, and what a gap holds
        self._buf = {k: [] for k in ("frames", "times", "valid", "points", "pose", "weights",
                                     "rms")}
        self._hold_w = np.zeros(rig.num_shapes)
        self._hold_p = self.solver.rest_pose.double().numpy()
        self._have_hold = False
        self._next_emit = self.start

    # ------------------------------------------------------------------------ read-out
    def _resolve_readout(self, readout, scheme, reference=None):
        """The :class:`~torchface.video.fitting.readout.Readout` to use, or ``None``;
        ``info.readout`` says which and, when none, why."""
        from torchface.video.fitting.readout import Readout, shipped_readout

        sol = self.solver
        if readout is None or readout is False or readout == "off":
            self.info.readout = "off"
            return None
        explicit = readout != "auto"
        if not explicit:
            model = shipped_readout()
            if model is None:
                self.info.readout = "off: the shipped read-out file is missing"
                return None
        elif isinstance(readout, Readout):
            model = readout
        elif isinstance(readout, (str, Path)):
            model = Readout.load(readout)
        else:
            raise ValueError(f"readout must be 'auto', 'off', None, a path or a Readout, got "
                             f"{readout!r}")
        why = model.applies_to(scheme, sol.point_ids, sol.vertex_ids, self.rig.names)
        if why is None and self._neutral is not None and reference is None:
            why = "a neutral was given without its read-out reference"
        if why is not None:
            if explicit:
                raise ValueError(f"the read-out does not apply: {why}")
            self.info.readout = f"off: {why}"
            return None
        self.info.readout = "on" + (f" ({readout})" if explicit
                                    and isinstance(readout, (str, Path)) else "")
        return model

    def _readout_reference(self, pending, P) -> None:
        """The person's neutral in the read-out's terms, from the neutral frames' fit."""
        from torchface.video.fitting.readout import neutral_reference

        sol = self.solver
        if sol.neutral_frames is not None:
            frames = [int(f) for f in torch.as_tensor(sol.neutral_frames).flatten()]
        elif self.neutral_frame is not None:
            frames = [int(self.neutral_frame)]
        else:
            self._readout, self.info.readout = None, "off: no neutral frames (fit='alternate')"
            return
        where = {item[0]: j for j, item in enumerate(pending)}
        pos = [where[f] for f in frames if f in where]
        try:
            self._reference = neutral_reference(sol, torch.from_numpy(P[pos]),
                                                self._readout.ref3)
        except ValueError as exc:
            self._readout, self.info.readout = None, f"off: {exc}"
        self.info.readout_reference = self._reference

    def _readout_pose_correction(self, P: np.ndarray, valid: np.ndarray,
                                 max_frames: int = READOUT_POSE_FRAMES) -> None:
        """The read-out's head-pose correction (:func:`~torchface.video.fitting.readout.
        pose_correction`) from ``max_frames`` evenly spaced calibration frames with all
        points (none with fewer), kept in the read-out reference."""
        from torchface.video.fitting.readout import head_direction, pose_correction

        full = valid & np.isfinite(P).all(-1).all(-1)
        idx = np.nonzero(full)[0]
        if idx.size < max_frames:
            return
        if idx.size > max_frames:
            idx = idx[np.linspace(0, idx.size - 1, max_frames).round().astype(int)]
        sol = self.solver
        pts = torch.from_numpy(P[idx])
        r = sol.solve(pts)
        with torch.no_grad():
            fitted = sol.project_fitted(r["pose"], r["weights"])
            read = self._readout(pts, fitted, r["weights"], self._reference)
        d = head_direction(r["pose"].double())
        centre, slope = pose_correction(read.double(), d)
        self._reference.pose_centre, self._reference.pose_slope = centre, slope
        self._reference.pose_range = torch.stack([d.min(0).values, d.max(0).values])

    def _apply_readout(self, points, pose, weights) -> np.ndarray:
        """``(B, N)`` the read-out's weights for face frames ``points (B, P, D)`` fitted with
        ``pose (B, 6)`` and ``weights (B, N)``, clamped to the rig's box (before the
        smoother, which then treats them as the fit's)."""
        sol = self.solver
        with torch.no_grad():
            fitted = sol.project_fitted(pose, weights)
            w = self._readout(torch.from_numpy(points), fitted, weights, self._reference,
                              pose if self.readout_pose else None)
        w = w.double().numpy()
        if sol.lower is not None or sol.upper is not None:
            w = np.clip(w, sol.lower, sol.upper)
        return w

    # ------------------------------------------------------------------------ rotation
    def _network_points(self, points: np.ndarray | torch.Tensor) -> torch.Tensor:
        """``(B, K, 3)`` float64: the network's points at the rig's landmark vertices."""
        return torch.as_tensor(points, dtype=torch.float64)[:, self.solver.point_ids]

    def _rotation_offset(self, points: torch.Tensor, max_frames: int = 32) -> None:
        """The fused rotation's offset from (up to ``max_frames`` evenly spaced) calibration
        frames ``points (n, P, 3)`` with a face."""
        from torchface.geometry.camera import axis_angle_to_matrix
        from torchface.video.fitting.orientation import (
            MIN_POINTS,
            network_rotation,
            ray_rotation,
            rotation_offset,
        )

        sol = self.solver
        net_pts = self._network_points(points)
        keep = torch.isfinite(net_pts).all(-1).sum(-1) >= MIN_POINTS
        if int(keep.sum()) == 0:
            self.info.rotation = "fit: no calibration frame has the network's depth"
            return
        idx = torch.nonzero(keep).flatten()
        if idx.numel() > max_frames:
            idx = idx[torch.linspace(0, idx.numel() - 1, max_frames).long()]
        pose = sol.solve(points[idx])["pose"].double()
        R = axis_angle_to_matrix(pose[:, :3])
        net = ray_rotation(pose[:, 3:]) @ network_rotation(
            net_pts[idx], sol.lifter.rig_neutral.double())
        self._offset = rotation_offset(R, net)
        self.info.rotation_offset = self._offset

    def _fuse_rotation(self, points: np.ndarray, pose: torch.Tensor,
                       weights: torch.Tensor) -> np.ndarray:
        """``(B, 6)`` float64 poses with the fused rotation (face frames only)."""
        from torchface.video.fitting.orientation import fuse_pose

        L = self.solver.lifter
        with torch.no_grad():
            centre = L.shape(weights.to(L.deltas)).double().mean(-2)
            out = fuse_pose(pose.double(), self._network_points(points),
                            L.rig_neutral.double(), centre, self._offset)
        return out.numpy()

    # ------------------------------------------------------------------------ calibration
    def _stack(self, items):
        """``(P (n, points, dim) float32 with NaN where missing, valid (n,) bool)``."""
        P = np.full((len(items), self._points, self._dim), np.nan, np.float32)
        valid = np.zeros(len(items), bool)
        for j, (_, _, p) in enumerate(items):
            if p is not None:
                # a 2D track of a 3D scheme: no z (NaN), not a flat face at z = 0
                n = min(p.shape[-1], self._dim)
                P[j, :, :n] = p[:, :n]
                valid[j] = True
        return P, valid

    def _read_calibration(self, items) -> list:
        """The first frames from the first face on (a face may appear late)."""
        need = self.calibration_frames
        if self.neutral_frame is not None:
            need = max(need, int(self.neutral_frame) + 1)
        if self.neutral_frames is not None:
            need = max(need, self.neutral_frames[1])
        pending, first_face = [], None
        for item in items:
            pending.append(item)
            if first_face is None and item[2] is not None:
                first_face = len(pending) - 1
            explicit = self.neutral_frame is not None or self.neutral_frames is not None
            if len(pending) >= need + (0 if explicit else (first_face or 0)) and (
                    first_face is not None or explicit):
                break
        if not pending:
            raise ValueError("the source has no frames")
        return pending

    def estimate_focal(self, points: torch.Tensor, max_frames: int = 48) -> float:
        """The focal length (pixels) that best explains frames ``points (T, P, D)`` (faces).

        Tries :data:`FOCAL_GRID` x ``max(W, H)``; at each the frames are fitted by one rigid
        face (:meth:`~torchface.video.fitting.solver.SequenceSolver.rigid_residual`) and the error
        kept; a parabola through the best three
        (in log focal) refines the minimum. The solver's camera is left at the result.
        """
        sol = self.solver
        if points.shape[0] > max_frames:
            points = points[torch.linspace(0, points.shape[0] - 1, max_frames).long()]
        base = max(self.stream.image_size)
        cx, cy = (float(v) / 2 for v in self.stream.image_size)
        errs = []
        for g in FOCAL_GRID:
            f = g * base
            sol.set_camera(torch.tensor([[f, 0, cx], [0, f, cy], [0, 0, 1]]))
            errs.append(sol.rigid_residual(points))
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
        sol.set_camera(torch.tensor([[f, 0, cx], [0, f, cy], [0, 0, 1]]))
        return f

    def _calibrate(self, pending) -> None:
        sol = self.solver
        P, valid = self._stack(pending)
        Pt, vt = torch.from_numpy(P), torch.from_numpy(valid)
        if self.neutral_frame is not None and not valid.any():
            raise ValueError(f"neutral frame {self.neutral_frame} has no face")
        if not valid.any():  # no face anywhere: nothing to calibrate from
            if self.info.rotation == "fused":
                self.info.rotation = "fit: no calibration frame has a face"
            return
        if self._estimate:
            self.estimate_focal(Pt[vt])
            self.info.focal_source = "estimated"
            self.info.camera = sol.camera
        sol.calibrate(Pt, vt, self.neutral_frame, pending[0][0],
                      neutral_frames=self.neutral_frames)
        if self._readout is not None:
            self._readout_reference(pending, P)
        if self._readout is not None and self.readout_pose:
            self._readout_pose_correction(P, valid)
        if self.info.rotation == "fused":
            self._rotation_offset(Pt[vt])
        self.info.neutral_frames = sol.neutral_frames
        self.info.neutral_activation = sol.neutral_activation
        if sol.neutral_activation > NO_NEUTRAL_ACTIVATION:
            warnings.warn(
                f"the clip's least expressive frames still look expressive (weights summing "
                f"to {sol.neutral_activation:.2f}): it may hold no neutral face; give one with "
                "neutral_frames=(A, B) / --neutral-frames A:B, or a neutral from another clip",
                stacklevel=3)

    # ------------------------------------------------------------------------ per batch
    def _solve_batch(self, batch) -> None:
        sol, buf = self.solver, self._buf
        P, valid = self._stack(batch)
        n, N = len(batch), self.rig.num_shapes
        pose, w, rms = np.zeros((n, 6)), np.zeros((n, N)), np.full(n, np.nan)
        if valid.any():
            r = sol.solve(torch.from_numpy(P[valid]))
            pose[valid] = r["pose"].double().numpy()
            w[valid] = r["weights"].double().numpy()
            if self._readout is not None and self._reference is not None:
                w[valid] = self._apply_readout(P[valid], r["pose"], r["weights"])
            if self._offset is not None:
                pose[valid] = self._fuse_rotation(P[valid], r["pose"], r["weights"])
            rms[valid] = r["rms"].double().numpy()
        buf["frames"] += [b[0] for b in batch]
        buf["times"] += [b[1] for b in batch]
        for k, v in (("valid", valid), ("points", P), ("pose", pose), ("weights", w),
                     ("rms", rms)):
            buf[k].append(v)

    def _emit(self, final: bool) -> TrackChunk | None:
        sol, buf, margin = self.solver, self._buf, self.margin
        frames = np.asarray(buf["frames"])
        if frames.size == 0:
            return None
        last, lo = frames[-1], self._next_emit
        hi = lo + self.chunk_size
        if not final and last < hi - 1 + margin:
            return None
        hi = min(hi, last + 1)
        if hi <= lo:
            return None
        arrays = {k: np.concatenate(buf[k]) for k in ("valid", "points", "pose", "weights",
                                                       "rms")}
        times = np.asarray(buf["times"])
        sl = slice(np.searchsorted(frames, lo - margin), np.searchsorted(frames, hi + margin))
        out = slice(np.searchsorted(frames, lo) - sl.start, np.searchsorted(frames, hi) - sl.start)
        valid = arrays["valid"][sl]
        # a leading gap holds the last emitted values (rest before the first face ever)
        pose = _fill(arrays["pose"][sl], valid, self.smooth, self._hold_p, self._hold_p)[out]
        weights = _fill(arrays["weights"][sl], valid, self.smooth, self._hold_w,
                        self._hold_w)[out]
        if sol.lower is not None or sol.upper is not None:
            weights = np.clip(weights, sol.lower, sol.upper)
        v_out = valid[out]
        pts = arrays["points"][sl][out]
        dtype = self.rig.dtype
        pose_t, w_t = torch.from_numpy(pose).to(dtype), torch.from_numpy(weights).to(dtype)
        with torch.no_grad():
            fitted = sol.project_fitted(pose_t, w_t)
        obs = torch.from_numpy(pts[:, sol.point_ids.numpy(), :2]).to(dtype)
        resid = (fitted - obs).norm(dim=-1).nanmean(-1)
        resid[~torch.from_numpy(v_out)] = float("nan")
        chunk = TrackChunk(
            frames=torch.from_numpy(frames[sl][out].astype(np.int64)),
            times=torch.from_numpy(times[sl][out].astype(np.float64)),
            weights=w_t, pose=pose_t, face_found=torch.from_numpy(v_out.copy()),
            landmarks=torch.from_numpy(pts.copy()), fitted=fitted, residual_px=resid,
            rms=torch.from_numpy(arrays["rms"][sl][out]).to(dtype),
        )
        if v_out.any() or self._have_hold:
            self._hold_w, self._hold_p, self._have_hold = weights[-1], pose[-1], True
        self._next_emit = hi
        # drop what no later window needs
        keep = np.searchsorted(frames, hi - margin)
        buf["frames"], buf["times"] = buf["frames"][keep:], buf["times"][keep:]
        for k, v in arrays.items():
            buf[k] = [v[keep:]]
        return chunk

    def _batches(self, pending, items):
        first = max(0, self.start - self.margin)
        batch = []
        for source in (pending, items):
            for item in source:
                if item[0] < first:
                    continue
                batch.append(item)
                if len(batch) == self.chunk_size:
                    yield batch
                    batch = []
        if batch:
            yield batch

    def __iter__(self) -> Iterator[TrackChunk]:
        # images: the landmark network has a core of its own (LandmarkStream.prefetch), so
        # torch takes one thread fewer while the run lasts (the results do not depend on it)
        threads = torch.get_num_threads()
        spare = self.stream.frame_source is not None and self.stream.prefetch > 0
        if spare and threads > 1:
            torch.set_num_threads(threads - 1)
        try:
            yield from self._run()
        finally:
            if spare and threads > 1:
                torch.set_num_threads(threads)

    def _run(self) -> Iterator[TrackChunk]:
        first = max(0, self.start - self.margin)
        sol = self.solver
        pending: list = []
        if self._neutral is not None:
            sol.lifter.set_neutral(self._neutral)
            items = self.stream.points(first)
        else:
            items = self.stream.points(0)
            pending = self._read_calibration(items)
            self._calibrate(pending)
        self.info.neutral = sol.lifter.neutral
        for batch in self._batches(pending, items):
            self._solve_batch(batch)
            while (chunk := self._emit(False)) is not None:
                yield chunk
        while (chunk := self._emit(True)) is not None:
            yield chunk


def as_rig(rig):
    """A rig, or the rig :func:`~torchface.io.rigs.load_rig` reads from a spec (``"ict"``,
    a path)."""
    if isinstance(rig, (str, bytes)) or hasattr(rig, "__fspath__"):
        from torchface.io.rigs import load_rig

        return load_rig(rig)
    return rig


def track_iter(source, rig="ict", *, progress: bool | None = False, info: dict | None = None,
               **options) -> Iterator[TrackChunk]:
    r"""Track a sequence chunk by chunk, with bounded memory (:class:`SequenceTracker`).

    Args:
        source, rig: as :func:`track`.
        progress: ``None``: a progress bar on a terminal, plain lines on a non-terminal
            stderr (:class:`torchface.video.tracking.progress.Progress`); ``False``: silent.
        info: a dict filled with the fields of :class:`TrackInfo` (``solver``, ``fps``,
            ``image_size``, ``scheme``, ``camera``, ...) before the first chunk; the same
            :class:`TrackInfo` is also the ``info`` attribute of a :class:`SequenceTracker`.
        **options: those of :func:`track` and of :class:`SequenceTracker` (``chunk_size``,
            ``start``, ``neutral``).

    Yields:
        :class:`TrackChunk` of consecutive frames, ``start`` first.
    """
    from torchface.video.tracking.progress import Progress

    run = SequenceTracker(source, rig, **options)
    bar = Progress(run.stream.length, "tracking", initial=run.start, enabled=progress)
    ok = False
    try:
        for chunk in run:
            if info is not None:
                info.update(run.info.as_dict())
            bar.update(len(chunk))
            yield chunk
        ok = True
    finally:
        bar.close(summary=ok and bar.n > bar.start_n)  # no count line before an error
    if info is not None:
        info.update(run.info.as_dict())


def track(
    source,
    rig="ict",
    *,
    smooth: float = 1.0,
    neutral_frame: int | None = None,
    neutral_frames: tuple | None = None,
    solver: str = "exact",
    lam: float | None = None,
    gamma: float = 0.0,
    focal: float | None = None,
    fov: float | None = None,
    scheme: str | None = None,
    iterations: int = 3,
    calibration_frames: int = 300,
    chunk_size: int = 256,
    tracker=None,
    fit: str = "joint",
    refit: bool = True,
    estimate_focal: bool = True,
    basis: str = "gain",
    neutral_model: str = "free",
    neutral=None,
    readout="auto",
    rotation: str = "fused",
    readout_pose: bool = True,
    progress: bool | None = False,
) -> TrackResult:
    r"""Blendshape weights and head pose for every frame of a face video or landmark track.

    Args:
        source: a video file, an image, a folder of images, a landmark file (``.npz`` /
            OpenFace ``.csv``, see :func:`torchface.video.read_landmarks`) or an in-memory
            landmark track (anything with ``landmarks (T, P, 2|3)``, ``scheme``, ``fps``,
            ``image_size`` and optional ``valid (T,)`` and ``camera (3, 3)``, e.g. a
            :class:`torchface.video.LandmarkTrack`).
        rig: the :class:`~torchface.core.rig.BlendshapeRig` to fit, or a spec
            :func:`~torchface.io.rigs.load_rig` reads; default ``"ict"``, the shipped tracking
            face (the one the read-out and the video defaults are for). Drive an avatar from
            the result with :meth:`TrackResult.drive`.
        smooth: temporal smoothing time scale in frames (0: off).
        neutral_frame: a frame showing the person's neutral face.
        neutral_frames: ``(a, b)``: frames ``a <= i < b`` show the neutral face (default: the
            neutral is estimated from the first ``calibration_frames`` frames).
        solver: ``"exact"`` or ``"lbfgs"`` for the 3D fit of ``fit="alternate"``.
        lam, gamma: eq (9)'s ``lambda`` (default :func:`~torchface.core.fit.default_lambda` of
            the landmark count) and ``gamma``.
        focal: focal length in pixels; fov: horizontal field of view in degrees (default: the
            landmark file's intrinsics, else estimated from the sequence).
        scheme: landmark scheme to fit (default: the track's; for images the tracker's own,
            478 or 468 points, where the rig has a correspondence, else the 68 iBUG points).
        iterations: pose/expression alternations per frame (``fit="alternate"``).
        calibration_frames: how many leading frames the neutral (and focal) is estimated from.
        chunk_size: frames per solver batch.
        tracker: a landmark tracker for image sources (default ``FaceTracker()``).
        fit: ``"joint"`` (pose and weights fitted to the image together, Gauss-Newton),
            ``"blocks"`` (the same, pose and weights in turn) or ``"alternate"``.
        refit: choose the support with a stronger penalty (3 x ``lam``) and re-fit the weights
            on it without the penalty (default); ``False``: the plain eq (9).
        estimate_focal: estimate the focal length when none is given (``False``:
            ``max(W, H)``).
        basis: for MediaPipe schemes, against the network's compression of some motions:
            ``"gain"`` (default: each shape scaled by how far the network reports it moving on
            a render of the rig), ``"detector"`` (the motion the network reports, point by
            point) or ``"rig"`` (the rig's own deltas); see
            :mod:`torchface.video.fitting.detector_basis`.
        neutral_model: ``"free"`` (default: each landmark of the person's neutral on its own)
            or ``"identity"`` (the neutral within the span of the rig's identity modes,
            ridge-regularised; rigs with ``identity_modes`` only, e.g. ICT's 20):
            :meth:`~torchface.video.fitting.solver.SequenceSolver.identity_neutral`.
        neutral: ``(K, 3)`` the person's neutral landmarks from an earlier run (e.g.
            ``TrackResult.neutral`` of a clip of the same person at rest).
        readout: the learned read-out of what the fit cannot see (brows lowered, cheek puff,
            pucker; :mod:`torchface.video.fitting.readout`): ``"auto"`` (default: the one shipped,
            where it was trained for the rig and scheme, i.e. the ICT face rig with the
            478-point network; otherwise off, ``TrackInfo.readout`` says why), ``"off"`` /
            ``None`` (the fit's weights), a read-out file or a
            :class:`~torchface.video.fitting.readout.Readout` (an error where it does not apply).
        rotation: ``"fused"`` (default: for the MediaPipe schemes, the fit's head rotation
            averaged with the one the network's 3D points give, :mod:`torchface.video.
            orientation`; other schemes, or a 2D track of them, keep the fit's, and
            ``TrackInfo.rotation`` says why) or ``"fit"`` (the fit's alone; better for exact
            landmarks, which the network's errors do not trouble).
        readout_pose: with the read-out, take out its dependence on the head's direction
            (default): on frames without a shape, its reading of it follows the head's pitch
            and yaw with a person-dependent slope, fitted per clip on the calibration frames
            where the shape reads lowest (:func:`~torchface.video.fitting.readout.pose_correction`;
            clips with fewer than 64 calibration face frames get none).
        progress: ``None``: a progress bar on a terminal, plain lines on a non-terminal
            stderr (:class:`torchface.video.tracking.progress.Progress`); ``False``: silent.

    Returns:
        :class:`TrackResult`.

    Raises:
        ValueError: unreadable source, no frames, a landmark track of the wrong shape or
            scheme, a rig without the needed landmarks, bad options.

    Example:
        >>> result = track("face.mp4")                                    # doctest: +SKIP
        >>> result.weights.shape, result.pose.shape                       # doctest: +SKIP
        (torch.Size([472, 53]), torch.Size([472, 6]))
    """
    info: dict = {}
    rig = as_rig(rig)
    chunks = list(track_iter(
        source, rig, smooth=smooth, neutral_frame=neutral_frame, neutral_frames=neutral_frames,
        solver=solver, lam=lam, gamma=gamma, focal=focal, fov=fov, scheme=scheme,
        iterations=iterations, chunk_size=chunk_size, calibration_frames=calibration_frames,
        tracker=tracker, fit=fit, refit=refit, estimate_focal=estimate_focal, basis=basis,
        neutral_model=neutral_model, neutral=neutral, readout=readout, rotation=rotation,
        readout_pose=readout_pose, progress=progress, info=info))
    sol: SequenceSolver = info["solver"]
    if chunks and not any(bool(c.face_found.any()) for c in chunks):
        warnings.warn(f"no face found in any of the {sum(len(c) for c in chunks)} frames",
                      stacklevel=2)
    return TrackResult.from_chunks(
        chunks, names=list(rig.names), fps=info["fps"], image_size=info["image_size"],
        scheme=info["scheme"], camera=sol.camera, point_ids=sol.point_ids,
        vertex_ids=sol.vertex_ids, neutral=sol.lifter.neutral, info=TrackInfo(**info),
    )
