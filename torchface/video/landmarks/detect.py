"""Run the face tracker over a whole frame source."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from torchface.video.landmarks.files import LandmarkTrack
from torchface.video.landmarks.sources import open_frames

__all__ = ["detect_landmarks", "iter_landmarks"]


def iter_landmarks(source, *, tracker=None, models_dir=None, start: int = 0,
                   stop: int | None = None) -> Iterator[tuple]:
    """Stream the face of every frame: ``(index, time_s, face)`` with ``face`` a
    :class:`~torchface.video.landmarks.detector.FaceMesh` or ``None`` (no face). Memory stays
    bounded whatever the length of the source.

    Args:
        source: anything :func:`~torchface.video.open_frames` opens.
        tracker: a :class:`~torchface.video.FaceTracker` (default: a new one).
        models_dir: model cache folder for a new tracker.
        start, stop: frame range.

    Raises:
        ValueError: a bad source (see :func:`~torchface.video.open_frames`).
        ModelNotInstalledError: the models are missing (run ``torchface models install``).
    """
    from torchface.video.landmarks.detector import FaceTracker

    frames = open_frames(source)
    tracker = tracker if tracker is not None else FaceTracker(models_dir)
    for index, time_s, image in frames.frames(start, stop):
        yield index, time_s, tracker(image)


def detect_landmarks(source, *, tracker=None, models_dir=None, progress: bool | None = None,
                     start: int = 0, stop: int | None = None) -> LandmarkTrack:
    """Face-mesh landmarks (478 or 468 points) of every frame of a video, image or folder.

    Args:
        source: a path or array (see :func:`~torchface.video.open_frames`).
        tracker: a :class:`~torchface.video.FaceTracker` to use (e.g. ``static=True`` for
            unrelated photos).
        models_dir: model cache folder for a new tracker.
        progress: tqdm bar on stderr; ``None`` shows it only on a terminal.
        start, stop: frame range.

    Returns:
        :class:`~torchface.video.LandmarkTrack` with the tracker's scheme (``"mediapipe478"``
        or ``"mediapipe468"``): ``landmarks (T, P, 3)`` float32 pixels (zeros where no face),
        ``valid (T,)``,
        ``scores (T,)``, ``times (T,)``, the source's ``fps`` and ``image_size``.

    Raises:
        ValueError: a bad source.
        ModelNotInstalledError: the models are missing (run ``torchface models install``).
    """
    from tqdm.auto import tqdm

    from torchface.video.landmarks.detector import FaceTracker

    frames = open_frames(source)
    tracker = tracker if tracker is not None else FaceTracker(models_dir)
    total = max(0, (len(frames) if stop is None else min(len(frames), stop)) - start)
    landmarks, valid, scores, times = [], [], [], []
    bar = tqdm(iter_landmarks(frames, tracker=tracker, models_dir=models_dir, start=start,
                              stop=stop),
               total=total, unit="frame", desc="landmarks", disable=None if progress is None
               else not progress, leave=False)
    for _, time_s, face in bar:
        times.append(time_s)
        valid.append(face is not None)
        scores.append(face.score if face is not None else 0.0)
        landmarks.append(face.landmarks if face is not None
                         else np.zeros((getattr(tracker, "num_landmarks", 468), 3), np.float32))
    if not landmarks:
        raise ValueError(f"no frames in {frames!r} from frame {start}")
    return LandmarkTrack(np.stack(landmarks), getattr(tracker, "scheme", "mediapipe468"),
                         frames.fps, frames.size,
                         np.array(valid), np.array(scores), np.array(times))
