"""Landmark files read frame by frame, for tracks too long to hold in memory.

:func:`open_landmark_stream` reads the same two formats as
:func:`torchface.video.read_landmarks` (our ``.npz`` and OpenFace 2.0 ``.csv``), but only
checks the file up front and then yields one frame at a time: memory does not grow with the
number of frames. The whole file is checked before the first frame is handed out, so a bad
file fails before any work is done:

* every frame whose landmarks are not all finite counts as a frame without a face (as in
  :func:`read_landmarks`);
* a frame whose points all sit within one pixel of each other is not a face: it is treated as
  a frame without a face and counted in :attr:`LandmarkStream.degenerate`;
* a coordinate more than ``100 * max(W, H)`` pixels from the image is refused (ValueError
  naming the frame and the point): no detector produces it, a unit or parsing error does.

The ``.npz`` landmark member is read straight from the zip stream (its declared shape is
checked against the member's size first); an OpenFace CSV is parsed row by row. OpenFace does
not record the frame size: give it (``image_size=``, ``--image-size WxH`` on the command line),
or add ``image_width`` and ``image_height`` columns to the file.
"""

from __future__ import annotations

import csv
import zipfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from torchface.video.landmarks.files import csv_layout, fps_from_times, missing_keys
from torchface.video.landmarks.schemes import SCHEMES

__all__ = ["LandmarkStream", "open_landmark_stream"]

#: frames per block read from a ``.npz`` member
_BLOCK = 1024
#: a coordinate farther than this many image sizes from the image is an error, not a face
FAR_FACTOR = 100.0
#: points spread less than this (pixels) are one point, not a face
DEGENERATE_PX = 1.0
#: small per-frame members (valid, times, scores) larger than this are refused
_SMALL_MEMBER_BYTES = 64 << 20


class LandmarkStream:
    """A landmark file opened for frame-by-frame reading (see the module docstring).

    Attributes:
        path: the file.
        scheme: ``"ibug68"`` or ``"mediapipe468"`` (after :meth:`as_scheme`, the scheme the
            frames are converted to).
        fps: frames per second; image_size: ``(W, H)`` pixels; length: number of frames.
        valid: ``(T,)`` bool, a usable face in the frame.
        degenerate: frames whose points all coincide (counted as frames without a face).
    """

    def __init__(self, path: Path, kind: str, scheme: str, fps: float, image_size, length: int,
                 valid: np.ndarray, degenerate: int, dim: int, extra: dict):
        self.path, self._kind, self.native = path, kind, scheme
        self.scheme = scheme
        self.fps, self.image_size, self.length = float(fps), tuple(image_size), int(length)
        self.valid, self.degenerate, self.dim = valid, int(degenerate), int(dim)
        self._extra = extra

    def __len__(self) -> int:
        return self.length

    def as_scheme(self, scheme: str | None) -> LandmarkStream:
        """Frames converted to ``scheme`` (only ``mediapipe468`` -> ``ibug68`` exists).

        Raises:
            ValueError: any other conversion.
        """
        if scheme is None or scheme == self.scheme:
            return self
        if scheme == "ibug68" and self.native == "mediapipe468":
            import copy

            other = copy.copy(self)
            other.scheme = "ibug68"
            return other
        raise ValueError(f"{self.path}: cannot use {self.native} landmarks as {scheme}")

    def _raw_blocks(self, start: int = 0) -> Iterator[tuple[int, np.ndarray]]:
        if self._kind == "npz":
            yield from _npz_blocks(self.path, self._extra, start)
        else:
            yield from _csv_blocks(self.path, self._extra, start)

    def iter_points(self, start: int = 0, fps: float | None = None) -> Iterator[tuple]:
        """``(index, time_s, points (K, D) float32 | None)`` from frame ``start`` on; ``None``
        for a frame without a usable face. Times are ``index / fps``."""
        fps = float(fps or self.fps)
        convert = None
        if self.scheme != self.native:
            from torchface.video.landmarks.schemes import mediapipe_to_ibug68

            convert = mediapipe_to_ibug68
        for first, block in self._raw_blocks(start):
            if convert is not None:
                block = np.asarray(convert(block), dtype=np.float32)
            for j in range(block.shape[0]):
                i = first + j
                yield i, i / fps, (block[j] if self.valid[i] else None)


