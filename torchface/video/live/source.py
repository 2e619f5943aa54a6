"""Live input: frames of a camera, a stream or a video file played in real time.

A file is *played in real time*: each frame is due at its own timestamp after the start, and
frames already late when the tracker asks for the next one are skipped (grabbed, not decoded),
as a camera would have dropped them. Each frame carries the wall-clock time it arrived, so the
latency is measured from arrival to result.
"""

from __future__ import annotations

import time
from pathlib import Path

__all__ = ["LiveSource", "open_live"]


class LiveSource:
    """Frames of a camera, a stream or a video file, as they arrive.

    Args:
        source: a camera index (int or digits, e.g. ``"0"``), a stream URL (``scheme://``) or
            a video file.
        realtime: play a file at its own frame rate, skipping frames that are late (default
            ``True``; ``False`` delivers every frame as fast as it is asked for). Cameras and
            streams are real time anyway.
        fps: frame rate to assume where the source does not report one (default 30).
        stall_s: a stream that sends no frame for this long has ended (its :attr:`stalled`
            is set); a camera or file is read without a limit.

    Attributes:
        kind: ``"camera"``, ``"stream"`` or ``"file"``; fps; size ``(W, H)``; dropped: frames
            skipped so far because they were late; stalled: a stream stopped sending (it
            stalled for ``stall_s`` or closed) after its first frame.

    Raises:
        ValueError: the source cannot be opened or gives no frame.
    """

    def __init__(self, source, *, realtime: bool = True, fps: float | None = None,
                 stall_s: float = 5.0) -> None:
        import cv2

        s = str(source).strip()
        if isinstance(source, int) or s.isdigit():
            self.kind, target = "camera", int(s)
        elif "://" in s:
            self.kind, target = "stream", s
        else:
            if not Path(s).is_file():
                raise ValueError(f"{s}: no such video file (or camera index / stream URL)")
            self.kind, target = "file", s
        self.source = target
        self.stalled, self.stall_s = False, float(stall_s)
        if self.kind == "stream":  # FFmpeg's own wait for a silent stream is half a minute
            ms = int(1000 * stall_s)
            self.cap = cv2.VideoCapture(target, cv2.CAP_FFMPEG,
                                        [cv2.CAP_PROP_OPEN_TIMEOUT_MSEC, max(ms, 10_000),
                                         cv2.CAP_PROP_READ_TIMEOUT_MSEC, ms])
        else:
            self.cap = cv2.VideoCapture(target)
        if not self.cap.isOpened():
            raise ValueError(f"{s}: cannot open this {self.kind} with OpenCV")
        own = float(self.cap.get(cv2.CAP_PROP_FPS) or 0.0)
        self.fps = float(fps or (own if 1.0 <= own <= 1000.0 else 30.0))
        w = int(self.cap.get(cv2.CAP_PROP_FRAME_WIDTH))
        h = int(self.cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        self.size = (w, h)
        self.realtime = bool(realtime)
        self.dropped = 0

    def close(self) -> None:
        self.cap.release()

    def __enter__(self) -> LiveSource:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def frames(self):
        """Iterate over ``(index, time_s, image_bgr, arrived)``: the source's frame index, its
        time (file: ``index / fps``; camera and stream: seconds since the first frame), the
        ``(H, W, 3)`` uint8 image and the ``time.perf_counter()`` at which it arrived."""
        start = None
        index = -1
        while True:
            if self.kind == "file" and self.realtime:
                index += 1
                due = index / self.fps
                if start is None:
                    start = time.perf_counter()
                now = time.perf_counter() - start
                if now > due + 1.0 / self.fps:
                    # late by more than a frame: a camera would have dropped it
                    if not self.cap.grab():
                        return
                    self.dropped += 1
                    continue
                if now < due:
                    time.sleep(due - now)
                ok, image = self.cap.read()
                if not ok:
                    return
                yield index, due, image, start + max(due, now)
                continue
            ok, image = self.cap.read()
            arrived = time.perf_counter()
            if not ok:
                self.stalled = self.kind == "stream" and index >= 0
                return
            index += 1
            if start is None:
                start = arrived
            t = index / self.fps if self.kind == "file" else arrived - start
            yield index, t, image, arrived

    __iter__ = frames


def open_live(source, **kwargs) -> LiveSource:
    """:class:`LiveSource` (``kwargs`` as there)."""
    return LiveSource(source, **kwargs)
