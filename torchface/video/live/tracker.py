"""Live tracking: one frame in, one result out, using only what came before.

:class:`LiveTracker` takes landmarks (:class:`~torchface.video.landmarks.detector.FaceTracker`),
pose and eq (9) for that frame (the solver's fit for one frame in NumPy, warm from the
previous frame: :mod:`torchface.video.fitting.frame_fit`), then the causal
:class:`~torchface.video.fitting.smoothing.OneEuroFilter` (the offline smoother looks ahead and
cannot serve live input). The person's neutral is estimated from the first face frame at once
and again, robustly, once ``calibration_frames`` face frames have been seen; from then on it is
fixed, so changing a later frame never changes an earlier result. For the MediaPipe scheme the
head rotation is the fit's until then, and from then on the fused one of
:mod:`torchface.video.fitting.orientation`, its offset the running mean over the frames so far
(:class:`~torchface.video.fitting.frame_fit.FrameRotation`).

Example:
    >>> tracker = LiveTracker(load_rig("ict"), image_size=(640, 360))    # doctest: +SKIP
    >>> for frame in tracker.run(LiveSource(0)):                        # doctest: +SKIP
    ...     print(frame.index, f"{1e3 * frame.latency_s:.1f} ms", frame.weights.max())
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from torchface.video.live.source import (  # re-exported: one import for a live loop
    LiveSource,
    open_live,
)

__all__ = ["LiveSource", "LiveTracker", "LiveFrame", "open_live"]


@dataclass
class LiveFrame:
    """One live result.

    Attributes:
        index: source frame index; time_s: its time in seconds.
        weights: ``(N,)``; pose: ``(6,)`` (:mod:`torchface.video.fitting.lift` convention).
        face_found: a face was found (else the last result is held).
        latency_s: seconds from the frame's arrival to this result.
        score: the face mesh's confidence (0 without a face).
        residual_px: mean distance of the fitted landmarks from the observed ones (pixels,
            NaN without a face).
    """

    index: int
    time_s: float
    weights: np.ndarray
    pose: np.ndarray
    face_found: bool
    latency_s: float
    score: float = 0.0
    residual_px: float = float("nan")


class LiveTracker:
    """Causal frame-by-frame tracking (see the module docstring).

    Args:
        rig: the :class:`~torchface.core.rig.BlendshapeRig`.
        image_size: ``(W, H)`` of the frames.
        latency: the One-Euro filter's lag budget at rest, seconds (0: no filter).
        beta: the filter's speed coefficient.
        calibration_frames: face frames after which the neutral is estimated again and fixed.
        tracker: landmark tracker (default a new :class:`~torchface.video.FaceTracker`).
        focal, lam, gamma, iterations, scheme: as for :func:`torchface.video.tracking.tracker.track`
            (``iterations`` alternations on a face's first frame).
        warm_start: after a face's first frame, the solver's fit in NumPy started from the
            previous frame's result (:class:`~torchface.video.fitting.frame_fit.FrameFit`, the
            faster; ``False``: the solver's fit from scratch every frame).
        threads: torch threads while a frame is solved (one frame's matrices are small: more
            threads only add synchronisation; ``None`` leaves torch's setting).
        rotation: ``"fused"`` (default: for the MediaPipe scheme, once calibrated, the fit's
            rotation averaged with the network's 3D points') or ``"fit"``.

    Attributes:
        rotation: ``"fused"``, ``"fit"`` or ``"fit: <why>"``.

    Raises:
        ValueError: a rig without the needed landmarks.
    """

    def __init__(self, rig, image_size, *, latency: float = 1 / 30, beta: float = 0.5,
                 calibration_frames: int = 30, tracker=None, focal=None, lam=None,
                 gamma: float = 0.0, iterations: int = 3, scheme: str | None = None,
                 warm_start: bool = True, threads: int | None = 1,
                 rotation: str = "fused") -> None:
        from torchface.video.fitting.frame_fit import FrameFit, FrameRotation
        from torchface.video.fitting.smoothing import OneEuroFilter
        from torchface.video.tracking.tracker import ROTATIONS, SequenceSolver, _correspondence

        if scheme is None:
            try:
                _correspondence(rig, "mediapipe468")
                scheme = "mediapipe468"
            except (ValueError, ImportError, KeyError):
                scheme = "ibug68"
        self.rig = rig
        self.scheme = scheme
        self.solver = SequenceSolver(rig, scheme, image_size, focal=focal, lam=lam,
                                     gamma=gamma, iterations=iterations)
        self.filter = OneEuroFilter(latency, beta=beta) if latency and latency > 0 else None
        self.calibration_frames = max(1, int(calibration_frames))
        self._tracker = tracker
        self._seen: list = []
        self._calibrated = False
        self._last = (np.zeros(rig.num_shapes), self.solver.rest_pose.double().numpy())
        self._prev = None
        self.warm_start = bool(warm_start)
        self.threads = threads
        self.fit = FrameFit(self.solver)
        self._ids = self.solver.point_ids.numpy()
        if rotation not in ROTATIONS:
            raise ValueError(f"rotation must be one of {ROTATIONS}, got {rotation!r}")
        self.rotation = rotation if rotation == "fit" or scheme == "mediapipe468" else (
            f"fit: the {scheme} points have no depth")
        self._rotation = (FrameRotation(self.solver.lifter.rig_neutral.double().numpy())
                          if self.rotation == "fused" else None)

    @property
    def tracker(self):
        if self._tracker is None:
            from torchface.video.landmarks.detector import FaceTracker

            self._tracker = FaceTracker()
        return self._tracker

    def warm_up(self) -> None:
        """Load the models and run each once on a blank frame, so that the first real frame
        is not slowed by set-up (call before the source starts playing)."""
        from torchface.video.landmarks.detector import FaceTracker, Roi

        tr = self.tracker
        if isinstance(tr, FaceTracker):
            w, h = self.solver.image_size
            blank = np.full((max(h, 8), max(w, 8), 3), 128, np.uint8)
            tr.detector.detect(blank)
            tr.mesh.run(blank, Roi(center=(w / 2, h / 2), size=min(w, h) / 2, angle=0.0))
        # the solver's first linear-algebra calls are slow (library set-up): solve once on
        # the rig's own neutral as the camera would see it, and start afresh
        import torch

        from torchface.video.tracking.tracker import SCHEME_POINTS

        sol = self.solver
        before = torch.get_num_threads()
        if self.threads is not None:
            torch.set_num_threads(self.threads)
        dim = 3 if self.scheme == "mediapipe468" else 2
        pts = torch.zeros(1, SCHEME_POINTS[self.scheme], dim, dtype=self.rig.dtype)
        with torch.no_grad():
            uv = sol.project_fitted(sol.rest_pose[None], torch.zeros(1, self.rig.num_shapes,
                                                                     dtype=self.rig.dtype))
            pts[0, sol.point_ids, :2] = uv[0]
            sol.solve(pts)
            sol.calibrate(pts, torch.ones(1, dtype=torch.bool))
            sol.solve(pts)
        sol.lifter.set_neutral(sol.lifter.rig_neutral)
        self.fit.sync()
        p0 = sol.rest_pose.double().numpy()
        self.fit.solve(self.fit.project(self.fit.shape(np.zeros(self.rig.num_shapes)), p0), p0,
                       np.zeros(self.rig.num_shapes))
        torch.set_num_threads(before)

    def _points(self, face):
        lm = np.asarray(face.landmarks, np.float32)
        if self.scheme == "ibug68":
            from torchface.video import mediapipe_to_ibug68

            lm = np.asarray(mediapipe_to_ibug68(lm), np.float32)[:, :2]
        return lm

    def step(self, image, index: int, time_s: float, arrived: float | None = None) -> LiveFrame:
        """Track one frame (``arrived``: its ``time.perf_counter()`` arrival, default now)."""
        import torch

        arrived = time.perf_counter() if arrived is None else arrived
        if self.threads is None:
            return self._step(image, index, time_s, arrived)
        before = torch.get_num_threads()
        torch.set_num_threads(self.threads)
        try:
            return self._step(image, index, time_s, arrived)
        finally:
            torch.set_num_threads(before)

    def _step(self, image, index, time_s, arrived) -> LiveFrame:
        import torch

        face = self.tracker.process(image)
        if face is None:
            w, p = self._last
            self._prev = None
            if self.filter is not None:
                self.filter.reset()
            return LiveFrame(index, time_s, w.copy(), p.copy(), False,
                             time.perf_counter() - arrived)
        pts = self._points(face)
        sol = self.solver
        if not self._calibrated:
            self._seen.append(torch.from_numpy(pts))
            if len(self._seen) == 1 or len(self._seen) == self.calibration_frames:
                stack = torch.stack(self._seen)
                sol.calibrate(stack, torch.ones(len(stack), dtype=torch.bool))
                # the previous frame's result (fitted against the earlier neutral) is still
                # the better start than none: the fit stays warm across the re-calibration
                self.fit.sync()
            if len(self._seen) >= self.calibration_frames:
                self._calibrated, self._seen = True, []
        uv = pts[self._ids, :2].astype(np.float64)
        if self._prev is None or not self.warm_start:
            with torch.no_grad():
                r = sol.solve(torch.from_numpy(pts)[None])
            w, p = r["weights"][0].double().numpy(), r["pose"][0].double().numpy()
        else:
            # warm from the previous frame's pose and expression (in the past): one frame's
            # joint fit in NumPy, the same fit as the solver's without torch's per-call cost
            p, w, _ = self.fit.solve(uv, *self._prev)
        self._prev = (p, w)
        if self._rotation is not None and pts.shape[1] == 3:
            centre = self.fit.shape(w).mean(0)
            p = self._rotation(pts[self._ids], p, centre, fuse=self._calibrated)
        if self.filter is not None:
            z = self.filter(np.concatenate([w, p]), time_s)
            w, p = z[: w.size], z[w.size:]
            if sol.lower is not None or sol.upper is not None:
                w = np.clip(w, sol.lower, sol.upper)
        mask = np.isfinite(uv).all(1)
        resid = self.fit.residual(np.nan_to_num(uv), mask, p, w)
        self._last = (w, p)
        return LiveFrame(index, time_s, w, p, True, time.perf_counter() - arrived,
                         float(face.score), resid)

    def run(self, source, max_frames: int | None = None):
        """Track a :class:`LiveSource` (or any iterable of ``(index, time_s, image[,
        arrived])``), yielding a :class:`LiveFrame` per frame, at most ``max_frames``."""
        n = 0
        for item in source:
            if max_frames is not None and n >= max_frames:
                return
            index, t, image = item[:3]
            arrived = item[3] if len(item) > 3 else None
            yield self.step(image, index, t, arrived)
            n += 1