def _check_block(path, first: int, block: np.ndarray, valid: np.ndarray, size) -> int:
    """Update ``valid`` for frames ``first..``; refuse far-off points; count degenerate ones."""
    n = block.shape[0]
    sl = slice(first, first + n)
    # a frame has a face when some point has a finite x, y (a NaN point is a missing point)
    seen = np.isfinite(block[..., :2]).all(-1)
    ok = valid[sl] & seen.any(-1)
    if ok.any():
        b = block[ok].astype(np.float64)
        far = FAR_FACTOR * max(size)
        xy = b[..., :2]
        bad = (xy < -far) | (xy > far + max(size))
        if bad.any():
            f, k, c = np.argwhere(bad)[0]
            frame = int(np.flatnonzero(ok)[f]) + first
            raise ValueError(
                f"landmark file {path}: frame {frame}, point {k}: {'xy'[c]} = "
                f"{xy[f, k, c]:.4g} px, more than {FAR_FACTOR:g} image sizes outside the "
                f"{size[0]}x{size[1]} image (wrong units or a damaged file)")
        spread = (np.nanmax(xy, 1) - np.nanmin(xy, 1)).max(-1)  # every frame has a point
        degen = spread < DEGENERATE_PX
        idx = np.flatnonzero(ok)
        ok[idx[degen]] = False
        count = int(degen.sum())
    else:
        count = 0
    valid[sl] = ok
    return count


# --------------------------------------------------------------------------------------------
# .npz
# --------------------------------------------------------------------------------------------
def _npz_header(zf: zipfile.ZipFile, path: Path, name: str):
    info = zf.getinfo(name)
    from torchface.io.npy import npy_header

    with zf.open(info) as f:
        shape, fortran, dtype = npy_header(f)
        offset = f.tell()
    if dtype.hasobject:
        raise ValueError(f"landmark file {path}: {name} holds Python objects (refused)")
    declared = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    if info.file_size != offset + declared:
        raise ValueError(
            f"landmark file {path}: {name} declares shape {tuple(shape)} ({declared} bytes) but "
            f"holds {info.file_size - offset} bytes (damaged)")
    return info, tuple(shape), bool(fortran), dtype, offset


def _small(zf, path, name):
    info, shape, fortran, dtype, _ = _npz_header(zf, path, name)
    if info.file_size > _SMALL_MEMBER_BYTES:
        raise ValueError(f"landmark file {path}: {name} is {info.file_size} bytes, more than "
                         f"the {_SMALL_MEMBER_BYTES >> 20} MB a per-frame array needs")
    with zf.open(info) as f:
        return np.lib.format.read_array(f, allow_pickle=False)


def _npz_blocks(path: Path, extra: dict, start: int) -> Iterator[tuple[int, np.ndarray]]:
    shape, dtype, offset = extra["shape"], extra["dtype"], extra["offset"]
    frame_bytes = int(np.prod(shape[1:])) * dtype.itemsize
    with zipfile.ZipFile(path) as zf, zf.open(extra["member"]) as f:
        # skip to `start` in small reads (zipfile's own forward seek reads 16 MB at a time)
        skip = offset + start * frame_bytes
        while skip > 0:
            skip -= len(f.read(min(skip, 1 << 20)) or b"\0" * skip)
        i = start
        while i < shape[0]:
            n = min(_BLOCK, shape[0] - i)
            raw = f.read(n * frame_bytes)
            if len(raw) != n * frame_bytes:
                raise ValueError(f"landmark file {path}: landmarks end at frame "
                                 f"{i + len(raw) // frame_bytes} of {shape[0]} (damaged)")
            block = np.frombuffer(raw, dtype=dtype).reshape(n, *shape[1:])
            yield i, block.astype(np.float32)
            i += n


