"""Run many ``torchface track`` clips: skip what is done, resume what was cut, never stop.

A task is one clip: its ``torchface track`` arguments (a dict of the parsed namespace) and a
``key`` that identifies its result (the track settings and the size and modification time of
the source and the rig). Each clip's folder gets ``batch.json`` when the clip ends (done or
failed) with that key; a re-run skips a clip whose record has the same key, resumes one whose
folder has a ``weights.csv`` but no record (it was interrupted), and tracks the rest afresh.

Workers (a spawn process pool, or Ray tasks) call :func:`run_clip`, which keeps the loaded rigs
and the face tracker in the worker process between clips. Ray is imported only by
:func:`run_ray`.
"""

from __future__ import annotations

import io
import json
import os
import sys
import time
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager, redirect_stderr, redirect_stdout
from pathlib import Path

__all__ = ["RECORD", "SUMMARY_COLUMNS", "EngineError", "batch_lock", "file_key", "plan",
           "run_clip", "run_local", "run_ray", "run_batch", "write_summary", "RAY_MISSING"]

RECORD = "batch.json"
LOCK = "batch.lock"
SUMMARY_COLUMNS = ("id", "status", "reason", "frames", "faces", "seconds", "source")
RAY_MISSING = 'the ray engine needs Ray: pip install "torchface[ray]"'
_LANDMARK_SUFFIXES = (".npz", ".csv")


class EngineError(RuntimeError):
    """The engine cannot run at all (Ray cannot start or join the cluster, the output folder is
    in use by another batch): one line for the user."""


