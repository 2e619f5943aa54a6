"""Per-frame confidence of a track: ``confidence.csv``.

One row per frame, written as chunks finish (``--resume`` appends)::

    frame,face_found,score,residual_px,residual_iod,rms

* ``score``: the face mesh's confidence in ``[0, 1]`` for the frame (empty where the source
  gives none, e.g. a landmark file without scores; 0 without a face);
* ``residual_px``: mean distance between the fitted face's landmarks and the observed ones,
  pixels (the reprojection error); ``residual_iod``: the same divided by the observed
  outer-eye-corner distance, so that it does not depend on the face's size in the image;
* ``rms``: eq (10) between the fitted landmark vertices and the lifted sketch, rig units.

Frames without a face have empty residuals.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from torchface.export.csv import named_os_error

__all__ = ["ConfidenceCSVWriter", "ScoreRecorder"]

HEADER = "frame,face_found,score,residual_px,residual_iod,rms"


def _f(x, digits: int) -> str:
    return "" if x is None or not np.isfinite(x) else f"{x:.{digits}f}"


class ScoreRecorder:
    """Wraps a landmark tracker (``process(image) -> face | None``) and keeps each call's
    ``face.score`` (0 without a face), in call order: ``scores[k]`` is the ``k``-th frame the
    tracker saw."""

    def __init__(self, tracker) -> None:
        self.tracker = tracker
        self.scores: list[float] = []

    def process(self, image):
        face = self.tracker.process(image)
        self.scores.append(0.0 if face is None else float(face.score))
        return face

    __call__ = process

    def __getattr__(self, name):  # max_faces and the like of the wrapped tracker
        return getattr(self.tracker, name)


class ConfidenceCSVWriter:
    """Appends ``confidence.csv`` rows chunk by chunk.

    Args:
        path: the file; resume: append to an existing file (else start it afresh).
        eye_corners: the scheme's outer eye corners (indices into ``chunk.landmarks``).
    """

    def __init__(self, path, eye_corners, *, resume: bool = False) -> None:
        self.path = path = Path(path)
        fresh = not (resume and path.exists())
        self.file = open(path, "w" if fresh else "a", newline="")
        if fresh:
            self.file.write(HEADER + "\n")
        self.eye_corners = tuple(eye_corners)

    def write(self, chunk, scores=None) -> None:
        """Rows of a :class:`~torchface.video.tracking.tracker.TrackChunk`; ``scores``: ``frame ->
        score`` (a mapping or a callable), or ``None``."""
        a, b = self.eye_corners
        lm = chunk.landmarks.double()
        iod = (lm[:, a, :2] - lm[:, b, :2]).norm(dim=-1).numpy()
        res = chunk.residual_px.double().numpy()
        rms = chunk.rms.double().numpy()
        found = chunk.face_found.numpy()
        try:
            self._write_rows(chunk, scores, iod, res, rms, found)
        except OSError as exc:
            raise named_os_error(self.path, exc) from None

    def _write_rows(self, chunk, scores, iod, res, rms, found) -> None:
        for k, frame in enumerate(chunk.frames.tolist()):
            s = None
            if scores is not None:
                s = scores(frame) if callable(scores) else scores.get(frame)
            ok = bool(found[k])
            r = res[k] if ok else None
            ri = res[k] / iod[k] if ok and iod[k] > 0 else None
            self.file.write(f"{frame},{int(ok)},{_f(s, 4)},{_f(r, 3)},{_f(ri, 5)},"
                            f"{_f(rms[k] if ok else None, 5)}\n")
        self.file.flush()

    def close(self) -> None:
        try:
            self.file.close()
        except OSError as exc:
            raise named_os_error(self.path, exc) from None
