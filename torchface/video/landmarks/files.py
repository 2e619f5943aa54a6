"""Landmark tracks on disk: our ``.npz`` and OpenFace 2.0 ``.csv``.

``.npz`` keys: ``landmarks`` ``(T, K, 2|3)`` float (pixels), ``scheme`` (``"ibug68"``,
``"mediapipe468"`` or ``"mediapipe478"``), ``fps``, ``image_size`` ``(W, H)``, optional
``valid`` ``(T,)`` bool, ``scores`` ``(T,)``, ``times`` ``(T,)`` seconds and the camera's
intrinsics, ``camera`` ``(3, 3)`` pixels (or just ``focal``, pixels): tracking uses them
instead of guessing or estimating the focal length.

OpenFace 2.0 CSV (``FeatureExtraction`` output): columns ``frame``, ``timestamp``,
``confidence``, ``success``, ``x_0..x_67``, ``y_0..y_67`` (2D landmarks, pixels; the other
columns are ignored; OpenFace pads names with a space, which is stripped). The same layout with
468 or 478 columns (``x_0..x_477``, optional ``z_*``) reads as ``mediapipe468`` /
``mediapipe478``; that is also what
:func:`write_landmarks` writes for ``.csv``.
"""

from __future__ import annotations

import csv
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from torchface.video.landmarks.schemes import SCHEMES, convert_scheme

__all__ = ["LandmarkTrack", "is_landmark_file", "read_landmarks", "write_landmarks"]


@dataclass
class LandmarkTrack:
    """Per-frame landmarks of one face.

    Attributes:
        landmarks: ``(T, K, 2|3)`` float, image pixels (``x`` right, ``y`` down; ``z`` relative
            depth in the same scale for the 468 scheme). Frames with ``valid`` False hold
            anything (zeros or NaN).
        scheme: ``"ibug68"`` (K = 68), ``"mediapipe468"`` (K = 468) or ``"mediapipe478"``.
        fps: frames per second.
        image_size: ``(W, H)`` of the frames in pixels, or ``None`` when the file does not say
            (OpenFace CSV).
        valid: ``(T,)`` bool, a face was found in the frame.
        scores: ``(T,)`` detector confidence, or ``None``.
        times: ``(T,)`` seconds, or ``None`` (then ``index / fps``).
        camera: ``(3, 3)`` pinhole intrinsics in pixels of the camera that filmed it, or
            ``None`` (unknown).

    Raises:
        ValueError: wrong shapes, an unknown scheme, a K that does not match the scheme.
    """

    landmarks: np.ndarray
    scheme: str
    fps: float
    image_size: tuple | None
    valid: np.ndarray
    scores: np.ndarray | None = None
    times: np.ndarray | None = None
    camera: np.ndarray | None = None

    def __post_init__(self):
        self.landmarks = np.asarray(self.landmarks)
        if not np.issubdtype(self.landmarks.dtype, np.floating):
            self.landmarks = self.landmarks.astype(np.float32)
        lm = self.landmarks
        if lm.ndim != 3 or lm.shape[-1] not in (2, 3):
            raise ValueError(f"landmarks must be (T, K, 2|3), got {lm.shape}")
        if self.scheme not in SCHEMES:
            raise ValueError(f"unknown landmark scheme {self.scheme!r}; expected one of "
                             f"{sorted(SCHEMES)}")
        if lm.shape[1] != SCHEMES[self.scheme]:
            raise ValueError(f"scheme {self.scheme} has {SCHEMES[self.scheme]} points, the "
                             f"landmarks have {lm.shape[1]}")
        self.valid = np.asarray(self.valid, dtype=bool).reshape(-1)
        if self.valid.shape != (lm.shape[0],):
            raise ValueError(f"valid must be ({lm.shape[0]},), got {self.valid.shape}")
        self.fps = float(self.fps)
        if not (self.fps > 0 and np.isfinite(self.fps)):
            raise ValueError(f"fps must be positive, got {self.fps}")
        if self.image_size is not None:
            size = tuple(int(v) for v in np.asarray(self.image_size).reshape(-1))
            if len(size) != 2 or min(size) <= 0:
                raise ValueError(f"image_size must be (W, H), got {self.image_size}")
            self.image_size = size
        for name in ("scores", "times"):
            v = getattr(self, name)
            if v is not None:
                v = np.asarray(v, np.float64).reshape(-1)
                if v.shape != (lm.shape[0],):
                    raise ValueError(f"{name} must be ({lm.shape[0]},), got {v.shape}")
                setattr(self, name, v)
        if self.camera is not None:
            cam = np.asarray(self.camera, np.float64)
            if cam.shape != (3, 3) or not np.isfinite(cam).all() or cam[0, 0] <= 0:
                raise ValueError(f"camera must be (3, 3) intrinsics with fx > 0, got {cam}")
            self.camera = cam

    def __len__(self) -> int:
        return self.landmarks.shape[0]

    @property
    def num_points(self) -> int:
        return self.landmarks.shape[1]

    def time_s(self) -> np.ndarray:
        """``(T,)`` seconds of each frame (``times`` or ``index / fps``)."""
        return self.times if self.times is not None else np.arange(len(self)) / self.fps

    def to_ibug68(self) -> LandmarkTrack:
        """The same track in the 68-point iBUG scheme (see ``mediapipe_to_ibug68``)."""
        if self.scheme == "ibug68":
            return self
        return LandmarkTrack(convert_scheme(self.landmarks, self.scheme, "ibug68"), "ibug68",
                             self.fps, self.image_size, self.valid, self.scores, self.times,
                             self.camera)