@contextmanager
def batch_lock(out):
    """Hold ``out/batch.lock`` while a batch runs, so that two batches do not track the same
    clips into one folder at once. A lock left by a process that is gone is taken over.

    Raises:
        EngineError: another live batch on this machine holds it.
    """
    import socket

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / LOCK
    me = f"{socket.gethostname()} {os.getpid()}"
    for _ in range(2):
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            try:
                host, pid = path.read_text().split()
                alive = host != socket.gethostname() or _alive(int(pid))
            except (OSError, ValueError):
                alive = False
            if alive:
                raise EngineError(f"{out} is in use by another torchface batch ({host}, pid "
                                  f"{pid}); if it is not running, delete {path}") from None
            path.unlink(missing_ok=True)
            continue
        with os.fdopen(fd, "w") as f:
            f.write(me)
        break
    try:
        yield
    finally:
        path.unlink(missing_ok=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def file_key(path) -> list:
    """What identifies a file or folder's content cheaply: ``[path, size, mtime_ns]`` (a folder:
    its file count, total size and newest mtime); ``["builtin"]`` / ``["ict"]`` for the rigs
    in the package and ``[path, None]`` for a missing path."""
    if str(path) in ("builtin", "ict"):
        return [str(path)]
    p = Path(path)
    try:
        if p.is_dir():
            files = [f.stat() for f in p.rglob("*") if f.is_file()]
            return [str(p), len(files), sum(s.st_size for s in files),
                    max((s.st_mtime_ns for s in files), default=0)]
        st = p.stat()
        return [str(p), st.st_size, st.st_mtime_ns]
    except OSError:
        return [str(p), None]


def _read_record(folder: Path) -> dict | None:
    try:
        rec = json.loads((folder / RECORD).read_text())
        return rec if isinstance(rec, dict) else None
    except (OSError, ValueError):
        return None


def _result(task, status, reason="", frames=0, faces=0, seconds=0.0) -> dict:
    return {"id": task["id"], "status": status, "reason": reason, "frames": int(frames),
            "faces": int(faces), "seconds": round(float(seconds), 3),
            "source": task["args"]["source"]}


def plan(tasks: list[dict], *, retry_failed: bool = False) -> tuple[list[dict], list[dict]]:
    """Split tasks into those to run and the results of those to skip.

    A clip is skipped when its folder's record has the task's key and says done (or failed,
    unless ``retry_failed``). A clip to run resumes (``args["resume"]``) when its folder has a
    ``weights.csv`` and no record: an interrupted run.

    Returns:
        ``(todo, skipped)``: tasks (with ``resume`` set) and result dicts (status
        ``"skipped"``, the earlier frames and faces, reason ``"done earlier"`` or ``"failed
        earlier: ..."``).
    """
    todo, skipped = [], []
    for task in tasks:
        out = Path(task["args"]["out"])
        rec = _read_record(out)
        key = json.loads(json.dumps(task["key"]))
        if rec is not None and rec.get("key") == key and (
                rec.get("status") == "done" or (rec.get("status") == "failed"
                                                and not retry_failed)):
            why = "done earlier" if rec["status"] == "done" else \
                f"failed earlier: {rec.get('reason', '')}"
            skipped.append(_result(task, "skipped", why, rec.get("frames", 0),
                                   rec.get("faces", 0)))
            continue
        task = {**task, "args": {**task["args"],
                                 "resume": rec is None and (out / "weights.csv").is_file()}}
        todo.append(task)
    return todo, skipped


# --------------------------------------------------------------------------- in the worker
_RIGS: dict = {}
_TRACKER: list = []


def init_worker() -> None:
    """Per worker process: one thread for torch and OpenCV (the workers share the cores)."""
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    _one_thread()


def _one_thread() -> None:
    import cv2
    import torch

    torch.set_num_threads(1)
    cv2.setNumThreads(1)


def _rig(job):
    """The clip's ``(tracking rig, driver)``, loaded as ``torchface track`` loads them
    (:func:`torchface.retarget.drive.tracking_rigs`), kept while the rig's file and the
    loading options stay the same."""
    units, mesh, drive, cap = job.units, job.mesh, job.drive, job.max_rig_mb
    key = (tuple(file_key(job.rig)), units, tuple(file_key(mesh)) if mesh else None, drive,
           cap)
    rigs = _RIGS.get(key)
    if rigs is None:
        from torchface.retarget.drive import tracking_rigs

        _RIGS.clear()  # a new version of the rig file replaces the old one
        rigs = _RIGS[key] = tracking_rigs(job.rig, drive=drive, units=units, mesh=mesh,
                                          max_mb=cap)
    return rigs


def _tracker(job):
    """The face tracker ``torchface track`` would make for this clip (``None`` for a landmark
    file), reset: no clip starts from another clip's face."""
    from torchface.video.landmarks.files import is_landmark_file
    from torchface.video.tracking.faces import (
        SelectedFaceTracker,
        largest_face_tracker,
        parse_faces,
    )

    if is_landmark_file(job.source) and Path(job.source).is_file():
        return None
    faces = parse_faces(job.faces)
    if faces != "largest":
        return SelectedFaceTracker(faces)  # a face id: rare, a fresh tracker each clip
    if not _TRACKER:
        _TRACKER.append(largest_face_tracker())
    tracker = _TRACKER[0]
    tracker.reset()
    tracker.max_faces = 0
    return tracker


def _one_line(exc: BaseException) -> str:
    msg = exc.args[0] if isinstance(exc, KeyError) and exc.args else exc
    text = " ".join(str(msg).split()) or type(exc).__name__
    from torchface.jobs import JobError

    if not isinstance(exc, (ValueError, FileNotFoundError, KeyError, JobError)):
        text = f"{type(exc).__name__}: {text}"
    return text[:500]


def _write_record(out: Path, key, result: dict) -> None:
    out.mkdir(parents=True, exist_ok=True)
    tmp = out / (RECORD + ".tmp")
    tmp.write_text(json.dumps({"key": key, **result}, indent=1))
    os.replace(tmp, out / RECORD)


def run_clip(task: dict) -> dict:
    """Track one clip in this process, exactly as ``torchface track`` would.

    Args:
        task: ``{"id", "args": track's arguments as a dict, "key"}``.

    Returns:
        the result dict (``SUMMARY_COLUMNS``); status ``"done"``, or ``"failed"`` with a
        one-line reason (an error, or no face in any frame). Never raises for a bad clip.
    """
    from torchface.jobs.job import TrackJob, run_track_job

    t0 = time.perf_counter()
    _one_thread()
    job = TrackJob.from_mapping(task["args"])
    out = Path(job.out)
    (out / RECORD).unlink(missing_ok=True)
    log = io.StringIO()
    try:
        with redirect_stdout(log), redirect_stderr(log):
            rig, driver = _rig(job)
            try:
                r = run_track_job(job, rig=rig, driver=driver, tracker=_tracker(job))
            except Exception:
                if not job.resume:
                    raise
                # a partial folder that cannot be resumed (other settings, a torn state file)
                # is tracked afresh
                job.resume = False
                r = run_track_job(job, rig=rig, driver=driver, tracker=_tracker(job))
        if r["faces"] == 0:
            result = _result(task, "failed", f"no face found in any of the {r['frames']} frames",
                             r["frames"], 0, time.perf_counter() - t0)
        else:
            result = _result(task, "done", "", r["frames"], r["faces"], time.perf_counter() - t0)
    except Exception as exc:  # noqa: BLE001 - one bad clip must not stop the batch
        result = _result(task, "failed", _one_line(exc), seconds=time.perf_counter() - t0)
    try:
        _write_record(out, json.loads(json.dumps(task["key"])), result)
    except OSError as exc:
        result = {**result, "status": "failed", "reason": f"cannot write {out}: {exc}"}
    return result


# --------------------------------------------------------------------------- engines
def run_local(tasks: list[dict], workers: int) -> Iterator[dict]:
    """Run tasks on a spawn process pool of ``workers`` processes; results as they finish.

    A worker that dies (a crash in a native library, the out-of-memory killer) breaks the
    pool: the pool is started again and the clips that had not finished are run again, each at
    most twice; a clip still unfinished then fails with "the worker process died".
    """
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed
    from concurrent.futures.process import BrokenProcessPool

    ctx = multiprocessing.get_context("spawn")
    pending, tries = list(tasks), {}
    while pending:
        n = max(1, min(int(workers), len(pending)))
        pool = ProcessPoolExecutor(max_workers=n, mp_context=ctx, initializer=init_worker)
        try:
            futures = {pool.submit(run_clip, t): t for t in pending}
            pending = []
            for fut in as_completed(futures):
                task = futures[fut]
                try:
                    yield fut.result()
                except BrokenProcessPool:
                    tries[task["id"]] = tries.get(task["id"], 0) + 1
                    if tries[task["id"]] >= 2:
                        yield _result(task, "failed", "the worker process died (a crash or out "
                                      "of memory)")
                    else:
                        pending.append(task)
                except Exception as exc:  # noqa: BLE001 - e.g. a result that cannot be pickled
                    yield _result(task, "failed", _one_line(exc))
        except BaseException:
            # interrupted (Ctrl-C, the consumer stopped): do not wait for the queued clips
            pool.shutdown(wait=False, cancel_futures=True)
            raise
        pool.shutdown(wait=True)


def run_ray(tasks: list[dict], workers: int | None = None, address: str | None = None
            ) -> Iterator[dict]:
    """Run tasks as Ray tasks (one CPU each); results as they finish.

    Uses the Ray runtime this process has already started or joined; otherwise starts a local
    one (``workers`` CPUs, default all) or joins the cluster at ``address`` (``"auto"``, or
    ``host:port`` of a ``ray start --head``), and shuts it down at the end. At most ``workers``
    clips run at once (default: the cluster's CPUs). Ray reuses its worker processes, so each
    keeps its rig and face tracker between clips.

    Raises:
        ImportError: Ray is not installed (message :data:`RAY_MISSING`).
    """
    try:
        import ray
    except ImportError:
        raise ImportError(RAY_MISSING) from None
    import logging

    started = False
    if not ray.is_initialized():
        if address:
            _check_reachable(address)
        try:
            if address:
                ray.init(address=address, log_to_driver=False, logging_level=logging.WARNING)
            else:
                # "local": always a new Ray of our own, never a cluster some other process
                # left running on this machine (that one is --address auto)
                ray.init(address="local", num_cpus=workers, include_dashboard=False,
                         log_to_driver=False,
                         logging_level=logging.WARNING)
        except Exception as exc:  # noqa: BLE001 - Ray raises many kinds here
            where = f"join the Ray cluster at {address}" if address else "start a local Ray"
            raise EngineError(f"cannot {where}: {_one_line(exc)}") from None
        started = True
    try:
        limit = int(workers or max(1, int(ray.cluster_resources().get("CPU", 1))))
        remote = ray.remote(num_cpus=1, max_retries=1)(run_clip)
        queue = list(tasks)[::-1]
        running: dict = {}
        while queue or running:
            while queue and len(running) < limit:
                task = queue.pop()
                running[remote.remote(task)] = task
            done, _ = ray.wait(list(running), num_returns=1)
            for ref in done:
                task = running.pop(ref)
                try:
                    yield ray.get(ref)
                except Exception as exc:  # noqa: BLE001 - a worker that died twice
                    yield _result(task, "failed", f"the Ray worker failed: {_one_line(exc)}")
    finally:
        if started:
            ray.shutdown()


def _check_reachable(address: str, timeout: float = 5.0) -> None:
    """Fail in seconds on a ``host:port`` nobody answers at: Ray itself retries for minutes."""
    import socket

    hostport = address.split("://", 1)[-1]
    host, _, port = hostport.rpartition(":")
    if not host or not port.isdigit():
        return  # "auto", or a form Ray resolves itself
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout).close()
    except OSError as exc:
        raise EngineError(f"cannot join the Ray cluster at {address}: nothing answers there "
                          f"({exc.strerror or exc}); is `ray start --head` running?") from None


