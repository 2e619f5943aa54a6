"""Checks shared by the commands: numbers and sizes at the door (argparse types), the rig
memory cap flag. The output folder's lock, hashes and manifest are :mod:`torchface.jobs.outputs`.

Nothing here imports more than the standard library (the parser is built on every call of
``torchface``, even ``--help``).
"""

from __future__ import annotations

import argparse
import math


# --------------------------------------------------------------------------------------------
# numbers
# --------------------------------------------------------------------------------------------
class number:  # noqa: N801 - used like a type in ``add_argument(type=number(...))``
    """An argparse ``type=`` that accepts finite numbers in a range, with a reason to quote.

    Args:
        kind: ``float`` or ``int``.
        min, max: bounds (``None``: none); ``min_open``/``max_open`` exclude the bound.
        why: a few words on where the bound comes from, put into the error.

    ``nan``, ``inf`` and numbers past ``max`` are refused as ``argument --x: ...``; the
    attributes stay readable, so tests can enumerate what each option allows.
    """

    def __init__(self, kind=float, *, min=None, max=None, min_open=False, max_open=False,
                 why: str = ""):
        self.kind, self.min, self.max = kind, min, max
        self.min_open, self.max_open, self.why = min_open, max_open, why
        self.__name__ = "an integer" if kind is int else "a number"

    def _range(self) -> str:
        lo = None if self.min is None else f"{'>' if self.min_open else '>='} {self.min:g}"
        hi = None if self.max is None else f"{'<' if self.max_open else '<='} {self.max:g}"
        text = " and ".join(p for p in (lo, hi) if p)
        return text + (f" ({self.why})" if self.why and text else "")

    def __call__(self, text):
        s = str(text).strip()
        try:
            if self.kind is int:
                value = int(s)
            else:
                value = float(s)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"expected {self.__name__}, got {text!r}") from None
        if self.kind is float and not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
        low = self.min is not None and (value < self.min or (self.min_open and value == self.min))
        high = self.max is not None and (value > self.max or (self.max_open and value == self.max))
        bad = low or high
        if bad:
            raise argparse.ArgumentTypeError(f"must be {self._range()}, got {text}")
        return value

    def __repr__(self) -> str:
        return f"number({self.kind.__name__}, {self._range() or 'any finite'})"


class number_or(number):  # noqa: N801 - a type like ``number``
    """:class:`number`, or one of a few words (``number_or("auto", float, min=0)``)."""

    def __init__(self, *words: str, kind=float, **bounds):
        super().__init__(kind, **bounds)
        self.words = tuple(w.lower() for w in words)
        self.__name__ = f"{self.__name__} or {' / '.join(self.words)}"

    def __call__(self, text):
        word = str(text).strip().lower()
        return word if word in self.words else super().__call__(text)


def image_size(text: str) -> tuple[int, int]:
    """``"640x480"`` (or ``640,480``) -> ``(640, 480)``: an argparse ``type=``."""
    s = str(text).lower().replace(",", "x").replace("*", "x")
    parts = s.split("x")
    try:
        w, h = (int(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected WIDTHxHEIGHT in pixels (e.g. 640x480), got {text!r}") from None
    if not (0 < w <= 65536 and 0 < h <= 65536):
        raise argparse.ArgumentTypeError(
            f"width and height must be 1..65536 pixels, got {text!r}")
    return w, h


def add_max_rig_mb(parser) -> None:
    """``--max-rig-mb``: raise (or lower) the memory a rig may declare before it is read."""
    parser.add_argument("--max-rig-mb", type=number(float, min=0, min_open=True, max=1e7,
                                                    why="megabytes"),
                        default=None, metavar="MB",
                        help="the most memory a rig's arrays may declare before it is read "
                             "(default 1024, or $TORCHFACE_MAX_RIG_MB)")