def _scalar(v):
    v = np.asarray(v)
    return v.item() if v.size == 1 else v


def _read_npz(path: Path, fps, image_size) -> LandmarkTrack:
    try:
        data = np.load(path, allow_pickle=False)
    except Exception as exc:  # noqa: BLE001 - any unreadable file is one message
        raise ValueError(f"cannot read landmark file {path}: {exc}") from None
    with data:
        missing_keys(path, data.files)
        lm = np.asarray(data["landmarks"])
        scheme = str(_scalar(data["scheme"]))
        if fps is None:
            fps = float(_scalar(data["fps"])) if "fps" in data.files else 30.0
        if image_size is None and "image_size" in data.files:
            image_size = tuple(np.asarray(data["image_size"]).reshape(-1).tolist())
            if image_size == (0, 0):  # written for a track without a known size
                image_size = None
        if "valid" in data.files:
            valid = np.asarray(data["valid"])
        elif lm.ndim == 3:
            # a face where some point has a finite, non-zero x, y (NaN: a missing point)
            xy = lm[..., :2]
            valid = (np.isfinite(xy).all(-1).any(-1)
                     & (np.nansum(np.abs(xy), axis=(1, 2)) > 0))
        else:
            valid = np.ones(len(lm), bool)
        extra = {k: np.asarray(data[k]) for k in ("scores", "times", "camera")
                 if k in data.files}
        if "camera" not in extra and "focal" in data.files:
            if image_size is None:
                raise ValueError("a focal length without image_size (needed for the "
                                 "principal point)")
            f = float(_scalar(data["focal"]))
            extra["camera"] = np.array([[f, 0, image_size[0] / 2], [0, f, image_size[1] / 2],
                                        [0, 0, 1]])
    return LandmarkTrack(lm, scheme, fps, image_size, valid, **extra)


#: landmark columns ``x_0..`` of the OpenFace CSV layout -> the scheme they hold
CSV_SCHEMES = {68: "ibug68", 468: "mediapipe468", 478: "mediapipe478"}


def missing_keys(path, present) -> None:
    """Refuse a ``.npz`` landmark file without ``landmarks`` and ``scheme`` (one message)."""
    missing = [k for k in ("landmarks", "scheme") if k not in present]
    if missing:
        raise ValueError(f"landmark file {path} lacks {', '.join(missing)} "
                         f"(it has {', '.join(sorted(present)) or 'nothing'})")


def csv_layout(path, reader) -> tuple[list[str], dict[str, int], str, np.ndarray]:
    """The header row of an OpenFace-layout CSV read from ``reader`` (a ``csv.reader``):
    ``(header, column index by name, scheme, ids)`` with ``ids`` ``(K, D)`` the columns of
    each landmark's ``x, y[, z]`` (``row[ids]`` is one frame's points)."""
    try:
        header = [h.strip() for h in next(reader)]
    except StopIteration:
        raise ValueError(f"landmark file {path} is empty") from None
    except (csv.Error, UnicodeDecodeError) as exc:
        raise ValueError(f"landmark file {path}: not a CSV ({exc})") from None
    col = {h: i for i, h in enumerate(header)}
    k = 0
    while f"x_{k}" in col and f"y_{k}" in col:
        k += 1
    scheme = CSV_SCHEMES.get(k)
    if scheme is None:
        raise ValueError(
            f"landmark file {path} has {k} landmark columns x_0.., y_0..; expected 68 "
            "(OpenFace 2.0 / iBUG), 468 or 478 (MediaPipe)"
        )
    axes = ["x", "y"] + (["z"] if all(f"z_{i}" in col for i in range(k)) else [])
    ids = np.array([[col[f"{a}_{i}"] for a in axes] for i in range(k)])
    return header, col, scheme, ids