def _open_npz(path: Path, fps, image_size) -> LandmarkStream:
    try:
        zf = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError) as exc:
        raise ValueError(f"cannot read landmark file {path}: {exc}") from None
    with zf:
        names = {n[:-4] if n.endswith(".npy") else n: n for n in zf.namelist()}
        missing_keys(path, names)
        try:
            info, shape, fortran, dtype, offset = _npz_header(zf, path, names["landmarks"])
            scheme = str(np.asarray(_small(zf, path, names["scheme"])).reshape(-1)[0])
            if fps is None and "fps" in names:
                fps = float(np.asarray(_small(zf, path, names["fps"])).reshape(-1)[0])
            if image_size is None and "image_size" in names:
                size = tuple(int(v) for v in
                             np.asarray(_small(zf, path, names["image_size"])).reshape(-1))
                image_size = None if size in ((0, 0), ()) else size
            valid = (np.asarray(_small(zf, path, names["valid"])).astype(bool).reshape(-1)
                     if "valid" in names else None)
        except (ValueError, IndexError, TypeError, zipfile.BadZipFile, EOFError) as exc:
            msg = str(exc)
            raise ValueError(msg if str(path) in msg
                             else f"landmark file {path}: unreadable ({msg})") from None
    if scheme not in SCHEMES:
        raise ValueError(f"landmark file {path}: unknown landmark scheme {scheme!r}; expected "
                         f"one of {sorted(SCHEMES)}")
    if len(shape) != 3 or shape[1] != SCHEMES[scheme] or shape[2] not in (2, 3):
        raise ValueError(f"landmark file {path}: {scheme} landmarks must be (T, "
                         f"{SCHEMES[scheme]}, 2|3), got {shape}")
    if dtype.kind not in "fiu":
        raise ValueError(f"landmark file {path}: landmarks must be numbers, got {dtype}")
    if fortran:
        raise ValueError(f"landmark file {path}: landmarks are stored in Fortran order; "
                         "write them with numpy's default (C) order")
    T = shape[0]
    if T == 0:
        raise ValueError(f"landmark file {path} has no frames")
    if valid is None:
        valid = np.ones(T, bool)
    elif valid.shape != (T,):
        raise ValueError(f"landmark file {path}: valid must be ({T},), got {valid.shape}")
    fps, image_size = _check_meta(path, fps, image_size)
    extra = {"member": info.filename, "shape": shape, "dtype": dtype, "offset": offset}
    degenerate = 0
    for first, block in _npz_blocks(path, extra, 0):
        if "valid" not in names:
            # no `valid` member: all-zero frames are frames without a face (as read_landmarks)
            valid[first:first + len(block)] &= np.nansum(np.abs(block[..., :2]),
                                                         axis=(1, 2)) > 0
        degenerate += _check_block(path, first, block, valid, image_size)
    return LandmarkStream(path, "npz", scheme, fps, image_size, T, valid, degenerate, shape[2],
                          extra)


def _check_meta(path, fps, image_size):
    if fps is None:
        fps = 30.0
    fps = float(fps)
    if not (np.isfinite(fps) and 0 < fps <= 10000):
        raise ValueError(f"landmark file {path}: fps must be in (0, 10000], got {fps}")
    if image_size is None:
        raise ValueError(f"landmark file {path} does not say the frame size (OpenFace CSVs "
                         "do not): give it with --image-size WIDTHxHEIGHT")
    size = tuple(int(v) for v in image_size)
    if len(size) != 2 or min(size) <= 0:
        raise ValueError(f"landmark file {path}: image_size must be (W, H) > 0, got {size}")
    return fps, size


# --------------------------------------------------------------------------------------------
# OpenFace CSV
# --------------------------------------------------------------------------------------------
def _csv_columns(path: Path):
    with open(path, newline="") as f:
        return csv_layout(path, csv.reader(f))


