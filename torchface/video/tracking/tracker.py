r"""Frame-by-frame expression reproduction: a face video (or landmark track) -> weights per frame.

Per frame: landmarks -> head pose and weights (the joint fit of
:class:`~torchface.video.fitting.solver.SequenceSolver`). Over the sequence
(:class:`SequenceTracker`): the calibration frames give one
:class:`~torchface.video.tracking.calibration.Calibration` (camera, the person's neutral, the
read-out's reference, the rotation offset); each batch of frames is fitted, read out and its
rotation fused; a zero-lag smoother (:func:`~torchface.video.fitting.smoothing.
whittaker_smooth`) runs over weights and pose with a bounded look-ahead, and frames without a
face are interpolated inside a gap or held. The tracker yields
:class:`~torchface.video.tracking.results.TrackChunk` s and keeps only the look-ahead window
in memory; :func:`track` collects them into one
:class:`~torchface.video.tracking.results.TrackResult`. How each step works:
docs/tracking.md.
"""

from __future__ import annotations

import warnings
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import torch

from torchface.io.fingerprint import rig_fingerprint
from torchface.video.fitting.smoothing import _fill, smoothing_margin
from torchface.video.fitting.solver import SequenceSolver, correspondence
from torchface.video.landmarks.schemes import EYE_CORNERS, SCHEMES
from torchface.video.landmarks.streams import LANDMARK_SUFFIXES, LandmarkStream
from torchface.video.tracking.calibration import (
    FOCAL_GRID,
    NO_NEUTRAL_ACTIVATION,
    READOUT_POSE_FRAMES,
    Calibration,
    calibrate,
    calibration_window,
    focal_from_fov,
)
from torchface.video.tracking.options import TrackOptions
from torchface.video.tracking.results import TrackChunk, TrackInfo, TrackResult

__all__ = ["track", "track_iter", "SequenceTracker", "SequenceSolver", "TrackOptions",
           "Calibration", "TrackResult", "TrackChunk", "TrackInfo", "SCHEME_POINTS",
           "EYE_CORNERS", "LANDMARK_SUFFIXES", "FOCAL_GRID", "NO_NEUTRAL_ACTIVATION",
           "READOUT_POSE_FRAMES"]

#: landmark count of each scheme (:data:`torchface.video.landmarks.schemes.SCHEMES`)
SCHEME_POINTS = SCHEMES
#: what ``rotation=`` takes: the fused rotation (:mod:`torchface.video.fitting.orientation`) or
#: the fit's alone
ROTATIONS = ("fused", "fit")

_correspondence = correspondence  # the name synthetic.py and older code import


