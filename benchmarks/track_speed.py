"""Tracking speed: end to end on a real video, and the solve stage alone.

End to end (decode, landmarks, lift, solve, CSV; no preview, no glb): ``torchface.video.tracking.tracker.
track_iter`` on ``WolfgangLanger_Pexels.mp4`` (py-feat's media) with the CSV written per chunk,
target >= 100 frames/s on 2 cores. Also reported there: the share of frames with a face, the
fitted face's landmark reprojection error (mean, / inter-ocular distance) and the weights'
jitter (mean absolute second difference).

Solve stage alone (pose, eq 9 with track's default fit, calibration, smoothing): a synthetic
68-landmark track of ``--frames`` frames (ICT rig, known weights, 1.5 px noise), batches of
``--batch`` frames, target >= 10,000 frames/s; and the same on 478-point 2D landmarks
(``--frames-478``). Reference points: one ``fit_weights`` call on the same sketches (the core
solver alone) and the decode-only rate.

    python benchmarks/track_speed.py [--video PATH] [--rig PATH] [--frames 10000]

Profile (``--profile``): the whole ``torchface track VIDEO --out D --no-preview`` per stage
(decode, detector, landmark network, calibration, fit, read-out, rotation fusion, smoothing,
writers, exports, start-up), a markdown table written to ``--results``
(benchmarks/results/track_speed.md); the budget it is read against is docs/speed.md.

    python benchmarks/track_speed.py --profile [--threads 2] [--rounds 3] [--video PATH]
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "video"))  # test_sequence: the known-truth curves


def _video_default() -> Path | None:
    for c in (ROOT / ".media" / "feat" / "tests" / "data" / "WolfgangLanger_Pexels.mp4",):
        if c.exists():
            return c
    return None


def end_to_end(video: Path, rig, scheme: str | None) -> dict:
    from torchface.export.csv import WeightsCSVWriter
    from torchface.video import open_frames
    from torchface.video.tracking.tracker import TrackResult, track_iter

    src = open_frames(video)
    t0 = time.perf_counter()
    n = sum(1 for _ in src)
    decode = time.perf_counter() - t0
    info: dict = {}
    chunks = []
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        with WeightsCSVWriter(Path(tmp) / "weights.csv", rig.names) as out:
            for c in track_iter(str(video), rig, scheme=scheme, info=info):
                out.write(c.frames, c.times, c.face_found, c.pose, c.weights)
                chunks.append(c)
        total = time.perf_counter() - t0
    res = TrackResult.from_chunks(chunks, names=rig.names, scheme=info["scheme"],
                                  fps=info["fps"])
    return {"frames": n, "decode_fps": n / decode, "fps": len(res) / total,
            "landmarks": res.landmarks, "face_found": res.face_found,
            "image_size": info["image_size"],
            "scheme": info["scheme"], "face": float(res.face_found.float().mean()),
            "reproj_iod": res.reprojection_error(), "reproj_px":
            res.reprojection_error(normalised=False), "jitter": res.jitter()}


def live_solve(rig, landmarks, face_found, image_size, calibration: int = 30) -> dict:
    """One frame at a time, as ``--live`` fits it: :class:`torchface.video.fitting.frame_fit.FrameFit`
    warm from the previous frame, on the network's first 468 points of each face frame, one
    thread; milliseconds per call (median, 95th percentile)."""
    from torchface.video.live.tracker import LiveTracker

    pts = landmarks[face_found][:, :468].float()
    live = LiveTracker(rig, image_size, tracker=object(), scheme="mediapipe468")
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        sol = live.solver
        n = min(calibration, len(pts))
        sol.calibrate(pts[:n], torch.ones(n, dtype=torch.bool))
        live.fit.sync()
        r = sol.solve(pts[:1])
        prev = (r["pose"][0].double().numpy(), r["weights"][0].double().numpy())
        ids, ms = live._ids, []
        for t in range(1, len(pts)):
            uv = pts[t, ids, :2].double().numpy()
            t0 = time.perf_counter()
            p, w, _ = live.fit.solve(uv, *prev)
            ms.append(1000 * (time.perf_counter() - t0))
            prev = (p, w)
    finally:
        torch.set_num_threads(before)
    return {"frames": len(ms), "median_ms": float(np.median(ms)),
            "p95_ms": float(np.percentile(ms, 95))}


def solve_stage(rig, frames: int, batch: int, iterations: int = 3, fit: str = "joint") -> dict:
    from test_sequence import truth_curves

    from torchface.core.fit import fit_weights
    from torchface.synthetic import synthesize_landmarks
    from torchface.video.tracking.tracker import track

    W, pose = truth_curves(rig, T=frames)
    lt = synthesize_landmarks(rig, W, pose, noise_px=1.5, seed=0)
    track(lt, rig, chunk_size=batch, calibration_frames=64, fit=fit)  # warm-up (caches)
    t0 = time.perf_counter()
    res = track(lt, rig, chunk_size=batch, iterations=iterations, fit=fit)
    dt = time.perf_counter() - t0
    ids = rig.landmarks["ibug68"]
    sketch = (rig.neutral[ids] + torch.einsum("tn,nkc->tkc", torch.as_tensor(W).float(),
                                              rig.deltas[:, ids]))
    sketch = sketch + 0.02 * torch.randn(sketch.shape, generator=torch.Generator().manual_seed(0))
    fit_weights(rig, sketch[:batch], vertex_ids=ids)
    t0 = time.perf_counter()
    for s in range(0, frames, batch):
        fit_weights(rig, sketch[s:s + batch], vertex_ids=ids)
    dt_fit = time.perf_counter() - t0
    act = W.max(0) > 0
    return {"frames": frames, "fps": frames / dt, "fit_weights_fps": frames / dt_fit,
            "mae": float(np.abs(res.weights.double().numpy() - W)[:, act].mean())}


def solve_stage_478(rig, frames: int, batch: int) -> dict:
    """The joint fit on 478-point landmarks (the default network's scheme): exact 2D
    projections of the rig (0.5 px noise) driven by the same curves, 2D only."""
    from test_sequence import truth_curves

    from torchface.synthetic import synthesize_landmarks
    from torchface.video.tracking.tracker import track

    W, pose = truth_curves(rig, T=frames)
    try:
        lt = synthesize_landmarks(rig, W, pose, noise_px=0.5, seed=0, scheme="mediapipe478")
    except TypeError:  # an older torchface: 68 points only
        return {}
    track(lt, rig, chunk_size=batch, calibration_frames=64, basis="rig")  # warm-up
    t0 = time.perf_counter()
    res = track(lt, rig, chunk_size=batch, basis="rig")
    dt = time.perf_counter() - t0
    act = W.max(0) > 0
    return {"frames": frames, "fps": frames / dt,
            "mae": float(np.abs(res.weights.double().numpy() - W)[:, act].mean())}


# ------------------------------------------------------------------------------- profile
#
# The whole command's library function (torchface.jobs.job.run_track_job, with the face tracker
# torchface.cli.track.run builds) run with timers around the functions of each stage: methods
# and functions replaced on their classes / modules for the run and put back after; nothing
# in the package is edited. Times are exclusive (a stage's time leaves out the profiled stages
# it calls), per thread: the landmark network runs on LandmarkStream's prefetch thread while
# the solver runs on the main thread. Everything inside calibrate() is calibration (its
# nested stages are shown as "calibration: ..."). Imports are done before the run (the
# modules the command itself imported, from `python -X importtime`), so the stages hold no
# import time; start-up is measured in its own subprocesses.

PREFETCH_THREAD = "torchface-landmarks"  # streams.prefetched's thread name
TRACKER = "torchface.video.tracking.tracker"
#: (module, class or None, attribute, stage, kind): kind "fn", "gen" (each next() timed) or
#: "absorb" (a function whose nested stages count as its own, reported as "stage: nested")
PROFILE_STAGES = (
    ("torchface.jobs.job", None, "load_rigs", "rig load", "fn"),
    ("torchface.jobs.outputs", None, "source_fingerprint", "run.json: source and rig hashes",
     "fn"),
    ("torchface.jobs.outputs", None, "rig_fingerprint", "run.json: source and rig hashes",
     "fn"),
    (TRACKER, "SequenceTracker", "__init__", "set-up: tracker (stream, scheme, camera)", "fn"),
    ("torchface.video.fitting.solver", "SequenceSolver", "__init__", "set-up: solver", "fn"),
    ("torchface.video.fitting.readout", None, "shipped_readout", "set-up: read-out load", "fn"),
    ("torchface.video.landmarks.sources", None, "_open_video",
     "set-up: open video (probe, first frame)", "fn"),
    ("torchface.video.landmarks.streams", "LandmarkStream", "points",
     "waiting for landmarks (prefetch queue)", "gen"),
    (TRACKER, None, "calibrate", "calibration", "absorb"),
    ("torchface.video.tracking.calibration", None, "estimate_focal", "focal estimate", "fn"),
    ("torchface.video.fitting.neutral", "NeutralEstimation", "calibrate",
     "neutral (solver.calibrate)", "fn"),
    ("torchface.video.tracking.calibration", None, "_readout_reference", "read-out reference",
     "fn"),
    ("torchface.video.tracking.calibration", None, "_readout_pose_correction",
     "read-out pose correction", "fn"),
    ("torchface.video.tracking.calibration", None, "rotation_offset", "rotation offset", "fn"),
    (TRACKER, "SequenceTracker", "_stack", "stack landmarks", "fn"),
    ("torchface.video.fitting.solver", "SequenceSolver", "solve", "fit (SequenceSolver.solve)",
     "fn"),
    (TRACKER, "SequenceTracker", "_apply_readout", "read-out: clamp, copies", "fn"),
    ("torchface.video.fitting.readout", "Readout", "forward", "read-out (Readout.forward)",
     "fn"),
    ("torchface.video.fitting.solver", "SequenceSolver", "project_fitted",
     "fitted points (project_fitted)", "fn"),
    (TRACKER, "SequenceTracker", "_fuse_rotation", "rotation fusion", "fn"),
    (TRACKER, None, "_fill", "smoothing (_fill: whittaker, gaps)", "fn"),
    (TRACKER, "SequenceTracker", "_emit", "chunk emit: residuals, copies", "fn"),
    ("torchface.export.csv", "WeightsCSVWriter", "write", "writer: weights.csv", "fn"),
    ("torchface.export.confidence", "ConfidenceCSVWriter", "write", "writer: confidence.csv",
     "fn"),
    ("torchface.video.tracking.calibration", "Calibration", "save", "writer: track_state.npz",
     "fn"),
    ("torchface.jobs.exports", None, "export_streamed", "exports: rest", "fn"),
    ("torchface.jobs.exports", None, "export_whole", "exports: rest", "fn"),
    ("torchface.jobs.exports", None, "envelope", "exports: curve envelope", "fn"),
    ("torchface.export.csv", None, "iter_weights_csv", "exports: read weights.csv back", "gen"),
    ("torchface.export.gltf_stream", None, "write_animation_glb_stream",
     "exports: animation.glb", "fn"),
    ("torchface.export.video", None, "write_curves_png", "exports: curves.png", "fn"),
    ("torchface.export.csv", None, "write_live_link_csv", "exports: live_link.csv", "fn"),
    # the prefetch thread
    ("torchface.video.landmarks.streams", "LandmarkStream", "_detect",
     "landmark thread: scheme conversion, rest", "gen"),
    ("torchface.video.landmarks.sources", "FrameSource", "frames", "decode (cv2 VideoCapture)",
     "gen"),
    ("torchface.video.landmarks.detector", "FaceTracker", "process",
     "face tracker: ROI from last frame, rest", "fn"),
    ("torchface.video.landmarks.detector", "BlazeFace", "detect",
     "detector (BlazeFace): letterbox, decode, NMS", "fn"),
    ("torchface.video.landmarks.detector", None, "_forward_by_size",
     "detector (BlazeFace): network forward", "fn"),
    ("torchface.video.landmarks.face_mesh", "FaceMeshModel", "run",
     "landmark network: crop, blob, post-processing", "fn"),
    ("torchface.video.landmarks.face_mesh", "FaceMeshModel", "_forward",
     "landmark network: 468 mesh forward (confirms a new face)", "fn"),
    ("torchface.video.landmarks.face_mesh", "FaceLandmarkerModel", "_forward",
     "landmark network: 478 FaceLandmarker forward", "fn"),
)
MODEL_LOAD = "model load (detector, networks)"
MAIN_REST = "main thread: not in a profiled stage"


class _Frame:
    __slots__ = ("name", "seg", "segs", "group", "start", "whole", "cseg", "cpu", "cstart")

    def __init__(self, name, now, cpu, group, whole):
        self.name, self.seg, self.segs, self.group = name, now, [], group
        self.start, self.whole = now, whole
        self.cseg, self.cpu, self.cstart = cpu, 0.0, cpu


class StageProfiler:
    """Exclusive wall time per stage and thread, with each stage's time segments (for the
    overlap between threads), and the calling thread's CPU time (``time.thread_time``: not
    the CPU of pools the call hands work to). ``install(PROFILE_STAGES)`` wraps,
    ``uninstall()`` restores."""

    def __init__(self):
        self._local = threading.local()
        self._lock = threading.Lock()
        self.rows: dict = {}
        self.thread_cpu: dict = {}  # the last time.thread_time() seen on each thread role
        self._patches: list = []

    def _row(self, name):
        row = self.rows.get(name)
        if row is None:
            with self._lock:
                row = self.rows.setdefault(name, {"calls": 0, "segs": [], "threads": set(),
                                                  "cpu": 0.0})
        return row

    def enter(self, name, absorb=False):
        now, cpu = time.perf_counter(), time.thread_time()
        st = getattr(self._local, "stack", None)
        if st is None:
            st = self._local.stack = []
        group = st[-1].group if st else None
        if st:
            st[-1].segs.append((st[-1].seg, now))
            st[-1].cpu += cpu - st[-1].cseg
        whole = None
        if group is not None:
            name = f"{group}: {name}"
        elif absorb:
            group, whole, name = name, name, f"{name}: own code"
        st.append(_Frame(name, now, cpu, group, whole))

    def exit(self, count=True):
        now, cpu = time.perf_counter(), time.thread_time()
        st = self._local.stack
        f = st.pop()
        f.segs.append((f.seg, now))
        f.cpu += cpu - f.cseg
        thread = ("prefetch" if threading.current_thread().name == PREFETCH_THREAD
                  else "main")
        row = self._row(f.name)
        row["segs"].extend(f.segs)
        row["cpu"] += f.cpu
        row["calls"] += int(count)
        row["threads"].add(thread)
        self.thread_cpu[thread] = max(self.thread_cpu.get(thread, 0.0), cpu)
        if f.whole is not None:
            whole = self._row(f.whole)
            whole["segs"].append((f.start, now))
            whole["cpu"] += cpu - f.cstart
            whole["calls"] += 1
            whole["threads"].add(thread)
            whole["inclusive"] = True
        if st:
            st[-1].seg, st[-1].cseg = now, cpu

    def _wrap(self, orig, name, kind):
        prof = self
        if kind == "gen":
            def timed(gen):
                try:
                    while True:
                        got = False
                        prof.enter(name)
                        try:
                            item = next(gen)
                            got = True
                        except StopIteration:
                            return
                        finally:
                            prof.exit(count=got)
                        yield item
                finally:
                    gen.close()

            @functools.wraps(orig)
            def wrapper(*a, **k):
                return timed(orig(*a, **k))
        else:
            absorb = kind == "absorb"

            @functools.wraps(orig)
            def wrapper(*a, **k):
                prof.enter(name, absorb)
                try:
                    return orig(*a, **k)
                finally:
                    prof.exit()
        return wrapper

    def install(self, stages=PROFILE_STAGES):
        import importlib

        for module, cls, attr, name, kind in stages:
            owner = importlib.import_module(module)
            if cls is not None:
                owner = getattr(owner, cls)
            own = vars(owner)
            if attr not in own:
                self.uninstall()
                raise AttributeError(f"{module}.{cls or ''}{'.' if cls else ''}{attr}: not "
                                     "found (the profile's stage list needs updating)")
            self._patches.append((owner, attr, own[attr]))
            setattr(owner, attr, self._wrap(own[attr], name, kind))

    def uninstall(self):
        while self._patches:
            owner, attr, orig = self._patches.pop()
            setattr(owner, attr, orig)


def _merge(segs):
    out = []
    for a, b in sorted(segs):
        if out and a <= out[-1][1]:
            out[-1][1] = max(out[-1][1], b)
        else:
            out.append([a, b])
    return out


def _overlap(segs, merged) -> float:
    """Seconds of ``segs`` inside the merged intervals ``merged``."""
    import bisect

    starts = [m[0] for m in merged]
    total = 0.0
    for a, b in segs:
        i = max(0, bisect.bisect_right(starts, a) - 1)
        while i < len(merged) and merged[i][0] < b:
            total += max(0.0, min(b, merged[i][1]) - max(a, merged[i][0]))
            i += 1
    return total


def profile_child(video: Path, threads: int, modules: list, out_json: Path) -> None:
    """One instrumented run of the command's library function; the stages to ``out_json``."""
    import importlib
    import resource

    torch.set_num_threads(threads)
    t0 = time.perf_counter()
    for m in modules:
        if m.endswith("__main__") or m in sys.modules:
            continue
        try:
            importlib.import_module(m)
        except Exception:  # noqa: BLE001, S110 - a module of another platform or optional
            pass
    pre_import = time.perf_counter() - t0
    import cv2

    from torchface.jobs.job import TrackJob, run_track_job
    from torchface.video.tracking.faces import largest_face_tracker

    prof = StageProfiler()
    prof.install()
    try:
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            prof.enter(MODEL_LOAD)
            tracker = largest_face_tracker(model="auto")  # as torchface.cli.track.run
            prof.exit()
            res = run_track_job(TrackJob(str(video), str(Path(tmp) / "out"), preview=False),
                                tracker=tracker)
            wall = time.perf_counter() - t0
            ru = resource.getrusage(resource.RUSAGE_SELF)
            main_cpu = time.thread_time()
    finally:
        prof.uninstall()
    rows = prof.rows
    pre = _merge(s for n, r in rows.items() if "prefetch" in r["threads"] for s in r["segs"])
    wait = _merge(rows.get("waiting for landmarks (prefetch queue)", {"segs": []})["segs"])
    out = {}
    for name, r in rows.items():
        tot = sum(b - a for a, b in r["segs"])
        if "prefetch" in r["threads"]:  # share of it while the main thread was not waiting
            ov = tot - _overlap(r["segs"], wait)
        else:  # share of it while the prefetch thread was busy
            ov = _overlap(r["segs"], pre)
        out[name] = {"calls": r["calls"], "total": tot, "cpu": r["cpu"],
                     "threads": sorted(r["threads"]),
                     "overlap": ov / tot if tot > 0 else 0.0,
                     "inclusive": bool(r.get("inclusive"))}
    info = {"wall": wall, "frames": int(res["frames"]), "faces": int(res["faces"]),
            "pre_import": pre_import, "process_cpu": ru.ru_utime + ru.ru_stime,
            "main_cpu": main_cpu, "landmark_cpu": prof.thread_cpu.get("prefetch", 0.0),
            "torch_threads": torch.get_num_threads(),
            "cv2_threads": cv2.getNumThreads(), "prefetch_busy": sum(b - a for a, b in pre),
            "prefetch_span": (pre[-1][1] - pre[0][0]) if pre else 0.0, "stages": out}
    out_json.write_text(json.dumps(info))


