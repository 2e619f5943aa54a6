"""An output folder a run writes into: made safely, locked while written, what identifies
the run in it (content hashes, the manifest ``run.json`` of ``--resume``).

Standard library only: the command's parser is built on every call, even ``--help``.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import os
import socket
import time
from pathlib import Path

from torchface.io.atomic import atomic_path, write_text_atomic
from torchface.io.fingerprint import rig_fingerprint
from torchface.jobs import JobError

__all__ = ["LOCK_NAME", "MANIFEST_NAME", "OutputLock", "atomic_path", "check_output_files",
           "describe_holder", "file_sha256", "manifest_mismatch", "prepare_out", "read_manifest",
           "remove_outputs", "rig_fingerprint", "source_fingerprint", "write_text_atomic"]

LOCK_NAME = ".torchface.lock"


def prepare_out(out, what: str = "--out") -> Path:
    """Make sure ``out`` is a folder this process can write, before any work is done.

    Raises:
        JobError: ``out`` is a file, cannot be created, or is not writable (read-only,
            full disk, no permission), naming the reason.
    """

    out = Path(out)
    if out.exists() and not out.is_dir():
        raise JobError(f"{what} {out} is a file, not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise JobError(f"{what} {out}: cannot create the folder: "
                           f"{exc.strerror or exc}") from None
    probe = out / f".torchface-write-test-{os.getpid()}"
    try:
        with open(probe, "wb") as f:
            f.write(b"\0" * 4096)
            f.flush()
            os.fsync(f.fileno())
    except OSError as exc:
        raise JobError(f"{what} {out}: cannot write there: {exc.strerror or exc}") from None
    finally:
        with contextlib.suppress(OSError):
            probe.unlink()
    return out


def check_output_files(out: Path, names) -> None:
    """Refuse outputs that exist as something other than a file (a folder called
    ``weights.csv``): a run would fail on them only after its work."""

    for name in names:
        p = Path(out) / name
        if p.is_symlink() or (p.exists() and not p.is_file()):
            kind = "a link" if p.is_symlink() else "a folder" if p.is_dir() else "not a file"
            raise JobError(f"{p} is {kind}; the run writes a file there (move it away)")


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
        JobError: another live process holds the folder.
    """

    def __init__(self, out, command: str):
        self.path = Path(out) / LOCK_NAME
        self.command = command
        self._fd = None
        self.took_over = None

    def acquire(self) -> OutputLock:
        import fcntl


        for _ in range(20):
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as exc:
                if exc.errno not in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
                    os.close(fd)
                    raise JobError(f"{self.path}: cannot lock the output folder "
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
                raise JobError(f"{self.path.parent} is in use by another run: "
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
        raise JobError(f"{self.path}: cannot take the lock (it keeps changing)")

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


MANIFEST_NAME = "run.json"


def read_manifest(out) -> dict | None:
    """The run manifest in ``out`` or ``None``; a damaged one is a JobError."""

    p = Path(out) / MANIFEST_NAME
    if not p.exists():
        return None
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
        if not isinstance(data, dict):
            raise ValueError("not a JSON object")
    except (OSError, ValueError) as exc:
        raise JobError(f"{p} is damaged ({exc}); run again without --resume") from None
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
