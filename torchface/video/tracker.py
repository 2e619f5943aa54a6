r"""Frame-by-frame expression reproduction: a face video (or landmark track) -> weights per frame.

Per frame (docs/method.md): landmarks -> head pose -> a sketch of the rig's landmark
vertices measured from the person's own neutral (:mod:`torchface.video.lift`) -> eq (9) with the
core's batched exact solver (:func:`torchface.core.fit.fit_weights`). Then, over time:

* **Pose and expression together.** The pose is solved on the person's face *with its current
  expression* and the expression on the sketch lifted with that pose, alternating
  ``iterations`` times per frame (all frames of a chunk as one batch). Landmarks the rig's
  shapes move a lot weigh less in the pose (:func:`torchface.video.lift.rigidity_weights`).
* **The person's neutral** is estimated once from the first ``calibration_frames`` frames: the
  frames that look least expressive against the rig's neutral, their lifted landmarks'
  median (:func:`torchface.video.lift.estimate_neutral`), refined once; or frame ``neutral_frame``
  as given. The rig's identity modes are not used: the solver only sees the landmark
  vertices, and the estimate captures the person's shape there directly (with a detector's
  static bias, which should be cancelled too).
* **Smoothing without lag.** A Whittaker smoother (penalised least squares with a second
  difference penalty, ``min sum_t v_t ||z_t - y_t||^2 + smooth^4 sum_t ||z_{t+1} - 2 z_t +
  z_{t-1}||^2``, solved as a banded system) applied to the weights and to the pose. It is
  symmetric in time, so it does not lag; ``smooth`` is its time scale in frames (half-power
  period about ``2 pi smooth`` frames; 0 switches it off). Weights are clamped back into the
  box afterwards.
* **Frames without a face** are flagged (``face_found = False``) and take no part in the
  smoothing fit (``v_t = 0``). Inside a gap their weights and pose are *interpolated* between
  the face frames around it (by the smoother; linearly with ``smooth=0``) when the next face
  appears within the look-ahead window, otherwise *held* at the last face frame's values.
  Before the first face of a sequence the weights are 0 and the pose a frontal face at a
  nominal distance. They are never fitted to anything.
* **Streaming.** :func:`track_iter` yields :class:`TrackChunk` s of ``chunk_size`` frames and
  keeps only the look-ahead window in memory (landmarks and per-frame results, never the
  images); :func:`track` collects them into one :class:`TrackResult`.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from torchface.video.lift import Lifter, camera_matrix, estimate_neutral, project
from torchface.video.smoothing import _fill, jitter, smoothing_margin

__all__ = [
    "track",
    "track_iter",
    "TrackResult",
    "TrackChunk",
    "SequenceSolver",
    "SCHEME_POINTS",
    "EYE_CORNERS",
]

#: landmark count of each scheme
SCHEME_POINTS = {"ibug68": 68, "mediapipe468": 468}
#: outer eye corners of each scheme (for the inter-ocular distance)
EYE_CORNERS = {"ibug68": (36, 45), "mediapipe468": (33, 263)}
LANDMARK_SUFFIXES = (".npz", ".csv")


# --------------------------------------------------------------------------------------------
# results
# --------------------------------------------------------------------------------------------
@dataclass
class TrackChunk:
    """Consecutive frames of a tracked sequence (what :func:`track_iter` yields).

    Attributes:
        frames: ``(B,)`` int64 frame indices; times: ``(B,)`` seconds.
        weights: ``(B, N)``; pose: ``(B, 6)`` (``rx, ry, rz`` axis-angle rad, ``tx, ty, tz``
            rig units, :mod:`torchface.video.lift` convention); face_found: ``(B,)`` bool.
        landmarks: ``(B, P, D)`` observed landmarks of the scheme (pixels, ``D`` 2 or 3;
            NaN without a face).
        fitted: ``(B, K, 2)`` the fitted face's landmark vertices projected (pixels), for the
            ``K`` scheme points that have a rig vertex.
        residual_px: ``(B,)`` mean distance between fitted and observed landmarks, pixels
            (NaN without a face).
        rms: ``(B,)`` eq (10) between the fitted landmark vertices and the lifted sketch,
            rig units (NaN without a face).
    """

    frames: Tensor
    times: Tensor
    weights: Tensor
    pose: Tensor
    face_found: Tensor
    landmarks: Tensor
    fitted: Tensor
    residual_px: Tensor
    rms: Tensor

    def __len__(self) -> int:
        return int(self.frames.shape[0])


@dataclass
class TrackResult(TrackChunk):
    """A tracked sequence (:func:`track`): the fields of :class:`TrackChunk` for all ``T``
    frames, plus:

    Attributes:
        names: the rig's shape names (columns of ``weights``).
        fps: frames per second; image_size: ``(W, H)``; scheme: landmark scheme.
        camera: ``(3, 3)`` intrinsics used.
        point_ids, vertex_ids: ``(K,)`` the scheme points used and their rig vertices.
        neutral: ``(K, 3)`` the person's neutral landmarks (rig frame, rig units).
    """

    names: list = field(default_factory=list)
    fps: float = 30.0
    image_size: tuple = (0, 0)
    scheme: str = "ibug68"
    camera: Tensor | None = None
    point_ids: Tensor | None = None
    vertex_ids: Tensor | None = None
    neutral: Tensor | None = None

    def inter_ocular(self) -> Tensor:
        """``(T,)`` observed outer-eye-corner distance per frame, pixels (NaN without a face)."""
        a, b = EYE_CORNERS[self.scheme]
        return (self.landmarks[:, a, :2] - self.landmarks[:, b, :2]).norm(dim=-1)

    def reprojection_error(self, normalised: bool = True) -> float:
        """Mean landmark reprojection error of the fitted face over face frames (pixels, or
        divided by each frame's inter-ocular distance)."""
        ok = self.face_found
        if not bool(ok.any()):
            return float("nan")
        e = self.residual_px[ok]
        if normalised:
            e = e / self.inter_ocular()[ok]
        return float(e.mean())

    def jitter(self) -> float:
        """Mean absolute second difference of the weights over face frames (:func:`jitter`)."""
        return jitter(self.weights, self.face_found)

    @classmethod
    def from_chunks(cls, chunks, **meta) -> TrackResult:
        chunks = list(chunks)
        fields_ = ("frames", "times", "weights", "pose", "face_found", "landmarks", "fitted",
                   "residual_px", "rms")
        if not chunks:
            raise ValueError("no frames were tracked")
        data = {k: torch.cat([getattr(c, k) for c in chunks]) for k in fields_}
        return cls(**data, **meta)


# --------------------------------------------------------------------------------------------
# one batch of frames
# --------------------------------------------------------------------------------------------
def _correspondence(rig, scheme: str):
    """``(point_ids, vertex_ids)`` of a scheme on a rig (LongTensors)."""
    if scheme not in SCHEME_POINTS:
        raise ValueError(f"unknown landmark scheme {scheme!r}; expected one of "
                         f"{sorted(SCHEME_POINTS)}")
    try:
        from torchface.video import scheme_vertices
    except ImportError:
        scheme_vertices = None
    if scheme_vertices is not None:
        pts, verts = scheme_vertices(rig, scheme)
        return (torch.as_tensor(np.asarray(pts), dtype=torch.long),
                torch.as_tensor(np.asarray(verts), dtype=torch.long))
    if scheme == "ibug68":
        if "ibug68" not in rig.landmarks:
            raise ValueError("the rig has no 'ibug68' landmarks (68 vertex indices); add them "
                             "with rig.add_landmarks('ibug68', ids)")
        return torch.arange(68), rig.landmarks["ibug68"].cpu()
    raise ValueError(f"no correspondence of {scheme!r} landmarks to this rig's vertices "
                     "(needs torchface.video.scheme_vertices)")


class SequenceSolver:
    r"""Pose, lifting and eq (9) for batches of frames of one sequence.

    Args:
        rig: the :class:`~torchface.core.rig.BlendshapeRig`.
        scheme: ``"ibug68"`` or ``"mediapipe468"``.
        image_size: ``(W, H)``.
        focal: focal length in pixels (default ``max(W, H)``).
        lam, gamma, lower, upper, solver: passed to :func:`~torchface.core.fit.fit_weights`.
        iterations: pose/expression alternations per frame.

    Raises:
        ValueError: an unknown scheme, a rig without the scheme's landmarks.
    """

    def __init__(self, rig, scheme: str, image_size, *, focal=None, lam=None, gamma=0.0,
                 lower=0.0, upper=1.0, solver="exact", iterations: int = 3) -> None:
        self.rig = rig
        self.scheme = scheme
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.point_ids, self.vertex_ids = _correspondence(rig, scheme)
        if self.point_ids.numel() < 6:
            raise ValueError(f"only {self.point_ids.numel()} {scheme} landmarks have a rig "
                             "vertex; at least 6 are needed")
        self.camera = camera_matrix(self.image_size, focal, dtype=rig.dtype)
        self.lifter = Lifter(rig, self.vertex_ids.to(rig.device), self.camera)
        self.lam = None if lam is None else float(lam)
        self.gamma = float(gamma)
        self.lower, self.upper = lower, upper
        self.solver = solver
        self.iterations = max(1, int(iterations))
        self.uses_z = scheme == "mediapipe468"
        width = float(rig.neutral[:, 0].max() - rig.neutral[:, 0].min())
        # a frontal face filling 40 % of the frame: the pose shown before any face was seen
        self.rest_pose = torch.tensor(
            [0, 0, 0, 0, 0, -float(self.camera[0, 0]) * width / (0.4 * self.image_size[0])],
            dtype=rig.dtype)

    def _split(self, points: Tensor):
        pts = points[:, self.point_ids].to(self.rig.dtype)
        uv = pts[..., :2]
        z = pts[..., 2] if (self.uses_z and pts.shape[-1] > 2) else None
        return uv, z

    def fit(self, weights_sketch: Tensor, init=None) -> Tensor:
        from torchface.core.fit import fit_weights

        # LBFGS needs autograd even where the caller runs under no_grad
        with torch.enable_grad() if self.solver == "lbfgs" else torch.no_grad():
            w = fit_weights(self.rig, weights_sketch.detach(), lam=self.lam, gamma=self.gamma,
                            lower=self.lower, upper=self.upper, vertex_ids=self.vertex_ids,
                            solver=self.solver, init=init)
        return w.detach()

    def solve(self, points: Tensor) -> dict:
        """Per-frame pose and weights of ``points (B, P, D)`` (frames with a face only).

        Returns:
            dict of ``pose (B, 6)``, ``weights (B, N)``, ``rms (B,)`` (eq 10 on the landmark
            vertices, rig units).
        """
        uv, z = self._split(points)
        L = self.lifter
        pose = L.pose(uv)
        w = None
        for it in range(self.iterations):
            if it:
                pose = L.pose(uv, w, init=pose)
            sketch = L.sketch(uv, pose, w, z)
            w = self.fit(sketch, init=w)
        fitted = L.rig_neutral + torch.einsum("bn,nkc->bkc", w.to(L.deltas), L.deltas)
        rms = (fitted - sketch).pow(2).sum(-1).mean(-1).sqrt()
        return {"pose": pose, "weights": w, "rms": rms}

    def calibrate(self, points: Tensor, valid: Tensor, neutral_frame: int | None = None,
                  first_index: int = 0) -> Tensor:
        """Estimate the person's neutral landmarks and use them from now on.

        Args:
            points: ``(T, P, D)`` landmarks of the calibration frames.
            valid: ``(T,)`` bool.
            neutral_frame: absolute frame index of a neutral frame, or ``None`` (robust
                estimate, :func:`torchface.video.lift.estimate_neutral`).
            first_index: absolute index of ``points[0]``.

        Returns:
            ``(K, 3)`` the neutral (rig frame, rig units).

        Raises:
            ValueError: no face in the calibration frames, or none in ``neutral_frame``.
        """
        L = self.lifter
        if neutral_frame is not None:
            k = int(neutral_frame) - first_index
            if not (0 <= k < points.shape[0]) or not bool(valid[k]):
                raise ValueError(f"neutral frame {neutral_frame} has no face")
            uv, z = self._split(points[k:k + 1])
            L.set_neutral(L.rig_neutral)
            pose = L.pose(uv)
            L.set_neutral(L.lift(uv, pose, None, z)[0])
            return L.neutral
        idx = valid.nonzero().flatten()
        if idx.numel() == 0:
            raise ValueError("no face found in the calibration frames")
        uv, z = self._split(points[idx])
        L.set_neutral(L.rig_neutral)
        for _ in range(2):
            sol = self.solve(points[idx])
            lifted = L.lift(uv, sol["pose"], sol["weights"], z)
            L.set_neutral(estimate_neutral(lifted, sol["weights"].sum(-1)))
        return L.neutral

    def project_fitted(self, pose: Tensor, weights: Tensor) -> Tensor:
        """``(B, K, 2)`` pixels of the fitted face's landmark vertices."""
        return project(self.lifter.shape(weights), pose, self.camera)


# --------------------------------------------------------------------------------------------
# sources of landmarks
# --------------------------------------------------------------------------------------------
class _Stream:
    """Landmarks frame by frame from an in-memory track, a landmark file or images."""

    def __init__(self, source, scheme=None, tracker=None, fps=None):
        self.frame_source = None
        self.tracker = tracker
        self.lazy = None
        track = None
        if hasattr(source, "iter_points"):  # torchface.video.landmark_stream: frame by frame
            self.lazy = source.as_scheme(scheme)
            self.fps = float(fps or source.fps)
            self.image_size = tuple(int(s) for s in source.image_size)
            self.length = len(source)
            self.native = self.scheme = self.lazy.scheme
            return
        if hasattr(source, "landmarks") and hasattr(source, "scheme"):
            track = source
        elif isinstance(source, (str, os.PathLike)) and Path(source).suffix.lower() in \
                LANDMARK_SUFFIXES and Path(source).is_file():
            from torchface.video import read_landmarks

            track = read_landmarks(source)
        if track is not None:
            self._init_track(track, scheme, fps)
        else:
            from torchface.video import open_frames

            self.frame_source = open_frames(source, fps=fps) if fps else open_frames(source)
            self.fps = float(self.frame_source.fps)
            self.image_size = tuple(int(s) for s in self.frame_source.size)
            self.length = len(self.frame_source)
            self.native = "mediapipe468"
            self.scheme = scheme or None  # decided with the rig (see resolve_scheme)

    def _init_track(self, track, scheme, fps):
        lm = np.asarray(track.landmarks, dtype=np.float32)
        sch = str(track.scheme)
        if sch not in SCHEME_POINTS:
            raise ValueError(f"landmark scheme {sch!r} is not one of {sorted(SCHEME_POINTS)}")
        if lm.ndim != 3 or lm.shape[1] != SCHEME_POINTS[sch] or lm.shape[2] not in (2, 3):
            raise ValueError(f"{sch} landmarks must be (T, {SCHEME_POINTS[sch]}, 2|3), got "
                             f"{lm.shape}")
        if lm.shape[0] == 0:
            raise ValueError("the landmark track has no frames")
        valid = getattr(track, "valid", None)
        valid = np.ones(lm.shape[0], bool) if valid is None else np.asarray(valid, bool)
        valid = valid & np.isfinite(lm).all((1, 2))
        if scheme is not None and scheme != sch:
            if scheme == "ibug68" and sch == "mediapipe468":
                from torchface.video import mediapipe_to_ibug68

                lm = np.asarray(mediapipe_to_ibug68(lm), dtype=np.float32)
                sch = "ibug68"
            else:
                raise ValueError(f"cannot use {sch} landmarks as {scheme}")
        self.track_landmarks, self.track_valid = lm, valid
        self.fps = float(fps or getattr(track, "fps", None) or 30.0)
        size = getattr(track, "image_size", None)
        if size is None:
            raise ValueError("the landmark track has no image_size (needed for the camera)")
        self.image_size = (int(size[0]), int(size[1]))
        self.length = lm.shape[0]
        self.native = sch
        self.scheme = sch

    def resolve_scheme(self, rig):
        """For image sources: the face mesh's own 468 points when the rig has a correspondence
        for them, else the 68 iBUG points derived from them."""
        if self.scheme is not None:
            return self.scheme
        try:
            _correspondence(rig, "mediapipe468")
            self.scheme = "mediapipe468"
        except (ValueError, ImportError, KeyError):
            self.scheme = "ibug68"
        return self.scheme

    def points(self, start: int = 0) -> Iterator[tuple]:
        """``(index, time_s, points (P, D) float32 | None)`` from frame ``start`` on."""
        if self.lazy is not None:
            yield from self.lazy.iter_points(start, self.fps)
            return
        if self.frame_source is None:
            for i in range(start, self.length):
                p = self.track_landmarks[i] if self.track_valid[i] else None
                yield i, i / self.fps, p
            return
        tracker = self.tracker
        if tracker is None:
            from torchface.video import FaceTracker

            tracker = self.tracker = FaceTracker()
        convert = None
        if self.scheme == "ibug68":
            from torchface.video import mediapipe_to_ibug68

            convert = mediapipe_to_ibug68
        for i, t, image in self.frame_source.frames(start):
            face = tracker.process(image)
            if face is None:
                yield i, t, None
                continue
            lm = np.asarray(face.landmarks, dtype=np.float32)
            if convert is not None:
                lm = np.asarray(convert(lm), dtype=np.float32)
            yield i, t, lm


# --------------------------------------------------------------------------------------------
# the sequence
# --------------------------------------------------------------------------------------------
def track_iter(
    source,
    rig,
    *,
    smooth: float = 1.0,
    neutral_frame: int | None = None,
    solver: str = "exact",
    lam: float | None = None,
    gamma: float = 0.0,
    focal: float | None = None,
    scheme: str | None = None,
    iterations: int = 3,
    chunk_size: int = 256,
    calibration_frames: int = 300,
    start: int = 0,
    neutral: Tensor | None = None,
    tracker=None,
    progress: bool | None = False,
    info: dict | None = None,
) -> Iterator[TrackChunk]:
    r"""Track a sequence chunk by chunk, with bounded memory (see the module docstring).

    Args: as :func:`track`, plus
        chunk_size: frames per yielded chunk (and per solver batch).
        start: first frame to yield (``--resume``); earlier frames are read again only for
            the smoother's look-behind (and the calibration when ``neutral`` is not given).
        neutral: ``(K, 3)`` a neutral estimated before (skips the calibration).
        tracker: a landmark tracker with ``process(image) -> face | None`` (default
            :class:`torchface.video.FaceTracker`).
        info: a dict filled, before the first chunk, with ``solver`` (the
            :class:`SequenceSolver`), ``fps``, ``image_size``, ``length``, ``scheme``,
            ``margin``, ``frame_source``.

    Yields:
        :class:`TrackChunk` of consecutive frames, ``start`` first.
    """
    from torchface.video.progress import Progress

    if smooth < 0:
        raise ValueError(f"smooth must be >= 0, got {smooth}")
    if chunk_size < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
    stream = _Stream(source, scheme, tracker)
    scheme = stream.resolve_scheme(rig)
    sol = SequenceSolver(rig, scheme, stream.image_size, focal=focal, lam=lam, gamma=gamma,
                         solver=solver, iterations=iterations)
    margin = smoothing_margin(smooth)
    if info is not None:
        info.update(solver=sol, fps=stream.fps, image_size=stream.image_size,
                    length=stream.length, scheme=scheme, margin=margin,
                    frame_source=stream.frame_source)
    n_points = SCHEME_POINTS[scheme]
    dim = 3 if scheme == "mediapipe468" else 2
    dtype = rig.dtype

    bar = Progress(stream.length, "tracking", initial=start, enabled=progress)
    first = max(0, int(start) - margin)
    items = stream.points(0 if neutral is None else first)

    # calibration: the person's neutral from the first frames (landmarks only are kept)
    pending: list = []
    if neutral is not None:
        sol.lifter.set_neutral(torch.as_tensor(neutral, dtype=dtype))
    else:
        need = max(int(calibration_frames), 1)
        if neutral_frame is not None:
            need = max(need, int(neutral_frame) + 1)
        first_face = None
        # the first `need` frames from the first face on (a face may appear late)
        for item in items:
            pending.append(item)
            if first_face is None and item[2] is not None:
                first_face = len(pending) - 1
            if len(pending) >= need + (first_face or 0) and (
                    first_face is not None or neutral_frame is not None):
                break
        if not pending:
            raise ValueError("the source has no frames")
        P = np.full((len(pending), n_points, dim), np.nan, np.float32)
        valid = np.zeros(len(pending), bool)
        for j, (_, _, p) in enumerate(pending):
            if p is not None:
                P[j] = p[:, :dim]
                valid[j] = True
        if neutral_frame is not None and not valid.any():
            raise ValueError(f"neutral frame {neutral_frame} has no face")
        if valid.any():
            sol.calibrate(torch.from_numpy(np.nan_to_num(P)), torch.from_numpy(valid),
                          neutral_frame, pending[0][0])
        if info is not None:
            info["neutral"] = sol.lifter.neutral
        pending = [it for it in pending if it[0] >= first]
    if info is not None:
        info["neutral"] = sol.lifter.neutral

    # per-frame results of the look-behind/look-ahead window
    buf = {k: [] for k in ("frames", "times", "valid", "points", "pose", "weights", "rms")}
    N = rig.num_shapes
    hold_w = np.zeros(N)
    hold_p = sol.rest_pose.double().numpy()
    have_hold = False
    next_emit = int(start)

    def solve_batch(batch):
        n = len(batch)
        P = np.full((n, n_points, dim), np.nan, np.float32)
        valid = np.zeros(n, bool)
        for j, (_, _, p) in enumerate(batch):
            if p is not None:
                P[j] = p[:, :dim]
                valid[j] = True
        pose = np.zeros((n, 6))
        w = np.zeros((n, N))
        rms = np.full(n, np.nan)
        if valid.any():
            with torch.no_grad():
                r = sol.solve(torch.from_numpy(P[valid]))
            pose[valid] = r["pose"].double().numpy()
            w[valid] = r["weights"].double().numpy()
            rms[valid] = r["rms"].double().numpy()
        buf["frames"] += [b[0] for b in batch]
        buf["times"] += [b[1] for b in batch]
        buf["valid"].append(valid)
        buf["points"].append(P)
        buf["pose"].append(pose)
        buf["weights"].append(w)
        buf["rms"].append(rms)

    def cat(k):
        v = buf[k]
        if k in ("frames", "times"):
            return np.asarray(v)
        return np.concatenate(v) if v else np.zeros((0,))

    def compact(arrays):
        for k in ("valid", "points", "pose", "weights", "rms"):
            buf[k] = [arrays[k]]

    def emit(final: bool):
        nonlocal next_emit, hold_w, hold_p, have_hold
        frames = np.asarray(buf["frames"])
        if frames.size == 0:
            return None
        last = frames[-1]
        hi = next_emit + chunk_size
        if not final and last < hi - 1 + margin:
            return None
        hi = min(hi, last + 1)
        if hi <= next_emit:
            return None
        arrays = {k: cat(k) for k in ("valid", "points", "pose", "weights", "rms")}
        times = np.asarray(buf["times"])
        lo_w = np.searchsorted(frames, next_emit - margin)
        hi_w = np.searchsorted(frames, hi + margin)
        sl = slice(lo_w, hi_w)
        valid = arrays["valid"][sl]
        out_sl = slice(np.searchsorted(frames, next_emit) - lo_w,
                       np.searchsorted(frames, hi) - lo_w)
        # a leading gap holds the last emitted values (rest before the first face ever)
        pose = _fill(arrays["pose"][sl], valid, smooth, hold_p, hold_p)[out_sl]
        weights = _fill(arrays["weights"][sl], valid, smooth, hold_w, hold_w)[out_sl]
        if sol.lower is not None or sol.upper is not None:
            weights = np.clip(weights, sol.lower, sol.upper)
        v_out = valid[out_sl]
        pts = arrays["points"][sl][out_sl]
        pose_t = torch.from_numpy(pose).to(dtype)
        w_t = torch.from_numpy(weights).to(dtype)
        with torch.no_grad():
            fitted = sol.project_fitted(pose_t, w_t)
        obs = torch.from_numpy(pts[:, sol.point_ids.numpy(), :2]).to(dtype)
        resid = (fitted - obs).norm(dim=-1).mean(-1)
        resid[~torch.from_numpy(v_out)] = float("nan")
        chunk = TrackChunk(
            frames=torch.from_numpy(frames[sl][out_sl].astype(np.int64)),
            times=torch.from_numpy(times[sl][out_sl].astype(np.float64)),
            weights=w_t,
            pose=pose_t,
            face_found=torch.from_numpy(v_out.copy()),
            landmarks=torch.from_numpy(pts.copy()),
            fitted=fitted,
            residual_px=resid,
            rms=torch.from_numpy(arrays["rms"][sl][out_sl]).to(dtype),
        )
        if v_out.any() or have_hold:
            hold_w, hold_p, have_hold = weights[-1], pose[-1], True
        next_emit = hi
        # drop what no later window needs
        keep = np.searchsorted(frames, next_emit - margin)
        buf["frames"] = buf["frames"][keep:]
        buf["times"] = buf["times"][keep:]
        compact({k: v[keep:] for k, v in arrays.items()})
        return chunk

    def batches():
        batch = []
        for item in pending:
            batch.append(item)
            if len(batch) == chunk_size:
                yield batch
                batch = []
        for item in items:
            if item[0] < first:
                continue
            batch.append(item)
            if len(batch) == chunk_size:
                yield batch
                batch = []
        if batch:
            yield batch

    try:
        for batch in batches():
            solve_batch(batch)
            while True:
                chunk = emit(False)
                if chunk is None:
                    break
                bar.update(len(chunk))
                yield chunk
        while True:
            chunk = emit(True)
            if chunk is None:
                break
            bar.update(len(chunk))
            yield chunk
    finally:
        bar.close()


def track(
    source,
    rig,
    *,
    smooth: float = 1.0,
    neutral_frame: int | None = None,
    solver: str = "exact",
    lam: float | None = None,
    gamma: float = 0.0,
    focal: float | None = None,
    scheme: str | None = None,
    iterations: int = 3,
    calibration_frames: int = 300,
    chunk_size: int = 256,
    tracker=None,
    progress: bool | None = False,
) -> TrackResult:
    r"""Blendshape weights and head pose for every frame of a face video or landmark track.

    Args:
        source: a video file, an image, a folder of images, a landmark file (``.npz`` /
            OpenFace ``.csv``, see :func:`torchface.video.read_landmarks`) or an in-memory
            landmark track (anything with ``landmarks (T, P, 2|3)``, ``scheme``, ``fps``,
            ``image_size`` and optional ``valid (T,)``, e.g. a
            :class:`torchface.video.LandmarkTrack`).
        rig: the :class:`~torchface.core.rig.BlendshapeRig` to drive.
        smooth: temporal smoothing time scale in frames (0: off; see :func:`whittaker_smooth`).
        neutral_frame: a frame showing the person's neutral face (default: estimated).
        solver: ``"exact"`` or ``"lbfgs"`` (:func:`~torchface.core.fit.fit_weights`).
        lam, gamma: eq (9)'s ``lambda`` (default :func:`~torchface.core.fit.default_lambda`)
            and ``gamma``.
        focal: focal length in pixels (default ``max(W, H)``).
        scheme: landmark scheme to fit (default: the track's; for images the face mesh's 468
            points where the rig has a correspondence, else the 68 iBUG points).
        iterations: pose/expression alternations per frame.
        calibration_frames: how many leading frames the neutral is estimated from.
        chunk_size: frames per solver batch.
        tracker: a landmark tracker for image sources (default ``FaceTracker()``).
        progress: ``None``: a progress bar on a terminal, plain lines on a non-terminal
            stderr (:class:`torchface.video.progress.Progress`); ``False``: silent.

    Returns:
        :class:`TrackResult`.

    Raises:
        ValueError: unreadable source, no frames, a landmark track of the wrong shape or
            scheme, a rig without the needed landmarks.

    Example:
        >>> result = track("face.mp4", load_rig("ict_face.npz"))         # doctest: +SKIP
        >>> result.weights.shape, result.pose.shape                       # doctest: +SKIP
        (torch.Size([472, 53]), torch.Size([472, 6]))
    """
    info: dict = {}
    chunks = list(track_iter(source, rig, smooth=smooth, neutral_frame=neutral_frame,
                             solver=solver, lam=lam, gamma=gamma, focal=focal, scheme=scheme,
                             iterations=iterations, chunk_size=chunk_size,
                             calibration_frames=calibration_frames, tracker=tracker,
                             progress=progress, info=info))
    sol: SequenceSolver = info["solver"]
    if chunks and not any(bool(c.face_found.any()) for c in chunks):
        warnings.warn(f"no face found in any of the {sum(len(c) for c in chunks)} frames",
                      stacklevel=2)
    return TrackResult.from_chunks(
        chunks, names=list(rig.names), fps=info["fps"], image_size=info["image_size"],
        scheme=info["scheme"], camera=sol.camera, point_ids=sol.point_ids,
        vertex_ids=sol.vertex_ids, neutral=sol.lifter.neutral,
    )