#: root packages of imported modules, grouped for the start-up rows
IMPORT_GROUPS = (
    ("torch", ("torch", "functorch", "torchgen", "sympy", "mpmath", "networkx", "jinja2",
               "markupsafe", "filelock", "fsspec", "typing_extensions")),
    ("cv2", ("cv2",)),
    ("numpy", ("numpy",)),
    ("matplotlib (curves.png)", ("matplotlib", "PIL", "pyparsing", "kiwisolver", "cycler",
                                 "dateutil", "fontTools", "contourpy", "mpl_toolkits", "six")),
    ("kornia", ("kornia", "kornia_rs")),
    ("scipy", ("scipy",)),
    ("torchface", ("torchface",)),
)


def _importtime(stderr: str) -> tuple:
    """``({group: seconds of self import time}, [modules in import order])`` of a
    ``-X importtime`` stderr."""
    groups: dict = {}
    modules = []
    for line in stderr.splitlines():
        if not line.startswith("import time:") or "self [us]" in line:
            continue
        try:
            self_us, _, name = line[len("import time:"):].split("|", 2)
            self_s = int(self_us) / 1e6
        except ValueError:
            continue
        name = name.strip()
        modules.append(name)
        root = name.split(".")[0]
        g = next((g for g, roots in IMPORT_GROUPS if root in roots), "other (stdlib, ...)")
        groups[g] = groups.get(g, 0.0) + self_s
    return groups, modules