# --------------------------------------------------------------------------- the batch
def _cpus() -> int:
    """CPUs this process may use (a container's or ``taskset``'s limit, not the machine's)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def write_summary(path, results: Iterable[dict]) -> None:
    """Write ``summary.csv``: one row a clip, :data:`SUMMARY_COLUMNS`."""
    import csv

    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, SUMMARY_COLUMNS, extrasaction="ignore")
        w.writeheader()
        w.writerows(results)
    os.replace(tmp, path)


def _describe(r: dict) -> str:
    if r["status"] == "failed":
        return f"failed: {r['reason']}"
    if r["status"] == "skipped":
        return f"skipped ({r['reason']})"
    return f"done ({r['frames']} frames, {r['faces']} with a face, {r['seconds']:.1f} s)"


def run_batch(tasks: list[dict], out, *, engine: str = "local", workers: int | None = None,
              address: str | None = None, retry_failed: bool = False,
              progress: bool | None = None,
              log: Callable[[str], None] | None = None) -> list[dict]:
    """Run a batch of tasks and write ``out/summary.csv``.

    Args:
        tasks: ``{"id", "args", "key"}`` dicts (see the module docstring), in the summary's
            order; each ``args["out"]`` is ``out/<id>``.
        out: the batch's output folder.
        engine: ``"local"`` (a process pool) or ``"ray"``.
        workers: processes (local; default the CPU count, at most the clips to run) or clips at
            once (Ray; default the cluster's CPUs).
        address: the Ray cluster to join (Ray only).
        retry_failed: run clips that failed before again (default: skip them).
        progress: a tqdm bar over the clips; ``None``: on a terminal only, plain lines
            otherwise.
        log: where the plain lines go (default: print to stdout).

    Returns:
        the result dicts, in task order.

    Raises:
        ValueError: an unknown engine or ``workers < 1``.
        ImportError: ``engine="ray"`` without Ray.
        EngineError: Ray cannot start or join ``address``; another batch is using ``out``.
    """
    if engine not in ("local", "ray"):
        raise ValueError(f"engine must be 'local' or 'ray', got {engine!r}")
    if workers is not None and workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    out = Path(out)
    with batch_lock(out):
        return _run_batch(tasks, out, engine, workers, address, retry_failed, progress, log)


def _run_batch(tasks, out, engine, workers, address, retry_failed, progress, log):
    todo, skipped = plan(tasks, retry_failed=retry_failed)
    results = {r["id"]: r for r in skipped}
    order = [t["id"] for t in tasks]
    summary = out / "summary.csv"

    def ordered():
        return [results[i] for i in order if i in results]

    write_summary(summary, ordered())
    if progress is None:
        progress = sys.stderr.isatty()
    log = log or print
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(tasks), initial=len(skipped), unit="clip", desc="batch")
    else:
        log(f"batch: {len(tasks)} clips, {len(skipped)} skipped, {len(todo)} to track "
            f"({engine})")
    if todo:
        if engine == "local":
            n = workers or _cpus()
            stream = run_local(todo, n)
        else:
            stream = run_ray(todo, workers, address)
        k = len(skipped)
        try:
            for r in stream:
                results[r["id"]] = r
                k += 1
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix_str(f"{r['id']}: {r['status']}", refresh=False)
                else:
                    log(f"[{k}/{len(tasks)}] {r['id']}: {_describe(r)}")
                # the summary is rewritten as clips end, so an interrupted batch leaves one
                if k % max(1, len(tasks) // 100) == 0:
                    write_summary(summary, ordered())
        finally:
            if bar is not None:
                bar.close()
            write_summary(summary, ordered())
    return ordered()
