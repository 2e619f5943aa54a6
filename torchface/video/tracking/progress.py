"""Progress of long steps: a tqdm bar on a terminal, plain periodic lines anywhere else.

tqdm disables itself when stderr is not a terminal (``disable=None``), which leaves logs, CI
and scripts without a word for minutes. :class:`Progress` keeps the bar on a terminal and
otherwise prints one line every ``interval`` seconds and one when the step ends::

    torchface: preview: 240/472 frames (51%), 38.2 frames/s, about 6 s left
    torchface: preview: 472 frames in 12.4 s (38.1 frames/s)

Example:
    >>> import io
    >>> out = io.StringIO()
    >>> with Progress(3, "demo", enabled=True, stream=out, interval=0) as p:
    ...     p.update(3)
    >>> "demo: 3 frames in" in out.getvalue()
    True
"""

from __future__ import annotations

import sys
import time

__all__ = ["Progress", "PROGRESS_INTERVAL_S"]

#: seconds between two plain progress lines
PROGRESS_INTERVAL_S = 5.0


class Progress:
    """Report the progress of a step of ``total`` items.

    Args:
        total: number of items (``None`` or 0 when unknown).
        desc: name of the step.
        unit: what an item is (plural adds an ``s``).
        enabled: ``False``: silent; ``None`` or ``True``: a bar when ``stream`` is a
            terminal, plain lines otherwise.
        stream: where lines go (default ``sys.stderr``).
        interval: seconds between plain lines.
        initial: items already done (``--resume``).
    """

    def __init__(self, total, desc: str, *, unit: str = "frame", enabled: bool | None = None,
                 stream=None, interval: float = PROGRESS_INTERVAL_S, initial: int = 0) -> None:
        self.total = int(total) if total else 0
        self.desc, self.unit = desc, unit
        self.stream = sys.stderr if stream is None else stream
        self.interval = float(interval)
        self.n = self.start_n = int(initial)
        self.t0 = self.last = time.perf_counter()
        self.bar = None
        self.lines = False
        if enabled is False:
            return
        tty = bool(getattr(self.stream, "isatty", lambda: False)())
        if tty:
            from tqdm.auto import tqdm

            self.bar = tqdm(total=self.total or None, initial=self.n, desc=desc, unit=unit,
                            leave=False, file=self.stream)
        else:
            self.lines = True

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _plural(self, n: int) -> str:
        return self.unit if n == 1 else self.unit + "s"

    def update(self, n: int = 1) -> None:
        """``n`` more items are done."""
        self.n += int(n)
        if self.bar is not None:
            self.bar.update(n)
            return
        if not self.lines:
            return
        now = time.perf_counter()
        if now - self.last < self.interval:
            return
        self.last = now
        done = self.n - self.start_n
        rate = done / max(now - self.t0, 1e-9)
        msg = f"torchface: {self.desc}: {self.n}"
        if self.total:
            msg += f"/{self.total} {self._plural(self.total)} ({100.0 * self.n / self.total:.0f}%)"
        else:
            msg += f" {self._plural(self.n)}"
        msg += f", {rate:.1f} {self.unit}s/s"
        if self.total and rate > 0 and self.n < self.total:
            msg += f", about {(self.total - self.n) / rate:.0f} s left"
        print(msg, file=self.stream, flush=True)

    def close(self, summary: bool = True) -> None:
        """End the step (a last line with the count and the rate; ``summary=False``, on an
        error, ends it without one, so that the error line is the last word)."""
        if self.bar is not None:
            self.bar.close()
            self.bar = None
        elif self.lines:
            self.lines = False
            if not summary:
                return
            dt = time.perf_counter() - self.t0
            done = self.n - self.start_n
            print(f"torchface: {self.desc}: {done} {self._plural(done)} in {dt:.1f} s "
                  f"({done / max(dt, 1e-9):.1f} {self.unit}s/s)", file=self.stream, flush=True)