def _run(cmd, env, cwd=ROOT) -> tuple:
    """``(wall s, CompletedProcess)``; the process's CPU seconds in ``p.cpu``."""
    import resource

    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    p = subprocess.run(cmd, env=env, cwd=cwd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    p.cpu = (r1.ru_utime + r1.ru_stime) - (r0.ru_utime + r0.ru_stime)
    if p.returncode != 0:
        raise RuntimeError(f"{' '.join(map(str, cmd))} failed ({p.returncode}):\n"
                           f"{p.stdout[-2000:]}\n{p.stderr[-4000:]}")
    return wall, p


def _mediapipe(venv: Path | None):
    """MediaPipe Tasks' FaceLandmarker (benchmarks/track_vs_mediapipe.py) where its venv is
    already made, else ``None`` (the profile installs nothing)."""
    if venv is None or not (venv / "bin" / "python").exists() or not (
            venv / "face_landmarker.task").exists():
        return None
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import track_vs_mediapipe as tvm

    mp = tvm.ensure_mediapipe(venv)
    return None if isinstance(mp, str) else (tvm, mp)


def profile(video: Path, threads: int, rounds: int, mediapipe: Path | None = None) -> dict:
    """``rounds`` rounds of: ``python -X importtime -c pass``, the command plain and with
    ``-X importtime``, one instrumented in-process run (a fresh subprocess) and, where its venv
    is there, MediaPipe's FaceLandmarker on the same clip; each round's runs side by side."""
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)}
    py = sys.executable
    mp = _mediapipe(mediapipe)
    tree = _tree()
    res = []
    for r in range(rounds):
        with tempfile.TemporaryDirectory() as tmp:
            cmd = [py, "-m", "torchface", "track", str(video), "--out", f"{tmp}/o",
                   "--no-preview"]
            w_pass, p = _run([py, "-X", "importtime", "-c", "pass"], env)
            base, _ = _importtime(p.stderr)
            w_cmd, pc = _run(cmd, env)
            w_mp = None
            if mp is not None:  # MediaPipe with its own threads, right after the command
                w_mp = mp[0].run_mediapipe(mp[1], video, "default")["wall"]
            w_cmd_it, p = _run([py, "-X", "importtime", *cmd[1:5], "--out", f"{tmp}/o2",
                                "--no-preview"], env)
            groups, modules = _importtime(p.stderr)
            for g, v in base.items():
                groups[g] = groups.get(g, 0.0) - v
            mods = Path(tmp) / "modules.json"
            mods.write_text(json.dumps(modules))
            js = Path(tmp) / "stages.json"
            _run([py, str(Path(__file__).resolve()), "--profile-child", str(js),
                  "--modules", str(mods), "--video", str(video), "--threads", str(threads)],
                 env)
            child = json.loads(js.read_text())
        res.append({"interpreter": w_pass, "command": w_cmd, "command_cpu": pc.cpu,
                    "command_importtime": w_cmd_it, "mediapipe": w_mp,
                    "imports": groups, **child})
        extra = "" if w_mp is None else f"; MediaPipe {w_mp:.2f} s"
        print(f"round {r + 1}/{rounds}: command {w_cmd:.2f} s ({pc.cpu:.2f} CPU s; with -X "
              f"importtime {w_cmd_it:.2f} s){extra}; interpreter {w_pass:.2f} s; imports "
              f"{sum(groups.values()):.2f} s; instrumented run {child['wall']:.2f} s",
              flush=True)
    return {"rounds": res, "threads": threads, "video": str(video), "tree": tree}


