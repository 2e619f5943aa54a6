"""Checks shared by the commands: numbers at the door, the output-folder lock, atomic writes,
content hashes and the run manifest of ``--resume``.

Nothing here imports more than the standard library (the parser is built on every call of
``torchface``, even ``--help``).
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import hashlib
import json
import math
import os
import socket
import time
from pathlib import Path

LOCK_NAME = ".torchface.lock"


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


# --------------------------------------------------------------------------------------------
# the output folder
# --------------------------------------------------------------------------------------------
def prepare_out(out, what: str = "--out") -> Path:
    """Make sure ``out`` is a folder this process can write, before any work is done.

    Raises:
        CommandError: ``out`` is a file, cannot be created, or is not writable (read-only,
            full disk, no permission), naming the reason.
    """
    from torchface.cli import CommandError

    out = Path(out)
    if out.exists() and not out.is_dir():
        raise CommandError(f"{what} {out} is a file, not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CommandError(f"{what} {out}: cannot create the folder: "
                           f"{exc.strerror or exc}") from None
    probe = out / f".torchface-write-test-{os.getpid()}"
    try:
        with open(probe, "wb") as f:
            f.write(b"\0" * 4096)
            f.flush()
            os.fsync(f.fileno())
    except OSError as exc:
        raise CommandError(f"{what} {out}: cannot write there: {exc.strerror or exc}") from None
    finally:
        with contextlib.suppress(OSError):
            probe.unlink()
    return out


def check_output_files(out: Path, names) -> None:
    """Refuse outputs that exist as something other than a file (a folder called
    ``weights.csv``): a run would fail on them only after its work."""
    from torchface.cli import CommandError

    for name in names:
        p = Path(out) / name
        if p.is_symlink() or (p.exists() and not p.is_file()):
            kind = "a link" if p.is_symlink() else "a folder" if p.is_dir() else "not a file"
            raise CommandError(f"{p} is {kind}; the run writes a file there (move it away)")


def remove_outputs(out: Path, names) -> list[str]:
    """Delete earlier runs' ``names`` in ``out`` (so none is left beside this run's)."""
    gone = []
    for name in names:
        p = Path(out) / name
        if p.is_file():
            p.unlink()
            gone.append(name)
    return gone


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, another user's
        return True
    return True


class OutputLock:
    """An exclusive lock on an output folder for one run (``OUT/.torchface.lock``).

    The lock is an ``flock`` on the lock file, so the kernel frees it when the holder dies
    (``kill -9`` included); the file records who holds it (pid, host, command, start time), so
    a refused run can say so. A lock file left by a dead process is taken over.

    Raises:
        CommandError: another live process holds the folder.
    """

    def __init__(self, out, command: str):
        self.path = Path(out) / LOCK_NAME
        self.command = command
        self._fd = None
        self.took_over = None

    def acquire(self) -> OutputLock:
        import fcntl

        from torchface.cli import CommandError

        for _ in range(20):
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as exc:
                if exc.errno not in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
                    os.close(fd)
                    raise CommandError(f"{self.path}: cannot lock the output folder "
                                       f"({exc.strerror}); use a local folder for --out") from None
                holder = _read_holder(fd)
                os.close(fd)
                if holder.get("host") == socket.gethostname() and isinstance(
                        holder.get("pid"), int) and not _pid_alive(holder["pid"]):
                    # a lock held by a dead pid: only possible on file systems without flock
                    # semantics across processes; try again after removing it
                    with contextlib.suppress(OSError):
                        self.path.unlink()
                    continue
                raise CommandError(f"{self.path.parent} is in use by another run: "
                                   f"{_describe(holder)}; wait for it to finish or use another "
                                   "--out") from None
            # the file may have been removed by its last holder between open and flock
            try:
                same = os.path.samestat(os.fstat(fd), os.stat(self.path))
            except FileNotFoundError:
                same = False
            if not same:
                os.close(fd)
                continue
            old = _read_holder(fd)
            if old:
                self.took_over = old
            record = {"pid": os.getpid(), "host": socket.gethostname(),
                      "command": self.command[:300],
                      "started": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
            os.ftruncate(fd, 0)
            os.pwrite(fd, (json.dumps(record) + "\n").encode(), 0)
            self._fd = fd
            return self
        raise CommandError(f"{self.path}: cannot take the lock (it keeps changing)")

    def release(self) -> None:
        if self._fd is None:
            return
        with contextlib.suppress(OSError):
            self.path.unlink()
        with contextlib.suppress(OSError):
            os.close(self._fd)
        self._fd = None

    def __enter__(self):
        return self.acquire()

    def __exit__(self, *exc):
        self.release()


def _read_holder(fd) -> dict:
    try:
        raw = os.pread(fd, 4096, 0)
        data = json.loads(raw.decode("utf-8", "replace") or "{}")
        return data if isinstance(data, dict) else {}
    except (OSError, ValueError):
        return {}


def _describe(holder: dict) -> str:
    if not holder:
        return "a process that has not written its details yet"
    return (f"pid {holder.get('pid', '?')} on {holder.get('host', '?')}, "
            f"'{holder.get('command', '?')}', started {holder.get('started', '?')}")


def describe_holder(holder: dict) -> str:
    """``pid 123 on host, 'torchface track ...', started ...``."""
    return _describe(holder)


# --------------------------------------------------------------------------------------------
# writing
# --------------------------------------------------------------------------------------------
def add_max_rig_mb(parser) -> None:
    """``--max-rig-mb``: raise (or lower) the memory a rig may declare before it is read."""
    parser.add_argument("--max-rig-mb", type=number(float, min=0, min_open=True, max=1e7,
                                                    why="megabytes"),
                        default=None, metavar="MB",
                        help="the most memory a rig's arrays may declare before it is read "
                             "(default 1024, or $TORCHFACE_MAX_RIG_MB)")


@contextlib.contextmanager
def atomic_path(path):
    """Yield a temporary path beside ``path`` (same suffix, so writers that go by the suffix
    still work); on success it replaces ``path`` in one rename, on failure it is removed, so
    ``path`` is never left half-written."""
    path = Path(path)
    tmp = path.with_name(f".{path.stem}.tmp-{os.getpid()}{path.suffix}")
    try:
        try:
            yield tmp
        except OSError as exc:  # a writer's failure without a file name (a full disk)
            from torchface.export.csv import named_os_error

            raise named_os_error(tmp, exc) from None
        if tmp.exists():
            with open(tmp, "rb+") as f:
                os.fsync(f.fileno())
            os.replace(tmp, path)
    finally:
        with contextlib.suppress(OSError):
            if tmp.exists():
                tmp.unlink()


def write_text_atomic(path, text: str) -> Path:
    with atomic_path(path) as tmp:
        Path(tmp).write_text(text, encoding="utf-8")
    return Path(path)


# --------------------------------------------------------------------------------------------
# what identifies a run
# --------------------------------------------------------------------------------------------
def file_sha256(path, *, block: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(block):
            h.update(chunk)
    return h.hexdigest()


def source_fingerprint(source) -> dict:
    """``{"path", "sha256", "bytes"}`` of a file, or of a folder's files (names and contents
    in sorted order)."""
    p = Path(source)
    if p.is_dir():
        h = hashlib.sha256()
        size = 0
        for f in sorted(q for q in p.iterdir() if q.is_file()):
            h.update(f.name.encode() + b"\0")
            h.update(bytes.fromhex(file_sha256(f)))
            size += f.stat().st_size
        return {"path": str(p.resolve()), "sha256": h.hexdigest(), "bytes": size}
    return {"path": str(p.resolve()), "sha256": file_sha256(p), "bytes": p.stat().st_size}


def rig_fingerprint(rig) -> str:
    """sha256 of what a rig computes with: names, neutral, deltas, faces, landmark sets (the
    same rig from a ``.npz``, a folder or another copy hashes the same)."""
    import numpy as np

    h = hashlib.sha256()
    h.update("\0".join(rig.names).encode())
    for t in (rig.neutral, rig.deltas, rig.faces):
        a = np.ascontiguousarray(t.detach().cpu().numpy())
        h.update(str(a.dtype).encode() + str(a.shape).encode())
        h.update(a.tobytes())
    for k in sorted(rig.landmarks):
        h.update(k.encode())
        h.update(np.ascontiguousarray(rig.landmarks[k].cpu().numpy(), np.int64).tobytes())
    return h.hexdigest()


MANIFEST_NAME = "run.json"


def read_manifest(out) -> dict | None:
    """The run manifest in ``out`` or ``None``; a damaged one is a CommandError."""
    from torchface.cli import CommandError

    p = Path(out) / MANIFEST_NAME
    if not p.exists():
        return None
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
        if not isinstance(data, dict):
            raise ValueError("not a JSON object")
    except (OSError, ValueError) as exc:
        raise CommandError(f"{p} is damaged ({exc}); run again without --resume") from None
    return data


def manifest_mismatch(old: dict, new: dict) -> str | None:
    """The first thing that differs between two manifests, said in words, or ``None``."""
    def short(h):
        return str(h)[:12]

    checks = [("source", "source file", lambda m: m.get("source", {}).get("sha256")),
              ("rig", "rig", lambda m: m.get("rig", {}).get("sha256")),
              ("drive", "tracking face", lambda m: m.get("drive", {}).get("tracking_face"))]
    for _key, label, get in checks:
        a, b = get(old), get(new)
        if a != b:
            where = ""
            if _key == "source":
                pa = old.get("source", {}).get("path")
                pb = new.get("source", {}).get("path")
                where = f" ({pa} then, {pb} now)" if pa != pb else f" ({pb} was changed)"
            return (f"the {label} differs from the one it was tracked with{where}: "
                    f"sha256 {short(a)}... then, {short(b)}... now")
    oa, ob = old.get("options", {}), new.get("options", {})
    diff = {k: (oa.get(k), ob.get(k)) for k in sorted(set(oa) | set(ob)) if oa.get(k) != ob.get(k)}
    if diff:
        text = ", ".join(f"{k} {a!r} then, {b!r} now" for k, (a, b) in diff.items())
        return f"it was tracked with other settings ({text})"
    return None