def _csv_rows(path: Path, ncol: int, start: int = 0):
    """``(frame index, line number, values float64 (C,))`` per data row."""
    with open(path, newline="") as f:
        reader = csv.reader(f)
        next(reader)
        i = 0
        for row in reader:
            if not row:
                continue
            if i >= start:
                line = reader.line_num
                if len(row) != ncol:
                    raise ValueError(f"landmark file {path}, line {line}: {len(row)} values, "
                                     f"the header has {ncol}")
                try:
                    vals = np.array([float(v) if v.strip() else np.nan for v in row])
                except ValueError as exc:
                    raise ValueError(f"landmark file {path}, line {line}: a non-numeric "
                                     f"value ({exc})") from None
                yield i, vals
            i += 1


def _csv_blocks(path: Path, extra: dict, start: int):
    ids, ncol = extra["ids"], extra["ncol"]
    block, first = [], start
    for i, vals in _csv_rows(path, ncol, start):
        if not block:
            first = i
        block.append(vals[ids])
        if len(block) == _BLOCK:
            yield first, np.asarray(block, np.float32)
            block = []
    if block:
        yield first, np.asarray(block, np.float32)


def _open_csv(path: Path, fps, image_size) -> LandmarkStream:
    header, col, scheme, ids = _csv_columns(path)
    ncol = len(header)
    extra = {"ids": ids, "ncol": ncol}
    succ = col.get("success")
    ts = col.get("timestamp")
    wcol = col.get("image_width", col.get("width"))
    hcol = col.get("image_height", col.get("height"))
    valid_list, stamps = [], []
    size_from_file = None
    for i, vals in _csv_rows(path, ncol):
        valid_list.append(vals[succ] > 0.5 if succ is not None else True)
        if ts is not None and i < 2000:
            stamps.append(vals[ts])
        if size_from_file is None and wcol is not None and hcol is not None:
            if np.isfinite(vals[wcol]) and np.isfinite(vals[hcol]):
                size_from_file = (int(vals[wcol]), int(vals[hcol]))
    if not valid_list:
        raise ValueError(f"landmark file {path} has no frames")
    if image_size is None:
        image_size = size_from_file
    if fps is None:
        fps = fps_from_times(stamps, default=None)
    fps, image_size = _check_meta(path, fps, image_size)
    valid = np.asarray(valid_list, bool)
    degenerate = 0
    for first, block in _csv_blocks(path, extra, 0):
        degenerate += _check_block(path, first, block, valid, image_size)
    return LandmarkStream(path, "csv", scheme, fps, image_size, len(valid), valid, degenerate,
                          ids.shape[1], extra)


def open_landmark_stream(path, *, fps: float | None = None, image_size=None) -> LandmarkStream:
    """Open a landmark file (``.npz`` or OpenFace ``.csv``) for frame-by-frame reading.

    Args:
        path: the file.
        fps: override the frame rate (default: the file's; for CSV ``1 / median`` of the first
            2,000 timestamp steps, else 30).
        image_size: ``(W, H)`` pixels; needed when the file does not carry it (OpenFace CSV
            without ``image_width``/``image_height`` columns), overrides it otherwise.

    Returns:
        :class:`LandmarkStream` (the whole file checked, nothing but the per-frame flags held).

    Raises:
        FileNotFoundError: no such file.
        ValueError: an unknown format, missing keys or columns, a wrong shape, an unknown
            scheme, no frame size, coordinates far outside the image (the message names the
            file, and the frame where one is at fault).
    """
    path = Path(path).expanduser()
    if not path.is_file():
        raise FileNotFoundError(f"no such landmark file: {path}")
    suffix = path.suffix.lower()
    if suffix == ".npz":
        return _open_npz(path, fps, image_size)
    if suffix == ".csv":
        return _open_csv(path, fps, image_size)
    raise ValueError(f"landmark file {path}: unknown format {suffix!r} (expected .npz or .csv)")