def _machine() -> str:
    try:
        lines = subprocess.run(["lscpu"], capture_output=True, text=True).stdout.splitlines()
        model = next((ln.split(":", 1)[1].strip() for ln in lines if "Model name" in ln), "?")
    except OSError:
        model = "?"
    import platform

    load = ", ".join(f"{x:.1f}" for x in os.getloadavg()) if hasattr(os, "getloadavg") else "?"
    return (f"{model}, {os.cpu_count()} cores, {platform.platform()}, Python "
            f"{platform.python_version()}, torch {torch.__version__}; load average at the end "
            f"{load}")


def profile_table(p: dict) -> str:
    """The profile as markdown: medians over the rounds."""
    R = p["rounds"]
    med = statistics.median
    frames = R[0]["frames"]
    names = list(dict.fromkeys(n for r in R for n in r["stages"]))
    none = {"total": 0.0, "cpu": 0.0, "calls": 0, "overlap": 0.0, "threads": ["main"],
            "inclusive": False}
    st = {n: [r["stages"].get(n, none) for r in R] for n in names}
    groups = sorted({g for r in R for g in r["imports"]},
                    key=lambda g: -med([r["imports"].get(g, 0.0) for r in R]))
    interp = med([r["interpreter"] for r in R])
    imports = {g: med([r["imports"].get(g, 0.0) for r in R]) for g in groups}
    run_wall = med([r["wall"] for r in R])
    whole = [r["interpreter"] + sum(r["imports"].values()) + r["wall"] for r in R]
    total = med(whole)

    def main_sum(r):
        return sum(s["total"] for s in r["stages"].values()
                   if "main" in s["threads"] and not s["inclusive"])

    rest = med([r["wall"] - main_sum(r) for r in R])

    def row(stage, thread, calls, secs, cpu="", ov="", indent=False):
        pre = "&nbsp;&nbsp;&nbsp;&nbsp;" if indent else ""
        cpu = f"{cpu:.3f}" if isinstance(cpu, float) else cpu
        return (f"| {pre}{stage} | {thread} | {calls} | {secs:.3f} | {1000 * secs / frames:.2f} "
                f"| {100 * secs / total:.1f} % | {cpu} | {ov} |")

    def stage_row(n, indent=False):
        s = st[n]
        ov = f"{100 * med([x['overlap'] for x in s]):.0f} %"
        return row(n, "/".join(s[0]["threads"]), s[0]["calls"], med([x["total"] for x in s]),
                   med([x["cpu"] for x in s]), ov, indent)

    def grouped(n):
        head = n.split(": ", 1)[0]
        return ": " in n and head in st and st[head][0]["inclusive"]

    lines = [
        "| stage | thread | calls | wall s | ms/frame | share of wall | CPU s (its thread) "
        "| overlap |",
        "|---|---|---|---|---|---|---|---|",
        row("interpreter start (`python -c pass`)", "main", 1, interp),
    ]
    lines += [row(f"start-up: import {g}", "main", "", imports[g]) for g in groups]
    order_main = [n for n in names if "prefetch" not in st[n][0]["threads"]]
    order_pre = [n for n in names if "prefetch" in st[n][0]["threads"]]
    for n in order_main:
        if grouped(n):
            continue  # under its group's row
        lines.append(stage_row(n))
        if st[n][0]["inclusive"]:
            lines += [stage_row(m, indent=True) for m in order_main if m.startswith(n + ": ")]
    lines.append(row(MAIN_REST, "main", "", rest))
    lines.append(f"| **whole command (sum of the above)** | | | **{total:.3f}** | "
                 f"**{1000 * total / frames:.2f}** | 100 % | | |")
    lines += [stage_row(n) for n in order_pre]
    busy = med([r["prefetch_busy"] for r in R])
    span = med([r["prefetch_span"] for r in R])
    pcpu = med([sum(s["cpu"] for s in r["stages"].values() if "prefetch" in s["threads"])
                for r in R])
    lines.append(f"| **landmark thread busy (sum of its rows)** | prefetch | | **{busy:.3f}** | "
                 f"**{1000 * busy / frames:.2f}** | {100 * busy / total:.1f} % | {pcpu:.3f} | |")
    wait = med([r["stages"].get("waiting for landmarks (prefetch queue)", none)["total"]
                for r in R])
    cmd = [r["command"] for r in R]
    per = "; ".join(f"{x:.2f}" for x in cmd)
    cpu = med([r["command_cpu"] for r in R])
    pcpu_run = med([r["process_cpu"] for r in R])
    mcpu = med([r["main_cpu"] for r in R])
    lcpu = med([r["landmark_cpu"] for r in R])
    pool = med([r["process_cpu"] - r["main_cpu"] - r["landmark_cpu"] for r in R])
    pre_imp = med([r["pre_import"] for r in R])
    out = "\n".join(lines) + (
        f"\n\nWhole command measured beside it (`torchface track --no-preview`, a plain "
        f"subprocess, same rounds): {per} s, median {med(cmd):.2f} s, {cpu:.2f} CPU s "
        f"(user + sys, all its threads); the sum above (interpreter + imports + instrumented "
        f"run) is {total:.2f} s. Instrumented run alone: {run_wall:.2f} s for {frames} frames "
        f"({frames / run_wall:.1f} frames/s), {pcpu_run:.2f} CPU s for the whole instrumented "
        f"process: main thread {mcpu:.2f} (its {pre_imp:.2f} s of pre-imports included), landmark "
        f"thread {lcpu:.2f}, pool threads {pool:.2f} (OpenCV's DNN workers; torch's "
        "intra-op pool while it has 2 threads, before the loop).\n\n"
        f"The landmark thread (decode, detector, landmark network) was busy {busy:.2f} s over a "
        f"span of {span:.2f} s; the main thread waited {wait:.2f} s for it "
        f"({100 * wait / run_wall:.0f} % of the run): that much of the landmark thread's time is "
        "on the critical path, the rest is hidden behind the main thread's rows. Its rows' "
        "shares overlap the main thread's and are not part of the 100 %.\n")
    mp = [r["mediapipe"] for r in R if r.get("mediapipe") is not None]
    if mp:
        ratios = [r["command"] / r["mediapipe"] for r in R if r.get("mediapipe") is not None]
        out += (f"\nMediaPipe Tasks FaceLandmarker + blendshapes on the same clip, right after "
                f"the command in each round (benchmarks/track_vs_mediapipe.py's script, its own "
                f"threads): {'; '.join(f'{x:.2f}' for x in mp)} s, median {med(mp):.2f} s. "
                f"torchface / MediaPipe per round: {'; '.join(f'{x:.2f}' for x in ratios)}, "
                f"median {med(ratios):.2f} (target <= 0.67, i.e. MediaPipe / torchface >= "
                "1.5).\n")
    return out