def fps_from_times(times, default: float | None = 30.0) -> float | None:
    """``1 / median`` of the steps between timestamps, or ``default`` where that is no
    positive finite number (fewer than two stamps, stamps that do not increase)."""
    if times is None or len(times) < 2:
        return default
    step = float(np.median(np.diff(times)))
    return 1.0 / step if np.isfinite(step) and step > 0 else default


def _read_csv(path: Path, fps, image_size) -> LandmarkTrack:
    with open(path, newline="") as f:
        reader = csv.reader(f)
        header, col, scheme, ids = csv_layout(path, reader)
        rows = [r for r in reader if r]
    if not rows:
        raise ValueError(f"landmark file {path} has no frames")
    try:
        table = np.array([[float(v) for v in r] for r in rows], np.float64)
    except ValueError as exc:
        raise ValueError(f"landmark file {path} has a non-numeric value: {exc}") from None
    if table.shape[1] != len(header):
        raise ValueError(f"landmark file {path}: rows have {table.shape[1]} values, the header "
                         f"{len(header)}")
    lm = table[:, ids]
    valid = (table[:, col["success"]] > 0.5) if "success" in col else np.ones(len(table), bool)
    times = table[:, col["timestamp"]] if "timestamp" in col else None
    scores = table[:, col["confidence"]] if "confidence" in col else None
    if fps is None:
        fps = fps_from_times(times)
    return LandmarkTrack(lm.astype(np.float32), scheme, fps, image_size, valid, scores, times)


def read_landmarks(path, *, fps: float | None = None, image_size=None) -> LandmarkTrack:
    """Read a landmark track from ``.npz`` or OpenFace 2.0 ``.csv``.

    Args:
        path: the file.
        fps: override the frame rate (default: the file's; for CSV ``1 / median(diff(
            timestamp))``, else 30).
        image_size: ``(W, H)`` when the file does not carry it (OpenFace CSV) or to override.

    Returns:
        :class:`LandmarkTrack`.

    Raises:
        FileNotFoundError: no such file.
        ValueError: an unknown format, missing keys or columns, a wrong shape or an unknown
            scheme (the message names the file).
    """
    path = Path(path).expanduser()
    if not path.is_file():
        raise FileNotFoundError(f"no such landmark file: {path}")
    suffix = path.suffix.lower()
    if suffix not in (".npz", ".csv"):
        raise ValueError(f"landmark file {path}: unknown format {suffix!r} (expected .npz or .csv)")
    reader = _read_npz if suffix == ".npz" else _read_csv
    try:
        return reader(path, fps, image_size)
    except ValueError as exc:
        msg = str(exc)
        raise ValueError(msg if str(path) in msg else f"landmark file {path}: {msg}") from None


def write_landmarks(path, track: LandmarkTrack) -> Path:
    """Write a :class:`LandmarkTrack` as ``.npz`` (any scheme) or ``.csv`` (OpenFace layout).

    Returns:
        the path written.

    Raises:
        ValueError: an unknown suffix, or ``track`` is not a :class:`LandmarkTrack`.
    """
    if not isinstance(track, LandmarkTrack):
        raise ValueError(f"track must be a LandmarkTrack, got {type(track).__name__}")
    path = Path(path).expanduser()
    suffix = path.suffix.lower()
    path.parent.mkdir(parents=True, exist_ok=True)
    if suffix == ".npz":
        extra = {k: getattr(track, k) for k in ("scores", "times", "camera")
                 if getattr(track, k) is not None}
        size = np.asarray(track.image_size if track.image_size is not None else (0, 0), np.int64)
        np.savez_compressed(path, landmarks=track.landmarks, scheme=np.str_(track.scheme),
                            fps=np.float64(track.fps), image_size=size, valid=track.valid,
                            **extra)
        return path
    if suffix != ".csv":
        raise ValueError(f"{path}: unknown landmark format {suffix!r} (expected .npz or .csv)")
    k, d = track.landmarks.shape[1:]
    axes = "xyz"[:d]
    header = ["frame", "timestamp", "confidence", "success"] + [
        f"{a}_{i}" for a in axes for i in range(k)
    ]
    scores = track.scores if track.scores is not None else track.valid.astype(np.float64)
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        for t, (time_s, ok) in enumerate(zip(track.time_s(), track.valid, strict=True)):
            pts = np.where(ok, track.landmarks[t], 0.0)
            w.writerow([t + 1, f"{time_s:.6f}", f"{scores[t]:.4f}", int(ok)]
                       + [f"{v:.4f}" for v in pts.T.reshape(-1)])
    return path


def is_landmark_file(path) -> bool:
    """``True`` for a path that :func:`read_landmarks` would read (by suffix)."""
    return isinstance(path, (str, os.PathLike)) and Path(path).suffix.lower() in (".npz", ".csv")
