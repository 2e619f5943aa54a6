"""Frames from a video file, one image, a folder of images or an array, all alike.

``open_frames(source)`` returns a :class:`FrameSource`: ``.fps``, ``.size`` ``(W, H)``,
``len()`` (frame count; for a video the container's count, which can be approximate) and
iteration over ``(index, time_s, image_bgr)`` with ``image_bgr`` an ``(H, W, 3)`` uint8 array.
Iterating again starts from the first frame again; :meth:`FrameSource.frames` starts later
(``--resume``).

Bad sources raise a one-line :class:`ValueError` at :func:`open_frames` time: a missing path,
an unreadable video, a video without a single decodable frame, a folder without images.
"""

from __future__ import annotations

import os
import re
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

__all__ = ["FrameSource", "IMAGE_EXTENSIONS", "VIDEO_EXTENSIONS", "open_frames"]

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp", ".ppm", ".pgm")
VIDEO_EXTENSIONS = (".mp4", ".mov", ".avi", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg", ".wmv",
                    ".flv", ".gif")
DEFAULT_IMAGE_FPS = 30.0


def _natural_key(path: Path):
    # frame2.png before frame10.png
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", path.name)]


def _read_image(path: Path) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise ValueError(f"cannot read image {path}")
    return image


class FrameSource:
    """Frames of a video, an image, a folder of images or an array (see :func:`open_frames`).

    Attributes:
        path: the source path (``None`` for an array).
        kind: ``"video"``, ``"image"``, ``"folder"`` or ``"array"``.
        fps: frames per second (the video's; ``fps`` given to :func:`open_frames` or 30 for
            images).
        size: ``(W, H)`` of the frames in pixels.
    """

    def __init__(self, kind, path, fps, size, count, *, files=None, array=None):
        self.kind = kind
        self.path = path
        self.fps = float(fps)
        self.size = (int(size[0]), int(size[1]))
        self._count = int(count)
        self._files = files
        self._array = array

    def __len__(self) -> int:
        """Number of frames (for a video: the container's frame count, maybe approximate)."""
        return self._count

    def __repr__(self) -> str:
        where = self.path if self.path is not None else "array"
        return (f"FrameSource({self.kind}: {where}, {len(self)} frames, "
                f"{self.size[0]}x{self.size[1]}, {self.fps:g} fps)")

    def __iter__(self) -> Iterator[tuple]:
        return self.frames()

    def frames(self, start: int = 0, stop: int | None = None) -> Iterator[tuple]:
        """Iterate over ``(index, time_s, image_bgr)`` for ``start <= index < stop``.

        ``time_s`` is ``index / fps``. Frames of a video are decoded in order (skipped frames
        are grabbed, not decoded, so ``start`` is exact even where seeking is not).

        Raises:
            ValueError: an image of a folder cannot be read or has another size than the first.
        """
        start = max(0, int(start))
        if self.kind == "video":
            yield from self._video_frames(start, stop)
            return
        n = len(self) if stop is None else min(len(self), int(stop))
        for i in range(start, n):
            if self.kind == "array":
                image = self._array[i]
            else:
                image = _read_image(self._files[i])
                if (image.shape[1], image.shape[0]) != self.size:
                    raise ValueError(
                        f"image {self._files[i]} is {image.shape[1]}x{image.shape[0]}, the "
                        f"first image of the folder is {self.size[0]}x{self.size[1]}"
                    )
            yield i, i / self.fps, image

    def _video_frames(self, start, stop):
        cap = cv2.VideoCapture(str(self.path))
        try:
            i = 0
            while i < start:
                if not cap.grab():
                    return
                i += 1
            while stop is None or i < stop:
                ok, image = cap.read()
                if not ok or image is None:
                    return
                if image.ndim == 2:
                    image = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
                yield i, i / self.fps, image
                i += 1
        finally:
            cap.release()


def _open_video(path: Path, fps) -> FrameSource:
    cap = cv2.VideoCapture(str(path))
    try:
        if not cap.isOpened():
            raise ValueError(f"cannot read video {path} (not a video OpenCV can decode)")
        ok, first = cap.read()
        if not ok or first is None:
            raise ValueError(f"video {path} has no frames that can be decoded")
        video_fps = cap.get(cv2.CAP_PROP_FPS)
        count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        if count <= 0:  # a container without a frame count: count by grabbing
            count = 1
            while cap.grab():
                count += 1
    finally:
        cap.release()
    if fps is None:
        fps = video_fps if video_fps and np.isfinite(video_fps) and video_fps > 0 else 30.0
    return FrameSource("video", path, fps, (first.shape[1], first.shape[0]), count)


def open_frames(source, *, fps: float | None = None) -> FrameSource:
    """Open a video file, one image, a folder of images, or an array of frames.

    Args:
        source: a path (video: any container OpenCV decodes; image: ``IMAGE_EXTENSIONS``;
            folder: its images in natural name order, ``frame2`` before ``frame10``), an
            ``(H, W, 3)`` or ``(T, H, W, 3)`` uint8 BGR array, or a :class:`FrameSource`
            (returned as is).
        fps: frame rate to report; default: the video's own, else 30 for images and arrays.

    Returns:
        :class:`FrameSource` with ``.fps``, ``.size`` ``(W, H)``, ``len()`` and iteration over
        ``(index, time_s, image_bgr (H, W, 3) uint8)``.

    Raises:
        ValueError: missing path, unreadable video or image, no frames, a folder without
            images, an array of the wrong shape or dtype.

    Example:
        >>> frames = open_frames("face.mp4")                  # doctest: +SKIP
        >>> for index, time_s, image in frames: ...           # doctest: +SKIP
    """
    if isinstance(source, FrameSource):
        return source
    if fps is not None and not (float(fps) > 0):
        raise ValueError(f"fps must be positive, got {fps}")
    if isinstance(source, np.ndarray):
        array = source[None] if source.ndim == 3 else source
        if array.ndim != 4 or array.shape[-1] != 3 or array.dtype != np.uint8 or not len(array):
            raise ValueError(
                f"frames must be an (H, W, 3) or (T, H, W, 3) uint8 BGR array, got "
                f"{source.shape} {source.dtype}"
            )
        return FrameSource("array", None, fps or DEFAULT_IMAGE_FPS,
                           (array.shape[2], array.shape[1]), len(array), array=array)
    if not isinstance(source, (str, os.PathLike)):
        raise ValueError(f"cannot open frames from a {type(source).__name__}")
    path = Path(source).expanduser()
    if not path.exists():
        raise ValueError(f"no such file or folder: {path}")
    if path.is_dir():
        files = sorted(
            (p for p in path.iterdir() if p.is_file() and not p.name.startswith(".")
             and p.suffix.lower() in IMAGE_EXTENSIONS),
            key=_natural_key,
        )
        if not files:
            raise ValueError(
                f"folder {path} has no images ({', '.join(e[1:] for e in IMAGE_EXTENSIONS[:5])}, "
                "...)"
            )
        first = _read_image(files[0])
        return FrameSource("folder", path, fps or DEFAULT_IMAGE_FPS,
                           (first.shape[1], first.shape[0]), len(files), files=files)
    if path.suffix.lower() in IMAGE_EXTENSIONS:
        first = _read_image(path)
        return FrameSource("image", path, fps or DEFAULT_IMAGE_FPS,
                           (first.shape[1], first.shape[0]), 1, files=[path])
    return _open_video(path, fps)
