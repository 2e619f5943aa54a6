"""Batch throughput: clips per minute with 1 and 2 workers, on the local pool and on Ray.

The clips are ``--clips`` copies of a real video (default py-feat's ``single_face.mp4``, 72
frames, 640 x 360), each in its own folder so that each is its own clip, tracked by
``torchface batch --no-preview`` with the ICT FaceKit rig (or ``--rig``). For every engine and
worker count the whole command is timed, from the call to the last clip written, worker
start-up (spawn, imports, models, rig) included; Ray's own start (``ray.init``) is left out,
as a cluster is started once for many batches. The configurations run interleaved,
``--repeats`` times, and the best time of each is kept. Reported: clips per minute, the mean
seconds a worker spent on a clip (it grows when workers compete for cores), and the scaling
ratio (clips/min with 2 workers over 1; the target is >= 1.6).

    python benchmarks/batch_speed.py [--video PATH] [--rig PATH] [--clips 8] [--repeats 1]
        [--engines local,ray] [--out benchmarks/results/batch_speed.md]
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import io
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
# Ray's workers import torchface too: this checkout, where it is not installed
os.environ["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH"))
                                           if p)


def _defaults():
    video = ROOT / ".media" / "feat" / "tests" / "data" / "single_face.mp4"
    rig = ROOT.parent / "shared" / "data" / "ict-facekit" / "ict_face.npz"
    return (video if video.exists() else None), (rig if rig.exists() else "builtin")


class _Stamps(io.StringIO):
    """The command's stdout, with the time each per-clip line ("[k/n] id: ...") came."""

    def __init__(self):
        super().__init__()
        self.times: list[float] = []

    def write(self, text):
        if text.startswith("["):
            self.times.append(time.perf_counter())
        return super().write(text)


def one_batch(clips_dir: Path, rig, engine: str, workers: int, tmp: Path) -> dict:
    from torchface.cli import main

    out = tmp / f"out-{engine}-{workers}-{time.monotonic_ns()}"
    argv = ["batch", str(clips_dir), "--rig", str(rig), "--out", str(out), "--no-preview",
            "--engine", engine, "--workers", str(workers)]
    stamps = _Stamps()
    with contextlib.redirect_stdout(stamps):
        t0 = time.perf_counter()
        code = main(argv)
        wall = time.perf_counter() - t0
    t = stamps.times
    # steady state: the clips after each worker's first, over the time they took
    steady = (len(t) - workers) / (t[-1] - t[workers - 1]) if len(t) > workers else float("nan")
    with open(out / "summary.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    shutil.rmtree(out, ignore_errors=True)
    done = [r for r in rows if r["status"] == "done"]
    if code != 0 or len(done) != len(rows):
        raise RuntimeError(f"{engine} x{workers}: {[(r['id'], r['reason']) for r in rows]}")
    return {"wall": wall, "clips": len(rows), "clip_s": sum(float(r["seconds"]) for r in done)
            / len(done), "frames": sum(int(r["frames"]) for r in done),
            "steady": 60 * steady}


def main() -> int:
    video, rig = _defaults()
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--video", type=Path, default=video)
    ap.add_argument("--rig", default=rig)
    ap.add_argument("--clips", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--engines", default="local,ray")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" /
                    "batch_speed.md")
    a = ap.parse_args()
    if a.video is None or not Path(a.video).exists():
        print("no video: pass --video (py-feat's media: pip install --no-deps py-feat==2.1.5 "
              "--target .media)", file=sys.stderr)
        return 2
    engines = [e for e in a.engines.split(",") if e]
    if "ray" in engines:
        try:
            import ray
        except ImportError:
            print('ray not installed (pip install "torchface[ray]"): local engine only',
                  file=sys.stderr)
            engines = [e for e in engines if e != "ray"]

    load0 = os.getloadavg()
    best: dict = {}
    with tempfile.TemporaryDirectory() as tmp_:
        tmp = Path(tmp_)
        clips_dir = tmp / "clips"
        for k in range(a.clips):
            (clips_dir / f"c{k:02d}").mkdir(parents=True)
            shutil.copy(a.video, clips_dir / f"c{k:02d}" / Path(a.video).name)
        for rep in range(a.repeats):
            for engine in engines:
                for workers in (1, 2):
                    if engine == "ray":
                        import logging

                        ray.init(address="local", num_cpus=workers, include_dashboard=False,
                                 log_to_driver=False, logging_level=logging.WARNING)
                    try:
                        r = one_batch(clips_dir, a.rig, engine, workers, tmp)
                    finally:
                        if engine == "ray":
                            ray.shutdown()
                    print(f"[{rep + 1}/{a.repeats}] {engine} x{workers}: {r['wall']:.1f} s, "
                          f"{60 * r['clips'] / r['wall']:.1f} clips/min, steady "
                          f"{r['steady']:.1f} clips/min, {r['clip_s']:.2f} s a clip in a "
                          "worker", flush=True)
                    key = (engine, workers)
                    if key not in best or r["wall"] < best[key]["wall"]:
                        best[key] = r
    load1 = os.getloadavg()

    lines = [
        "# Batch throughput (`benchmarks/batch_speed.py`)",
        "",
        f"`python benchmarks/batch_speed.py --clips {a.clips} --repeats {a.repeats}`: "
        f"{a.clips} copies of `{Path(a.video).name}` "
        f"({best[next(iter(best))]['frames'] // a.clips} frames each), rig "
        f"`{Path(str(a.rig)).name}`, `torchface batch --no-preview`; torch {_torch()}, "
        f"Python {platform.python_version()}, {os.cpu_count()} CPUs, load average "
        f"{load0[0]:.1f} before and {load1[0]:.1f} after.",
        "",
        "| engine | workers | seconds | clips/min | scaling | steady clips/min | scaling "
        "| s a clip in a worker |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for engine in engines:
        cpm = {w: 60 * best[(engine, w)]["clips"] / best[(engine, w)]["wall"] for w in (1, 2)}
        st = {w: best[(engine, w)]["steady"] for w in (1, 2)}
        for w in (1, 2):
            r = best[(engine, w)]
            ratio = f"{cpm[2] / cpm[1]:.2f}x" if w == 2 else ""
            sratio = f"{st[2] / st[1]:.2f}x" if w == 2 else ""
            lines.append(f"| {engine} | {w} | {r['wall']:.1f} | {cpm[w]:.1f} | {ratio} | "
                         f"{st[w]:.1f} | {sratio} | {r['clip_s']:.2f} |")
    lines += ["", "seconds and clips/min: the whole command, worker start-up (imports, models, "
              "rig) included, `ray.init` not. Steady: the clips after each worker's first over "
              "the time between their results, the rate a long batch runs at. Scaling: 2 "
              f"workers over 1 (target >= 1.6x). Best of {a.repeats} (by whole-command time). "
              "The seconds a clip takes inside a worker rise with 2 workers when the cores are "
              "shared with other work: on a loaded machine the scaling is underestimated."]
    text = "\n".join(lines) + "\n"
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(text)
    print(text)
    return 0


def _torch() -> str:
    import torch

    return torch.__version__


if __name__ == "__main__":
    sys.exit(main())
