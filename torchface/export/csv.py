"""Per-frame weights as CSV: our ``weights.csv`` and a Live Link Face style CSV.

``weights.csv``: one row per frame, columns ``frame,time_s,face_found,rx,ry,rz,tx,ty,tz`` and
then one column per rig shape in rig order (pose: axis-angle radians and rig units, the
convention of :mod:`torchface.geometry.camera`). :class:`WeightsCSVWriter` appends rows as
frames finish and flushes after every chunk, so a run stopped part-way keeps every finished
frame; opened with ``resume=True`` it checks the header, drops a torn last line and reports
the next frame to compute, so a resumed run neither duplicates nor skips a frame.

Live Link Face CSV (Epic's iPhone app's take format: ``Timecode,BlendShapeCount`` then the 52
ARKit curves, ``HeadYaw,HeadPitch,HeadRoll`` and six eye angles): written when the rig's names
are ARKit names in ICT/ARKit spelling (``eyeBlink_L`` or ``eyeBlinkLeft``). ``_L``/``Left``
is the subject's left in both. ICT's split ``browInnerUp_L/_R`` and ``cheekPuff_L/_R`` are
averaged into ARKit's single curves; ARKit curves the rig lacks (``tongueOut``) are 0.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from torchface.names import ARKIT_SHAPES

__all__ = [
    "POSE_COLUMNS",
    "WeightsCSVWriter",
    "read_weights_csv",
    "iter_weights_csv",
    "ARKIT_NAMES",
    "arkit_mapping",
    "write_live_link_csv",
]

POSE_COLUMNS = ("rx", "ry", "rz", "tx", "ty", "tz")
_LEAD = ("frame", "time_s", "face_found", *POSE_COLUMNS)

#: The 52 ARKit blendshapes in Live Link Face's column order (Apple's order, capitalised).
ARKIT_NAMES = tuple(n[0].upper() + n[1:] for n in ARKIT_SHAPES)
_LIVE_LINK_EXTRA = ("HeadYaw", "HeadPitch", "HeadRoll", "LeftEyeYaw", "LeftEyePitch",
                    "LeftEyeRoll", "RightEyeYaw", "RightEyePitch", "RightEyeRoll")


def _fmt(x: float) -> str:
    # six significant digits, and round-off dust (2.93e-33) written as 0
    if abs(x) < 5e-7:
        return "0"
    return f"{x:.6g}"


def named_os_error(path, exc: OSError) -> OSError:
    """``exc`` with ``path`` as its file where it has none (a write to an open file that
    fails, e.g. on a full disk, says only ``No space left on device``)."""
    if exc.filename is not None or exc.errno is None:
        return exc
    return type(exc)(exc.errno, exc.strerror or str(exc), str(path))


class WeightsCSVWriter:
    """Append per-frame rows to ``weights.csv``, flushed after each chunk.

    Args:
        path: the CSV file.
        names: the rig's shape names (columns after the pose, in rig order).
        resume: continue an existing file (its header must match); otherwise the file is
            created (or overwritten).
        stop_at: with ``resume``, drop the rows from this frame on (a file written beside
            another that stopped earlier).

    Attributes:
        next_frame: the first frame index not yet in the file (0 for a new file).

    Raises:
        ValueError: ``resume`` on a file whose header is not this rig's.

    Example:
        >>> with WeightsCSVWriter("weights.csv", rig.names) as out:   # doctest: +SKIP
        ...     out.write(frames, times, found, pose, weights)
    """

    def __init__(self, path, names: Sequence[str], *, resume: bool = False,
                 stop_at: int | None = None) -> None:
        self.path = Path(path)
        self.names = [str(n) for n in names]
        self.header = ",".join([*_LEAD, *self.names])
        self.next_frame = 0
        if resume and self.path.exists() and self.path.stat().st_size > 0:
            self._prepare_resume(stop_at)
            self._file = open(self.path, "a", newline="")
        else:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = open(self.path, "w", newline="")
            self._file.write(self.header + "\n")
            self._file.flush()

    def _prepare_resume(self, stop_at: int | None = None) -> None:
        # line by line: a long track's CSV is not read into memory
        ncol = len(self.header.split(","))
        keep, expect, line_no = 0, 0, 0
        with open(self.path, "rb") as f:
            first = f.readline()
            if first.decode("utf-8", errors="replace").strip() != self.header:
                raise ValueError(
                    f"{self.path}: cannot resume: its columns are not this rig's "
                    f"({len(first.split(b','))} columns, expected {ncol})"
                )
            keep = len(first) if first.endswith(b"\n") else 0
            torn = not first.endswith(b"\n")
            line_no = 1
            for raw in f:
                line_no += 1
                if not raw.endswith(b"\n"):
                    torn = True  # a run killed mid-write leaves a torn last line
                    break
                fields = raw.rstrip(b"\r\n").split(b",")
                if len(fields) != ncol:
                    if f.read(1):
                        raise ValueError(
                            f"{self.path}, line {line_no}: {len(fields)} values, expected {ncol} "
                            "(the file was edited or damaged); run again without --resume")
                    torn = True
                    break
                try:
                    frame = int(fields[0])
                except ValueError:
                    raise ValueError(
                        f"{self.path}, line {line_no}: frame {fields[0][:20]!r} is not a frame "
                        "number (the file was edited or damaged); run again without "
                        "--resume") from None
                if stop_at is not None and frame >= stop_at:
                    torn = True  # rows past the other file's: cut here
                    break
                if frame != expect:
                    raise ValueError(
                        f"{self.path}, line {line_no}: frame {frame} where frame {expect} "
                        "belongs (rows missing, repeated or out of order: the file was edited); "
                        "run again without --resume")
                expect += 1
                keep += len(raw)
        if torn:
            with open(self.path, "r+b") as f:
                f.truncate(keep)
            if keep == 0:
                with open(self.path, "w", newline="") as f:
                    f.write(self.header + "\n")
        self.next_frame = expect

    def write(self, frames, times, face_found, pose, weights) -> None:
        """Append rows and flush.

        Args:
            frames: ``(B,)`` frame indices (must continue the file: ``frames[0] ==
                next_frame``, consecutive).
            times: ``(B,)`` seconds; face_found: ``(B,)`` bool; pose: ``(B, 6)``;
            weights: ``(B, N)``. Arrays or tensors.

        Raises:
            ValueError: a gap or a duplicate against the rows already written, wrong widths.
        """
        frames = np.asarray(frames, dtype=np.int64).reshape(-1)
        if frames.size == 0:
            return
        if frames[0] != self.next_frame or np.any(np.diff(frames) != 1):
            raise ValueError(
                f"{self.path}: rows must continue at frame {self.next_frame} without gaps, "
                f"got frames {frames[0]}..{frames[-1]}"
            )
        times = np.asarray(times, dtype=np.float64).reshape(-1)
        found = np.asarray(face_found).reshape(-1).astype(bool)
        pose = np.asarray(pose, dtype=np.float64).reshape(len(frames), 6)
        weights = np.asarray(weights, dtype=np.float64)
        if weights.shape != (len(frames), len(self.names)):
            raise ValueError(f"weights must be ({len(frames)}, {len(self.names)}), "
                             f"got {weights.shape}")
        lines = []
        for i in range(len(frames)):
            vals = [str(int(frames[i])), f"{times[i]:.6f}", "1" if found[i] else "0"]
            vals += [_fmt(v) for v in pose[i]]
            vals += [_fmt(v) for v in weights[i]]
            lines.append(",".join(vals))
        try:
            self._file.write("\n".join(lines) + "\n")
            self._file.flush()
            os.fsync(self._file.fileno())
        except OSError as exc:
            raise named_os_error(self.path, exc) from None
        self.next_frame = int(frames[-1]) + 1

    def close(self) -> None:
        if not self._file.closed:
            try:
                self._file.close()
            except OSError as exc:
                raise named_os_error(self.path, exc) from None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _header(f, path) -> list[str]:
    """The column names of an open ``weights.csv`` (its first line), checked."""
    header = f.readline().strip().split(",")
    if tuple(header[: len(_LEAD)]) != _LEAD:
        raise ValueError(f"{path}: not a torchface weights.csv (columns {header[:4]}...)")
    return header


def _rows(data: np.ndarray, names: list) -> dict:
    """The one dict form of ``weights.csv`` rows ``data (T, 9 + N)``."""
    return {
        "frame": data[:, 0].astype(np.int64),
        "time_s": data[:, 1],
        "face_found": data[:, 2] > 0.5,
        "pose": data[:, 3:9],
        "weights": data[:, 9:],
        "names": names,
    }


def read_weights_csv(path) -> dict:
    """Read a ``weights.csv`` back.

    Returns:
        dict with ``frame (T,) int``, ``time_s (T,)``, ``face_found (T,) bool``,
        ``pose (T, 6)``, ``weights (T, N)`` (float64 arrays) and ``names`` (list).

    Raises:
        ValueError: a file without our leading columns.
    """
    path = Path(path)
    with open(path) as f:
        header = _header(f, path)
    data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    if data.size == 0:
        data = np.zeros((0, len(header)))
    return _rows(data, header[len(_LEAD):])


def iter_weights_csv(path, rows: int = 4096):
    """Read a ``weights.csv`` back in blocks of ``rows`` frames (memory independent of its
    length).

    Yields:
        dicts as :func:`read_weights_csv` returns, for consecutive blocks of rows.

    Raises:
        ValueError: a file without our leading columns, a row of another width or with a value
            that is not a number (naming the line).
    """
    path = Path(path)
    with open(path) as f:
        header = _header(f, path)
        names = header[len(_LEAD):]
        ncol = len(header)
        line_no = 1
        while True:
            lines = []
            for line in f:
                line_no += 1
                if line.strip():
                    lines.append((line_no, line))
                if len(lines) == rows:
                    break
            if not lines:
                return
            data = np.empty((len(lines), ncol))
            for j, (no, line) in enumerate(lines):
                vals = line.rstrip("\r\n").split(",")
                if len(vals) != ncol:
                    raise ValueError(f"{path}, line {no}: {len(vals)} values, expected {ncol}")
                try:
                    data[j] = [float(v) for v in vals]
                except ValueError:
                    raise ValueError(f"{path}, line {no}: a value that is not a number") from None
            yield _rows(data, names)


def _canonical(name: str) -> str:
    """``eyeBlink_L`` / ``eyeBlinkLeft`` / ``EyeBlinkLeft`` -> ``EyeBlinkLeft``."""
    n = name.strip()
    for suf, full in (("_L", "Left"), ("_R", "Right"), (".L", "Left"), (".R", "Right")):
        if n.endswith(suf):
            n = n[: -len(suf)] + full
            break
    return n[:1].upper() + n[1:]


def arkit_mapping(names: Sequence[str]) -> dict[str, list[int]] | None:
    """Which rig shapes make each ARKit curve, or ``None`` when the names are not ARKit's.

    The names count as ARKit names when at least 80 % of them map to an ARKit curve (ICT's
    53 all do). ``browInnerUp_L/_R`` and ``cheekPuff_L/_R`` map to ``BrowInnerUp`` and
    ``CheekPuff`` (averaged by :func:`write_live_link_csv`).

    Returns:
        ARKit name -> rig shape indices (only curves the rig has).
    """
    known = {n: n for n in ARKIT_NAMES}
    merged = {"BrowInnerUpLeft": "BrowInnerUp", "BrowInnerUpRight": "BrowInnerUp",
              "CheekPuffLeft": "CheekPuff", "CheekPuffRight": "CheekPuff"}
    out: dict[str, list[int]] = {}
    hits = 0
    for i, name in enumerate(names):
        c = _canonical(name)
        c = merged.get(c, c)
        if c in known:
            out.setdefault(c, []).append(i)
            hits += 1
    if not names or hits < 0.8 * len(names):
        return None
    return out


def _timecode(t: float, fps: float) -> str:
    """``HH:MM:SS:FF.mmm`` as Live Link Face writes it (frames with a sub-frame fraction)."""
    total = max(0.0, float(t))
    h, rem = divmod(total, 3600)
    m, s = divmod(rem, 60)
    whole = math.floor(s)
    frames = (s - whole) * fps
    return f"{int(h):02d}:{int(m):02d}:{whole:02d}:{int(frames):02d}.{int((frames % 1) * 1000):03d}"


def head_yaw_pitch_roll(pose) -> np.ndarray:
    """``(T, 6)`` poses -> ``(T, 3)`` yaw (about y), pitch (about x), roll (about z), radians.

    With ``R = Ry(yaw) Rx(pitch) Rz(roll)``: right-handed angles about the rig's axes (``x``
    right, ``y`` up, ``z`` towards the camera), so a face turning to its own left has positive
    yaw and a face tilting down positive pitch.
    """
    import torch

    from torchface.geometry.camera import axis_angle_to_matrix

    R = axis_angle_to_matrix(torch.as_tensor(np.asarray(pose)[:, :3], dtype=torch.float64))
    R = R.numpy()
    pitch = np.arcsin(np.clip(-R[:, 1, 2], -1, 1))
    yaw = np.arctan2(R[:, 0, 2], R[:, 2, 2])
    roll = np.arctan2(R[:, 1, 0], R[:, 1, 1])
    return np.stack([yaw, pitch, roll], -1)


def _facs_to_arkit(weights: np.ndarray, names: Sequence[str]):
    """``(weights (T, 52), ARKit names)`` for a rig whose names are FACS units (or other
    names :mod:`torchface.names` knows), or ``None`` when fewer than 10 ARKit curves would get
    a shape."""
    import torch

    from torchface.names import ARKIT_SHAPES, name_map

    M = name_map(list(names), "arkit", dtype=torch.float64).numpy()
    if int((M.sum(1) > 0).sum()) < 10:
        return None
    return weights @ M.T, list(ARKIT_SHAPES)


def has_live_link(names: Sequence[str]) -> bool:
    """Whether :func:`write_live_link_csv` writes anything for a rig with these shape names
    (ARKit names, or FACS units that :mod:`torchface.names` maps onto ARKit curves)."""
    return (arkit_mapping(names) is not None
            or _facs_to_arkit(np.zeros((1, len(names))), names) is not None)


def write_live_link_csv(path, names: Sequence[str], times, weights, pose, fps: float, *,
                        append: bool = False) -> bool:
    """Write a Live Link Face style CSV (one row per frame).

    Args:
        path: output file.
        names: the rig's shape names.
        times: ``(T,)`` seconds; weights: ``(T, N)``; pose: ``(T, 6)``; fps: frame rate.
        append: add the rows to an existing file (no header): a long track is written block
            by block.

    Rigs with FACS Action-Unit names (the built-in rig) are mapped to ARKit curves by
    :func:`torchface.names.name_map` (each ARKit curve the mean of its units). The eye
    yaw/pitch columns come from the rig's eye-look shapes
    (:func:`torchface.export.gaze.eye_angles`: radians, yaw towards the subject's left,
    pitch down, as the head's); eye roll is 0.

    Returns:
        ``True`` when written, ``False`` (nothing written) when the names are neither ARKit nor
        FACS names.
    """
    mapping = arkit_mapping(names)
    weights = np.asarray(weights, dtype=np.float64)
    if mapping is None:
        # FACS-named rigs (the built-in one): their Action Units through torchface.names
        converted = _facs_to_arkit(weights, names)
        if converted is None:
            return False
        weights, names = converted
        mapping = arkit_mapping(names)
        if mapping is None:
            return False
    times = np.asarray(times, dtype=np.float64).reshape(-1)
    T = weights.shape[0]
    curves = np.zeros((T, len(ARKIT_NAMES)))
    for j, a in enumerate(ARKIT_NAMES):
        if a in mapping:
            curves[:, j] = weights[:, mapping[a]].mean(1)
    head = head_yaw_pitch_roll(pose) if T else np.zeros((0, 3))
    eyes = np.zeros((T, 6))
    from torchface.export.gaze import eye_angles

    angles = eye_angles(weights, names) if T else None
    if angles is not None:
        # Live Link's order: left eye yaw, pitch, roll, then the right eye (roll stays 0)
        eyes[:, [0, 1]] = angles[:, 1]
        eyes[:, [3, 4]] = angles[:, 0]
    extra = np.concatenate([head, eyes], 1)
    cols = ["Timecode", "BlendShapeCount", *ARKIT_NAMES, *_LIVE_LINK_EXTRA]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a" if append else "w", newline="") as f:
        if not append:
            f.write(",".join(cols) + "\n")
        for i in range(T):
            vals = [_timecode(times[i], fps), str(len(ARKIT_NAMES) + len(_LIVE_LINK_EXTRA))]
            vals += [_fmt(v) for v in curves[i]] + [_fmt(v) for v in extra[i]]
            f.write(",".join(vals) + "\n")
    return True