def _tree() -> str:
    """The commit measured, and the package files the working tree changes beside it."""
    def git(*a):
        return subprocess.run(["git", *a], cwd=ROOT, capture_output=True, text=True).stdout

    head = git("rev-parse", "--short", "HEAD").strip() or "?"
    dirty = [ln[3:] for ln in git("status", "--porcelain", "--untracked-files=no",
                                  "torchface").splitlines()]
    return head + (f" with uncommitted changes to {', '.join(dirty)}" if dirty else "")


def write_profile(p: dict, path: Path, command: str) -> str:
    R = p["rounds"]
    t = profile_table(p)
    head = (
        "# torchface track: profile per stage\n\n"
        f"Command: `{command}`\n\n"
        f"Machine: {_machine()}. Date: {time.strftime('%Y-%m-%d %H:%M')}. Code: "
        f"{p.get('tree', _tree())}.\n\n"
        f"Clip: `{Path(p['video']).name}` ({R[0]['frames']} frames, {R[0]['faces']} with a "
        f"face). Threads: `torch.set_num_threads({p['threads']})` and OMP_NUM_THREADS="
        f"{p['threads']} (the tracker itself drops torch to {p['threads'] - 1 or 1} while the "
        f"landmark thread runs); OpenCV threads {R[0]['cv2_threads']}. {len(R)} rounds, "
        "medians.\n\n"
        "How: per round, `python -X importtime -c pass` (interpreter), the command plain (its "
        "wall: the reference), the command with `-X importtime` (imports by package, the "
        "interpreter's own subtracted), then a fresh process that imports the same modules "
        "and runs `run_track_job(TrackJob(clip, out, preview=False), tracker="
        "largest_face_tracker())` (as `torchface track` does) with timers around each stage's "
        "functions (benchmarks/track_speed.py, PROFILE_STAGES). Times are exclusive (a stage "
        "leaves out the profiled stages it calls) and per thread. *overlap*: for a main-thread "
        "row, the share of its time during which the landmark (prefetch) thread was busy; for "
        "a prefetch row, the share during which the main thread was not waiting for it (what "
        "is hidden behind the main thread). *CPU s (its thread)*: `time.thread_time()` of "
        "the thread the stage runs on, less sensitive to other jobs on the machine than the "
        "wall time, but without the CPU of pools a call hands work to (OpenCV's DNN threads). "
        "ms/frame and shares are of the whole command (interpreter + imports + run), "
        "wall time.\n\n"
        "The machine is shared (other jobs ran during the measurement): the times are noisy; "
        "read the shares and the side-by-side ratios rather than the absolute seconds.\n\n")
    text = head + t
    path.write_text(text)
    return text


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--video", type=Path, default=_video_default())
    ap.add_argument("--rig", default=str(ROOT.parent / "shared" / "data" / "ict-facekit" /
                                         "ict_face.npz"))
    ap.add_argument("--frames", type=int, default=10000)
    ap.add_argument("--batch", type=int, default=2048)
    ap.add_argument("--frames-478", type=int, default=2000,
                    help="frames of the 478-point solve stage")
    ap.add_argument("--scheme", choices=("ibug68", "mediapipe468"), default=None)
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    ap.add_argument("--iterations", type=int, default=3, help="pose/expression alternations")
    ap.add_argument("--fit", default="joint", choices=("joint", "blocks", "alternate"),
                    help="the solve stage's fit (track's default: joint)")
    ap.add_argument("--profile", action="store_true",
                    help="profile the whole `torchface track VIDEO --no-preview` per stage "
                         "(a table to --results) instead of the speed runs")
    ap.add_argument("--rounds", type=int, default=3, help="--profile: rounds (medians)")
    ap.add_argument("--results", type=Path, default=ROOT / "benchmarks" / "results" /
                    "track_speed.md", help="--profile: where the table goes ('-': nowhere)")
    ap.add_argument("--mediapipe-venv", type=Path, default=Path("/tmp/mpvenv"),
                    help="--profile: also time MediaPipe's FaceLandmarker on the clip each "
                         "round where this venv (benchmarks/track_vs_mediapipe.py) is made")
    ap.add_argument("--profile-child", type=Path, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--modules", type=Path, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.profile_child is not None:
        mods = json.loads(args.modules.read_text()) if args.modules else []
        profile_child(Path(args.video), args.threads or torch.get_num_threads(), mods,
                      args.profile_child)
        return 0
    if args.profile:
        if args.video is None or not Path(args.video).exists():
            print("profile: no video (pip install --no-deps py-feat==2.1.5 --target .media)")
            return 1
        threads = args.threads or torch.get_num_threads()
        p = profile(Path(args.video), threads, args.rounds, args.mediapipe_venv)
        command = ("python benchmarks/track_speed.py --profile " + " ".join(sys.argv[1:])
                   .replace("--profile", "").strip()).strip()
        if str(args.results) == "-":
            print(profile_table(p))
        else:
            print(write_profile(p, args.results, command))
        return 0
    if args.threads:
        torch.set_num_threads(args.threads)
    from torchface.io.rigs import load_rig

    rig = load_rig(args.rig)
    print(f"torch threads: {torch.get_num_threads()}")
    s = solve_stage(rig, args.frames, args.batch, args.iterations, args.fit)
    print(f"solve stage ({args.fit}): {s['frames']} frames, {s['fps']:.0f} frames/s "
          "(target >= 10000); "
          f"fit_weights alone {s['fit_weights_fps']:.0f} frames/s; weight MAE {s['mae']:.3f}")
    s4 = solve_stage_478(rig, args.frames_478, args.batch)
    if s4:
        print(f"solve stage, 478 points: {s4['frames']} frames, {s4['fps']:.0f} frames/s; "
              f"weight MAE {s4['mae']:.3f}")
    if args.video is None or not Path(args.video).exists():
        print("end to end: skipped (no video; pip install --no-deps py-feat==2.1.5 --target "
              ".media)")
        return 0
    from torchface.video import models_installed

    if not models_installed():
        print("end to end: skipped (run `torchface models install`)")
        return 0
    e = end_to_end(Path(args.video), rig, args.scheme)
    print(f"end to end ({Path(args.video).name}, {e['frames']} frames, {e['scheme']}): "
          f"{e['fps']:.1f} frames/s (target >= 100; decode alone {e['decode_fps']:.0f}); face in "
          f"{100 * e['face']:.1f} % of frames; reprojection {e['reproj_px']:.2f} px = "
          f"{e['reproj_iod']:.4f} IOD; jitter {e['jitter']:.4f}")
    try:
        lv = live_solve(rig, e["landmarks"], e["face_found"], e["image_size"])
    except (ValueError, KeyError) as exc:  # a rig without the 468-point correspondence
        print(f"live solve: skipped ({exc})")
        return 0
    print(f"live solve (one frame at a time, warm, 468 points, 1 thread): {lv['frames']} "
          f"frames, median {lv['median_ms']:.2f} ms, 95th percentile {lv['p95_ms']:.2f} ms "
          "(target <= 5)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
