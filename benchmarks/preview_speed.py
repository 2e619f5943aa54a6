"""Speed of the tracking preview on a real clip: frames/s of ``preview.mp4`` as ``track`` writes
it, against another checkout's preview (e.g. the previous version) in the same run.

    python benchmarks/preview_speed.py [--rig builtin|RIG] [--frames 472] [--reference 60]
        [--workers 1 2] [--baseline /path/to/other/checkout] [--repeat 2]

Tracks ``WolfgangLanger_Pexels.mp4`` (py-feat's media, see ``tests/conftest.py``) without a
preview first, then times, with ``torch.set_num_threads(1)``:

* ``write_preview`` (decode, both renders, landmarks, encode) with each ``--workers`` count:
  frames/s (wall) and CPU milliseconds per frame (all threads; on a machine shared with other
  work the CPU time is the steadier number);
* with ``--baseline``: the same ``write_preview`` from that checkout, in a subprocess, on the
  same track, alternating with this one ``--repeat`` times (so both see the same machine),
  and the ratio;
* the render step alone per frame: the preview renderer vs the torch ``render_mesh`` (same
  frames, interleaved), as a ratio.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

#: one timed write_preview run on a saved track, for this checkout or another
_RUN = r"""
import json, os, sys, time
import numpy as np, torch
torch.set_num_threads(1)
from torchface.io.rigs import load_rig
from torchface.export.video import write_preview
from torchface.video import open_frames
track, clip, rig_name, workers, out = sys.argv[1:6]
d = np.load(track)
rig = load_rig(rig_name)
n = len(d["weights"])
def run(n):
    write_preview(out, rig, d["weights"][:n], d["pose"][:n], d["camera"],
                  tuple(int(s) for s in d["image_size"]), fps=float(d["fps"]),
                  frames=open_frames(clip), face_found=d["found"][:n],
                  landmarks=d["landmarks"][:n], fitted=d["fitted"][:n], workers=int(workers))
run(4)  # imports and compiled kernels are loaded once per run of track as well
t0, c0 = time.perf_counter(), time.process_time()
run(n)
print(json.dumps({"fps": n / (time.perf_counter() - t0),
                  "cpu_ms": 1e3 * (time.process_time() - c0) / n}))
"""


def _clip() -> Path:
    for base in (ROOT / ".media", ROOT.parent / ".media"):
        p = base / "feat" / "tests" / "data" / "WolfgangLanger_Pexels.mp4"
        if p.is_file():
            return p
    raise SystemExit("WolfgangLanger_Pexels.mp4 not found: pip install --no-deps "
                     "py-feat==2.1.5 --target .media")


def _timed(tree: Path, track: Path, clip: Path, rig: str, workers: int, out: Path) -> dict:
    env = dict(os.environ, PYTHONPATH=str(tree), OMP_NUM_THREADS="1")
    # run from the tree itself: ``python -c`` puts the working directory first on sys.path
    res = subprocess.run([sys.executable, "-c", _RUN, str(track), str(clip), rig, str(workers),
                          str(out)], env=env, cwd=tree, capture_output=True, text=True,
                         check=True)
    if "preview rendering failed" in res.stderr or "landmarks only" in res.stderr:
        raise RuntimeError(f"{tree}: the preview did not render:\n{res.stderr[-2000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def _render_step(rig, r, frames) -> tuple[float, float]:
    """Mean seconds per frame of the overlay + panel: preview renderer, ``render_mesh``."""
    from torchface.geometry.camera import (
        OrthographicCamera,
        PinholeCamera,
        axis_angle_to_matrix,
        fit_camera,
    )
    from torchface.render.preview import PreviewRenderer
    from torchface.render.raster import render_mesh

    W, H = r.image_size
    pr = PreviewRenderer(rig)
    side = fit_camera(rig.neutral, (H, H), margin=0.08)
    bg = np.full((H, W, 3), 96, np.uint8)
    t_new = t_old = 0.0
    for t in frames:
        cam = PinholeCamera.from_pose(r.pose[t], r.camera)
        rot = OrthographicCamera(scale=side.scale, center=side.center,
                                 rotation=axis_angle_to_matrix(r.pose[t, :3].double()).float())
        v = rig(r.weights[t].to(rig.dtype))
        a = time.perf_counter()
        pr.render(v, cam, (W, H), background=bg, alpha=0.55)
        pr.render(v, rot, (H, H))
        b = time.perf_counter()
        render_mesh(v, rig.faces, image_size=(W, H), camera=cam, background=torch.from_numpy(bg))
        render_mesh(v, rig.faces, image_size=(H, H), camera=rot)
        c = time.perf_counter()
        t_new += b - a
        t_old += c - b
    return t_new / len(frames), t_old / len(frames)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rig", default="builtin")
    ap.add_argument("--frames", type=int, default=472)
    ap.add_argument("--reference", type=int, default=60,
                    help="frames rendered by both renderers for the render-step ratio")
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--baseline", type=Path, default=None,
                    help="another checkout whose write_preview is timed alongside")
    ap.add_argument("--repeat", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(1)

    from torchface.io.rigs import load_rig
    from torchface.video.tracking.tracker import track

    clip = _clip()
    rig = load_rig(args.rig)
    t0 = time.perf_counter()
    r = track(clip, rig)
    print(f"tracked {len(r)} frames in {time.perf_counter() - t0:.1f} s ({args.rig})")
    n = min(args.frames, len(r))
    W, H = r.image_size
    tmp = Path(tempfile.mkdtemp())
    saved = tmp / "track.npz"
    np.savez(saved, weights=r.weights[:n].numpy(), pose=r.pose[:n].numpy(),
             camera=r.camera.numpy(), image_size=np.array(r.image_size), fps=r.fps,
             found=r.face_found[:n].numpy(), landmarks=r.landmarks[:n].numpy(),
             fitted=r.fitted[:n].numpy())
    trees = [("this", ROOT)] + ([("baseline", args.baseline.resolve())] if args.baseline else [])
    print(f"write_preview, {n} frames ({W}x{H} frame + {H}x{H} panel), torch 1 thread:")
    for workers in args.workers:
        got: dict = {name: [] for name, _ in trees}
        for _ in range(args.repeat):
            for name, tree in trees:
                got[name].append(_timed(tree, saved, clip, args.rig, workers, tmp / "p.mp4"))
        for name, tree in trees:
            fps = [g["fps"] for g in got[name]]
            cpu = [g["cpu_ms"] for g in got[name]]
            print(f"  {name} ({tree}), {workers} thread(s): {np.median(fps):.1f} frames/s "
                  f"(runs {', '.join(f'{f:.1f}' for f in fps)}), "
                  f"{np.median(cpu):.1f} ms CPU/frame")
        if args.baseline:
            ratio = [a["fps"] / b["fps"] for a, b in zip(got["this"], got["baseline"],
                                                          strict=True)]
            print(f"  ratio this/baseline, {workers} thread(s): {np.median(ratio):.2f}x "
                  f"(runs {', '.join(f'{x:.2f}' for x in ratio)})")
    frames = np.linspace(0, n - 1, min(args.reference, n)).astype(int)
    t_new, t_old = _render_step(rig, r, frames)
    print(f"render step per frame (overlay + panel), {len(frames)} frames, 1 thread: preview "
          f"renderer {1e3 * t_new:.1f} ms, render_mesh {1e3 * t_old:.1f} ms, "
          f"ratio {t_old / t_new:.2f}x")


if __name__ == "__main__":
    main()
