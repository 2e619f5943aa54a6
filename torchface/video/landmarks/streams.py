"""Landmarks frame by frame, whatever they come from: an in-memory track, a landmark file, or
images run through the face tracker."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from torchface.video.landmarks.schemes import SCHEMES, convert_scheme

__all__ = ["LandmarkStream", "LANDMARK_SUFFIXES"]

LANDMARK_SUFFIXES = (".npz", ".csv")


class LandmarkStream:
    """Landmarks frame by frame from an in-memory track, a landmark file or images.

    Args:
        source: a :class:`~torchface.video.LandmarkTrack`-like object (``landmarks``,
            ``scheme``, ``fps``, ``image_size``, optional ``valid`` and ``camera``), a landmark
            file, or anything :func:`~torchface.video.open_frames` opens.
        scheme: the scheme to deliver (default: the source's; see :meth:`resolve_scheme`).
        tracker: a landmark tracker for images (default a new
            :class:`~torchface.video.FaceTracker`, 478 points where installed).
        fps: override the frame rate.

    Attributes:
        fps, image_size ``(W, H)``, length (frames; 0 when unknown), native (the scheme the
        source gives), scheme (the one delivered, once resolved), camera (``(3, 3)``
        intrinsics the source carries, or ``None``), frame_source (for images).

    Raises:
        ValueError: an unreadable source, a track of the wrong shape, no image size.
    """

    def __init__(self, source, scheme=None, tracker=None, fps=None):
        self.frame_source = None
        self.tracker = tracker
        self.camera = None
        self.lazy = None
        track = None
        if hasattr(source, "iter_points"):
            # a landmark file read frame by frame (torchface.video.landmarks.file_stream): memory
            # independent of its length
            self.lazy = source.as_scheme(scheme)
            self.fps = float(fps or source.fps)
            self.image_size = tuple(int(s) for s in source.image_size)
            self.length = len(source)
            self.native = self.scheme = self.lazy.scheme
            cam = getattr(source, "camera", None)
            self.camera = None if cam is None else np.asarray(cam, np.float64)
            return
        if hasattr(source, "landmarks") and hasattr(source, "scheme"):
            track = source
        elif isinstance(source, (str, os.PathLike)) and Path(source).suffix.lower() in \
                LANDMARK_SUFFIXES and Path(source).is_file():
            from torchface.video import read_landmarks

            track = read_landmarks(source)
        if track is not None:
            self._init_track(track, scheme, fps)
            return
        from torchface.video import open_frames

        self.frame_source = open_frames(source, fps=fps) if fps else open_frames(source)
        self.fps = float(self.frame_source.fps)
        self.image_size = tuple(int(s) for s in self.frame_source.size)
        self.length = len(self.frame_source)
        if self.tracker is None:
            from torchface.video import FaceTracker

            self.tracker = FaceTracker()
        self.native = getattr(self.tracker, "scheme", "mediapipe468")
        if scheme is not None:
            convert_scheme(np.zeros((SCHEMES[self.native], 2)), self.native, scheme)
        self.scheme = scheme  # None: decided with the rig (resolve_scheme)

    def _init_track(self, track, scheme, fps):
        lm = np.asarray(track.landmarks, dtype=np.float32)
        sch = str(track.scheme)
        if sch not in SCHEMES:
            raise ValueError(f"landmark scheme {sch!r} is not one of {sorted(SCHEMES)}")
        if lm.ndim != 3 or lm.shape[1] != SCHEMES[sch] or lm.shape[2] not in (2, 3):
            raise ValueError(f"{sch} landmarks must be (T, {SCHEMES[sch]}, 2|3), got "
                             f"{lm.shape}")
        if lm.shape[0] == 0:
            raise ValueError("the landmark track has no frames")
        valid = getattr(track, "valid", None)
        valid = np.ones(lm.shape[0], bool) if valid is None else np.asarray(valid, bool)
        # a frame is face-less only when nothing was seen: a NaN point is a missing point
        valid = valid & np.isfinite(lm[..., :2]).all(-1).any(-1)
        self.native = sch
        if scheme is not None and scheme != sch:
            lm = np.asarray(convert_scheme(lm, sch, scheme), dtype=np.float32)
            sch = scheme
        self.track_landmarks, self.track_valid = lm, valid
        self.fps = float(fps or getattr(track, "fps", None) or 30.0)
        size = getattr(track, "image_size", None)
        if size is None:
            raise ValueError("the landmark track has no image_size (needed for the camera)")
        self.image_size = (int(size[0]), int(size[1]))
        self.length = lm.shape[0]
        self.scheme = sch
        cam = getattr(track, "camera", None)
        self.camera = None if cam is None else np.asarray(cam, np.float64)

    def resolve_scheme(self, rig, correspondence) -> str:
        """For image sources: the tracker's own scheme when the rig has a correspondence for
        it (``correspondence(rig, scheme)`` does not raise), else the 68 iBUG points."""
        if self.scheme is not None:
            return self.scheme
        try:
            correspondence(rig, self.native)
            self.scheme = self.native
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
        yield from prefetched(self._detect(start), self.prefetch)

    #: frames decoded and run through the tracker ahead of the consumer, in a background
    #: thread, so the landmark network runs on one core while the solver uses another (only
    #: landmarks wait: 1024 frames of 478 points are 6 MB); 0: in the consumer's thread
    prefetch = 1024

    def _detect(self, start: int) -> Iterator[tuple]:
        for i, t, image in self.frame_source.frames(start):
            face = self.tracker.process(image)
            if face is None:
                yield i, t, None
                continue
            lm = np.asarray(face.landmarks, dtype=np.float32)
            yield i, t, np.asarray(convert_scheme(lm, self.native, self.scheme), np.float32)


class _Raised:
    def __init__(self, exc: BaseException) -> None:
        self.exc = exc


def prefetched(items: Iterator, depth: int = 32) -> Iterator:
    """``items`` produced in a background thread, up to ``depth`` ahead of the consumer.

    The same items in the same order; an exception in the producer is raised in the consumer
    at the point it happened. When the consumer stops early (closes the generator), the
    producer stops after the item it is working on and ``items`` is closed. ``depth <= 0``
    iterates ``items`` directly.
    """
    if depth <= 0:
        yield from items
        return
    import queue
    import threading

    q: queue.Queue = queue.Queue(maxsize=int(depth))
    stop = threading.Event()
    done = object()

    def put(item) -> bool:
        while not stop.is_set():
            try:
                q.put(item, timeout=0.05)
                return True
            except queue.Full:
                continue
        return False

    def work() -> None:
        try:
            for item in items:
                if not put(item):
                    break
            else:
                put(done)
        except BaseException as exc:  # noqa: BLE001 - handed to the consumer
            put(_Raised(exc))
        finally:
            close = getattr(items, "close", None)
            if close is not None:
                close()

    thread = threading.Thread(target=work, name="torchface-landmarks", daemon=True)
    thread.start()
    try:
        while True:
            item = q.get()
            if item is done:
                return
            if isinstance(item, _Raised):
                raise item.exc
            yield item
    finally:
        stop.set()
        thread.join()
