"""The options of a tracking run, in one place.

:class:`TrackOptions` is what :func:`~torchface.video.tracking.tracker.track`,
:class:`~torchface.video.tracking.tracker.SequenceTracker`, ``torchface track`` (its flags are
made from the fields here), ``torchface batch`` and ``run.json`` share. Each field documents
itself once, in its ``help``; ranges and choices are checked on construction.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["TrackOptions", "parse_span"]


def _opt(default, help: str, *, flag: str, range=None, choices=None, metavar=None,
         store_false: bool = False, on_off: bool = False, decides: bool = True,
         min_open: bool = False):
    """A field with what its check and its ``torchface track`` flag need (``range``:
    ``(min, max, why)``, ``None`` for no bound; ``min_open``: the minimum itself excluded)."""
    meta = {"help": help, "flag": flag, "range": range, "choices": choices,
            "metavar": metavar, "store_false": store_false, "on_off": on_off,
            "decides": decides, "min_open": min_open}
    return field(default=default, metadata=meta)


def parse_span(text) -> tuple[int, int]:
    """``"A:B"`` or ``(A, B)`` -> ``(A, B)`` with ``0 <= A < B`` (frames ``A <= i < B``).

    Raises:
        ValueError: not two frame numbers, or not ``0 <= A < B``.
    """
    try:
        a, b = (int(v) for v in (text.split(":") if isinstance(text, str) else text))
    except (TypeError, ValueError):
        raise ValueError(f"neutral_frames must be A:B (two frame numbers), got {text!r}") from None
    if not 0 <= a < b:
        raise ValueError(f"neutral_frames must be A:B with 0 <= A < B, got {a}:{b}")
    return a, b


_PENALTY = (0.0, 1e6, "far past the point where every weight is 0")


@dataclass(frozen=True)
class TrackOptions:
    """How a sequence is tracked. Every field has a default; give only what you change.

    ``TrackOptions(smooth=2)``, ``options.replace(fit="blocks")``; ``track(src, rig,
    smooth=2)`` is the same as ``track(src, rig, TrackOptions(smooth=2))``. The fields and
    their meaning are listed by ``TrackOptions.describe()`` (and ``torchface track --help``).

    Raises:
        ValueError: a value out of its range or not one of its choices (one line naming it).
    """

    smooth: float = _opt(1.0, "temporal smoothing time scale in frames, 0 = off",
                         flag="--smooth", range=(0, 1000, "frames; the window grows with it"))
    neutral_frame: int | None = _opt(None, "frame K shows the neutral face (default: "
                                     "estimated)", flag="--neutral-frame", range=(0, None, ""),
                                     metavar="K")
    neutral_frames: tuple | None = _opt(None, "frames A..B-1 show the neutral face",
                                        flag="--neutral-frames", metavar="A:B")
    calibration_frames: int = _opt(300, "leading frames the neutral (and focal) is estimated "
                                   "from", flag="--calibration-frames",
                                   range=(1, 100_000, "frames held in memory"), metavar="N")
    solver: str = _opt("exact", "the 3D fit of --fit alternate", flag="--solver",
                       choices=("exact", "lbfgs"))
    lam: float | None = _opt(None, "lambda of eq (9) (default: the landmark count's)",
                             flag="--lam", range=_PENALTY)
    gamma: float = _opt(0.0, "gamma of eq (9)", flag="--gamma", range=_PENALTY)
    focal: float | None = _opt(None, "focal length in pixels (default: the landmark file's "
                               "intrinsics, else estimated)", flag="--focal",
                               range=(0, 1e7, "pixels"), min_open=True)
    fov: float | None = _opt(None, "horizontal field of view in degrees, instead of --focal",
                             flag="--fov", range=(1, 179, "degrees"), metavar="DEG")
    estimate_focal: bool = _opt(True, "with no --focal/--fov, assume max(W, H) instead of "
                                "estimating", flag="--no-focal-estimate", store_false=True)
    scheme: str | None = _opt(None, "landmark scheme to fit (default: the source's; images: "
                              "the network's where the rig has a correspondence, else ibug68)",
                              flag="--scheme",
                              choices=("ibug68", "mediapipe468", "mediapipe478"))
    fit: str = _opt("joint", "joint: pose and weights in one Gauss-Newton step; blocks: the "
                    "weights' box-QP and the pose in turn; alternate: PnP and a 3-D fit in "
                    "turn", flag="--fit", choices=("joint", "blocks", "alternate"))
    iterations: int = _opt(3, "pose/expression alternations per frame (--fit alternate)",
                           flag="--iterations", range=(1, 100, ""))
    refit: bool = _opt(True, "plain eq (9): keep the L1 penalty's shrinkage (no refit of the "
                       "support without it)", flag="--no-refit", store_false=True)
    basis: str = _opt("gain", "MediaPipe schemes: each shape scaled by how far the network "
                      "reports it moving on a render of the rig (gain), the motion it reports "
                      "point by point (detector), or the rig's deltas (rig)", flag="--basis",
                      choices=("gain", "detector", "rig"))
    neutral_model: str = _opt("free", "the person's neutral: each landmark free, or within "
                              "the rig's identity modes (rigs that have them)",
                              flag="--neutral-model", choices=("free", "identity"))
    readout: object = _opt("auto", "the learned read-out of what landmarks cannot see: auto "
                           "(the shipped one where it applies), off, or a read-out file "
                           "(or a Readout)", flag="--readout", metavar="auto|off|FILE")
    readout_shapes: str | None = _opt(None, "the shapes the read-out gives, comma-separated "
                                      "names or prefixes (default: the file's)",
                                      flag="--readout-shapes", metavar="PREFIXES")
    readout_pose: bool = _opt(True, "take the read-out's dependence on the head's pitch and "
                              "yaw out, fitted per clip on its calibration frames",
                              flag="--readout-pose", on_off=True)
    rotation: str = _opt("fused", "head rotation: the fit's averaged with the one the "
                         "network's 3D points give (MediaPipe networks), or the fit's alone",
                         flag="--rotation", choices=("fused", "fit"))
    chunk_size: int = _opt(256, "frames per solver batch (memory, not results)",
                           flag="--chunk", range=(1, 65536, "frames held in memory per batch"),
                           decides=False)

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value, meta = getattr(self, f.name), f.metadata
            if value is None or f.name in ("readout", "neutral_frames"):
                continue
            if meta["choices"] and value not in meta["choices"]:
                raise ValueError(f"{f.name} must be one of {meta['choices']}, got {value!r}")
            if meta["range"]:
                self._check_range(f.name, value, str(f.type).startswith("int"), meta)
        if self.neutral_frames is not None:
            object.__setattr__(self, "neutral_frames", parse_span(self.neutral_frames))
        if self.focal is not None and self.fov is not None:
            raise ValueError("give focal or fov, not both")
        if isinstance(self.readout, Path):
            object.__setattr__(self, "readout", str(self.readout))

    @staticmethod
    def _check_range(name, value, integer: bool, meta) -> None:
        lo, hi, why = meta["range"]
        if isinstance(value, bool) or not isinstance(value, (int, float)) or \
                not math.isfinite(value) or (integer and int(value) != value):
            kind = "an integer" if integer else "a finite number"
            raise ValueError(f"{name} must be {kind}, got {value!r}")
        low = lo is not None and (value <= lo if meta["min_open"] else value < lo)
        if low or (hi is not None and value > hi):
            span = f"{'>' if meta['min_open'] else '>='} {lo:g}" + (
                f" and <= {hi:g}" if hi is not None else "")
            raise ValueError(f"{name} must be {span}" + (f" ({why})" if why else "")
                             + f", got {value!r}")

    def replace(self, **changes) -> TrackOptions:
        """A copy with ``changes`` (field names; an unknown name is a ``TypeError``)."""
        return dataclasses.replace(self, **changes)

    @classmethod
    def of(cls, options: TrackOptions | None = None, **overrides) -> TrackOptions:
        """``options`` (default ``TrackOptions()``) with ``overrides``.

        Raises:
            TypeError: an override that is not a field (names the valid ones).
        """
        base = cls() if options is None else options
        unknown = sorted(set(overrides) - {f.name for f in dataclasses.fields(cls)})
        if unknown:
            raise TypeError(f"unknown tracking option(s) {unknown}; TrackOptions has "
                            f"{[f.name for f in dataclasses.fields(cls)]}")
        return base.replace(**overrides) if overrides else base

    def to_json(self) -> dict:
        """The fields that decide the numbers, as JSON values (``run.json``, ``--resume``'s
        check); a :class:`~torchface.video.fitting.readout.Readout` object as ``"object"``."""
        out = {}
        for f in dataclasses.fields(self):
            if not f.metadata["decides"]:
                continue
            v = getattr(self, f.name)
            if isinstance(v, tuple):
                v = list(v)
            elif v is not None and not isinstance(v, (bool, int, float, str)):
                v = "object"
            out[f.name] = v
        return out

    @classmethod
    def describe(cls) -> str:
        """One line per field: name, default, meaning."""
        return "\n".join(f"{f.name} = {f.default!r}: {f.metadata['help']}"
                         for f in dataclasses.fields(cls))
