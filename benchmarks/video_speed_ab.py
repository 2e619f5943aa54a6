"""Video tracking speed of two checkouts side by side, in one run: the solve on the
known-truth takes' landmarks and the whole ``torchface track`` command on a real clip.

Each checkout runs in its own subprocess (``PYTHONPATH=CHECKOUT``), alternating, best of
``--repeat``:

* **solve**: :func:`torchface.track` on the detector's landmarks of the known-truth takes
  (``benchmarks/track_known_truth.py --workdir DIR`` keeps them as ``take*_auto.landmarks.npz``),
  ICT face rig, defaults; milliseconds per frame, calibration included, 1 torch thread;
* **command**: ``python -m torchface track CLIP --rig ict_face.npz --out TMP --no-preview``,
  wall seconds (interpreter start and exports included), torch's default threads.

    python benchmarks/video_speed_ab.py --baseline ../old-checkout --workdir /tmp/acc_kt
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

ROOT = Path(__file__).resolve().parents[1]
RIG = ROOT.parent / "shared" / "data" / "ict-facekit" / "ict_face.npz"
CLIP = ROOT / ".media" / "feat" / "tests" / "data" / "WolfgangLanger_Pexels.mp4"

SOLVE = r"""
import json, sys, timeit, torch
torch.set_num_threads(1)
from torchface import load_rig
from torchface.video import read_landmarks
from torchface.video.tracking.tracker import track
rig = load_rig(sys.argv[1])
out = {}
for path in sys.argv[2:]:
    lt = read_landmarks(path)
    track(lt, rig)  # warm-up (caches)
    best = min(timeit.repeat(lambda: track(lt, rig), number=1, repeat=2))
    out[path] = 1e3 * best / len(lt)
print(json.dumps(out))
"""


def _env(tree: Path) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(tree) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def solve_ms(tree: Path, files: list) -> dict:
    # cwd: the checkout (python puts the working directory first on sys.path)
    proc = subprocess.run([sys.executable, "-c", SOLVE, str(RIG), *map(str, files)],
                          env=_env(tree), cwd=tree, capture_output=True, text=True, check=True)
    return json.loads(proc.stdout.strip().splitlines()[-1])


def command_s(tree: Path) -> float:
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "torchface", "track", str(CLIP), "--rig", str(RIG),
                        "--out", tmp, "--no-preview"], env=_env(tree), cwd=tree, check=True,
                       capture_output=True)
        return time.perf_counter() - t0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", type=Path, required=True, help="the other checkout")
    ap.add_argument("--workdir", type=Path, required=True, help="the known-truth takes")
    ap.add_argument("--repeat", type=int, default=2)
    args = ap.parse_args()
    files = sorted(args.workdir.glob("take*_auto.landmarks.npz"))
    if not files:
        print(f"no take*_auto.landmarks.npz in {args.workdir}: run track_known_truth.py "
              "--workdir first")
        return 1
    trees = {"baseline": args.baseline.resolve(), "this": ROOT}
    solve = {k: {} for k in trees}
    cmd = {k: float("inf") for k in trees}
    for _ in range(args.repeat):
        for name, tree in trees.items():
            for f, ms in solve_ms(tree, files).items():
                solve[name][f] = min(solve[name].get(f, float("inf")), ms)
            if CLIP.exists():
                cmd[name] = min(cmd[name], command_s(tree))
    print("| | baseline | this | ratio |")
    print("| --- | --- | --- | --- |")
    for f in map(str, files):
        a, b = solve["baseline"][f], solve["this"][f]
        print(f"| solve, {Path(f).name} (ms a frame, 1 thread) | {a:.2f} | {b:.2f} | "
              f"{a / b:.2f}x |")
    if CLIP.exists():
        a, b = cmd["baseline"], cmd["this"]
        print(f"| `torchface track {CLIP.name} --no-preview` (s) | {a:.2f} | {b:.2f} | "
              f"{a / b:.2f}x |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