class SequenceTracker:
    """One tracking run over a sequence: iterate over it for its :class:`TrackChunk` s.

    Args:
        source, rig: as :func:`track`.
        options: :class:`~torchface.video.tracking.options.TrackOptions` (default: its
            defaults); ``**overrides``: any of its fields by name.
        start: first frame to yield (``--resume``); earlier frames are read again only for
            the smoother's look-behind (and the calibration when none is given).
        calibration: a :class:`~torchface.video.tracking.calibration.Calibration` of an
            earlier run (skips calibrating; its camera, where it has one and no focal is
            given, is used too): the same clip resumed, or another clip's neutral.
        neutral: ``(K, 3)`` a neutral estimated before (a calibration of the neutral alone).
        tracker: a landmark tracker for image sources (default ``FaceTracker()``).

    Attributes:
        info: the run's :class:`TrackInfo` (complete once the first chunk is out; its
            ``calibration`` the run's :class:`Calibration`).
        solver: the :class:`~torchface.video.fitting.solver.SequenceSolver`.
        options: the :class:`TrackOptions` in use.

    Raises:
        ValueError: bad options, an unreadable source, a rig without the needed landmarks.
        TypeError: an override that is not an option.
    """

    def __init__(self, source, rig, options: TrackOptions | None = None, *, start: int = 0,
                 calibration: Calibration | None = None, neutral=None, tracker=None,
                 **overrides) -> None:
        self.options = o = TrackOptions.of(options, **overrides)
        self.rig = rig = as_rig(rig)
        if calibration is None and neutral is not None:
            calibration = Calibration(neutral=torch.as_tensor(neutral, dtype=rig.dtype))
        self.calibration = calibration
        self.smooth, self.chunk_size, self.start = float(o.smooth), int(o.chunk_size), int(start)
        self.stream = LandmarkStream(source, o.scheme, tracker)
        scheme = self.stream.resolve_scheme(rig, correspondence)
        size = self.stream.image_size
        focal, camera, origin = self._camera(size)
        self.solver = SequenceSolver(rig, scheme, size, focal=focal, camera=camera, lam=o.lam,
                                     gamma=o.gamma, solver=o.solver, iterations=o.iterations,
                                     fit=o.fit, refit=o.refit, basis=o.basis,
                                     neutral_model=o.neutral_model)
        self._estimate = origin == "default" and o.estimate_focal and calibration is None
        self.margin = smoothing_margin(self.smooth)
        self.info = TrackInfo(fps=self.stream.fps, image_size=size, scheme=scheme,
                              camera=self.solver.camera, length=self.stream.length,
                              focal_source=origin, margin=self.margin, solver=self.solver,
                              frame_source=self.stream.frame_source)
        self._dim = 3 if scheme.startswith("mediapipe") else 2
        self._readout = self._resolve_readout(o.readout, scheme)
        self._reference = None if calibration is None or self._readout is None \
            else calibration.readout_reference
        self._offset = self._resolve_rotation(o.rotation, scheme)
        self.info.readout_reference, self.info.rotation_offset = self._reference, self._offset
        self._points = SCHEMES[scheme]
        # the look-behind / look-ahead window of per-frame results, and what a gap holds
        self._buf = {k: [] for k in ("frames", "times", "valid", "points", "pose", "weights",
                                     "rms")}
        self._hold_w = np.zeros(rig.num_shapes)
        self._hold_p = self.solver.rest_pose.double().numpy()
        self._have_hold = False
        self._next_emit = self.start

    def _camera(self, size):
        """``(focal, camera, origin)``: given (focal or fov), the calibration's, the file's,
        or the default (estimated unless ``estimate_focal=False``)."""
        o, cal = self.options, self.calibration
        if o.fov is not None:
            return focal_from_fov(o.fov, size), None, "given"
        if o.focal is not None:
            return o.focal, None, "given"
        if cal is not None and cal.camera is not None:
            return None, cal.camera, cal.focal_source
        if self.stream.camera is not None:
            return None, self.stream.camera, "file"
        return None, None, "default"

    # ------------------------------------------------------------------------ read-out
    def _resolve_readout(self, readout, scheme):
        """The :class:`~torchface.video.fitting.readout.Readout` to use, or ``None``;
        ``info.readout`` says which and, when none, why."""
        from torchface.video.fitting.readout import Readout, shipped_readout

        sol, shapes, cal = self.solver, self.options.readout_shapes, self.calibration
        if readout is None or readout is False or readout == "off":
            self.info.readout = "off"
            return None
        explicit = readout != "auto"
        if not explicit:
            model = shipped_readout()  # loaded once; with_channels below makes a copy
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
        if shapes:
            model = model.with_channels(shapes)
        why = model.applies_to(scheme, sol.point_ids, sol.vertex_ids, self.rig.names,
                               rig_sha256=rig_fingerprint(self.rig))  # the manifest's rig
        if why is None and cal is not None and cal.readout_reference is None:
            why = "a neutral was given without its read-out reference"
        if why is not None:
            if explicit:
                raise ValueError(f"the read-out does not apply: {why}")
            self.info.readout = f"off: {why}"
            return None
        self.info.readout = "on" + (f" ({readout})" if explicit
                                    and isinstance(readout, (str, Path)) else "")
        return model

    def _apply_readout(self, points, pose, weights) -> np.ndarray:
        """``(B, N)`` the read-out's weights for face frames ``points (B, P, D)`` fitted with
        ``pose (B, 6)`` and ``weights (B, N)``, clamped to the rig's box (before the
        smoother, which then treats them as the fit's)."""
        sol = self.solver
        with torch.no_grad():
            fitted = sol.project_fitted(pose, weights)
            w = self._readout(torch.from_numpy(points), fitted, weights, self._reference,
                              pose if self.options.readout_pose else None)
        w = w.double().numpy()
        if sol.lower is not None or sol.upper is not None:
            w = np.clip(w, sol.lower, sol.upper)
        return w

    # ------------------------------------------------------------------------ rotation
    def _resolve_rotation(self, rotation, scheme):
        """The fused rotation's offset when the calibration brings it (else made at
        calibration, or ``None``); ``info.rotation`` says which rotation and why."""
        cal = self.calibration
        if rotation == "fit":
            self.info.rotation = "fit"
        elif self._dim != 3:
            self.info.rotation = f"fit: the {scheme} points have no depth"
        elif cal is not None and cal.rotation_offset is None:
            self.info.rotation = "fit: a neutral was given without its rotation offset"
        else:
            self.info.rotation = "fused"
            if cal is not None:
                return torch.as_tensor(cal.rotation_offset, dtype=torch.float64)
        return None

    def _fuse_rotation(self, points: np.ndarray, pose: torch.Tensor,
                       weights: torch.Tensor) -> np.ndarray:
        """``(B, 6)`` float64 poses with the fused rotation (face frames only)."""
        from torchface.video.fitting.orientation import fuse_pose

        L = self.solver.lifter
        net_pts = torch.as_tensor(points, dtype=torch.float64)[:, self.solver.point_ids]
        with torch.no_grad():
            centre = L.shape(weights.to(L.deltas)).double().mean(-2)
            out = fuse_pose(pose.double(), net_pts, L.rig_neutral.double(), centre,
                            self._offset)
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

    def estimate_focal(self, points: torch.Tensor, max_frames: int = 48) -> float:
        """The focal length (pixels) that best explains face frames ``points (T, P, D)``
        (:func:`~torchface.video.tracking.calibration.estimate_focal`); the solver's camera
        is left at it."""
        from torchface.video.tracking.calibration import estimate_focal

        return estimate_focal(self.solver, points, self.stream.image_size, max_frames)

    def _calibrate(self, pending) -> None:
        """The run's :class:`Calibration` from its calibration frames, once."""
        P, valid = self._stack(pending)
        if not valid.any() and self.options.neutral_frame is None:  # nothing to calibrate from
            if self.info.rotation == "fused":
                self.info.rotation = "fit: no calibration frame has a face"
            return
        cal, notes = calibrate(self.solver, P, valid, [item[0] for item in pending],
                               self.options, estimate=self._estimate,
                               focal_source=self.info.focal_source, readout=self._readout,
                               rotation=self.info.rotation == "fused")
        if "readout" in notes:
            self._readout, self.info.readout = None, notes["readout"]
        if "rotation" in notes:
            self.info.rotation = notes["rotation"]
        self.calibration = cal
        self._reference, self._offset = cal.readout_reference, cal.rotation_offset
        info = self.info
        info.focal_source, info.camera = cal.focal_source, cal.camera
        info.readout_reference, info.rotation_offset = self._reference, self._offset
        info.neutral_frames, info.neutral_activation = cal.neutral_frames, cal.neutral_activation
        if cal.neutral_activation > NO_NEUTRAL_ACTIVATION:
            warnings.warn(
                f"the clip's least expressive frames still look expressive (weights summing "
                f"to {cal.neutral_activation:.2f}): it may hold no neutral face; give one with "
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
        if self.calibration is not None:
            sol.lifter.set_neutral(self.calibration.neutral)
            items = self.stream.points(first)
        else:
            items = self.stream.points(0)
            pending = calibration_window(items, self.options)
            self._calibrate(pending)
        self.info.neutral = sol.lifter.neutral
        if self.calibration is None:  # no face to calibrate on: the rig's own neutral
            self.calibration = Calibration(neutral=sol.lifter.neutral, camera=sol.camera,
                                           focal_source=self.info.focal_source)
        self.info.calibration = self.calibration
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


def track_iter(source, rig="ict", options: TrackOptions | None = None, *,
               progress: bool | None = False, info: dict | None = None, **kwargs
               ) -> Iterator[TrackChunk]:
    r"""Track a sequence chunk by chunk, with bounded memory (:class:`SequenceTracker`).

    Args:
        source, rig, options: as :func:`track`.
        progress: ``None``: a progress bar on a terminal, plain lines on a non-terminal
            stderr (:class:`torchface.video.tracking.progress.Progress`); ``False``: silent.
        info: a dict filled with the fields of :class:`TrackInfo` (``solver``, ``fps``,
            ``image_size``, ``scheme``, ``camera``, ``calibration``, ...) before the first
            chunk; the same :class:`TrackInfo` is the ``info`` attribute of a
            :class:`SequenceTracker`.
        **kwargs: :class:`SequenceTracker`'s (``start``, ``calibration``, ``neutral``,
            ``tracker``) and any :class:`TrackOptions` field.

    Yields:
        :class:`TrackChunk` of consecutive frames, ``start`` first.
    """
    from torchface.video.tracking.progress import Progress

    run = SequenceTracker(source, rig, options, **kwargs)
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


def track(source, rig="ict", options: TrackOptions | None = None, *, tracker=None,
          neutral=None, calibration: Calibration | None = None,
          progress: bool | None = False, **overrides) -> TrackResult:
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
        options: :class:`~torchface.video.tracking.options.TrackOptions`; ``**overrides``:
            any of its fields by name (``track(clip, smooth=2, fit="blocks")``). What each
            option does is documented there, once.
        tracker: a landmark tracker for image sources (default ``FaceTracker()``).
        neutral: ``(K, 3)`` the person's neutral landmarks from an earlier run
            (``TrackResult.neutral``); calibration: an earlier run's
            :class:`~torchface.video.tracking.calibration.Calibration` (``TrackResult.info.
            calibration``, or ``Calibration.load("track_state.npz")``).
        progress: ``None``: a progress bar on a terminal, plain lines on a non-terminal
            stderr; ``False``: silent.

    Returns:
        :class:`TrackResult`.

    Raises:
        ValueError: unreadable source, no frames, a landmark track of the wrong shape or
            scheme, a rig without the needed landmarks, bad options.
        TypeError: an override that is not an option.

    Example:
        >>> result = track("face.mp4")                                    # doctest: +SKIP
        >>> result.weights.shape, result.pose.shape                       # doctest: +SKIP
        (torch.Size([472, 53]), torch.Size([472, 6]))
    """
    info: dict = {}
    rig = as_rig(rig)
    chunks = list(track_iter(source, rig, options, tracker=tracker, neutral=neutral,
                             calibration=calibration, progress=progress, info=info,
                             **overrides))
    sol: SequenceSolver = info["solver"]
    if chunks and not any(bool(c.face_found.any()) for c in chunks):
        warnings.warn(f"no face found in any of the {sum(len(c) for c in chunks)} frames",
                      stacklevel=2)
    return TrackResult.from_chunks(
        chunks, names=list(rig.names), fps=info["fps"], image_size=info["image_size"],
        scheme=info["scheme"], camera=sol.camera, point_ids=sol.point_ids,
        vertex_ids=sol.vertex_ids, neutral=sol.lifter.neutral, info=TrackInfo(**info),
    )
