"""A still face against a moving one: ``track`` on 68-point landmark tracks, with the box-QP's
counters.

Two known-truth landmark tracks of the ICT face rig (``torchface.load_rig("ict")``), 68 iBUG
points through a 1280 x 720 pinhole camera, fixed seeds:

* ``still``: the rig's neutral, no expression, the head still at tz = -60 cm, 0.5 px of
  Gaussian detector jitter (the case the issue found slowest: weights that hover at the bound);
* ``moving``: the known weight bumps and head motion of ``tests/test_sequence.truth_curves``
  (8 shapes, head turning, tz = -60 +/- 5 cm), 0.5 px of jitter.

Each is tracked with :func:`torchface.video.tracking.tracker.track` defaults on one torch
thread (calibration, neutral, fit, smoothing; the landmarks in memory, no file I/O), timed,
and counted through wrappers around the box-QP solver's internals (no change to them):

* ``qp calls`` / ``qp rows``: :func:`~torchface.core.solvers.solve_box_qp` calls and the frames
  they held (one per Gauss-Newton round of each batch);
* ``pivots``: block-principal-pivoting iterations (calls of the free-set solve) and
  ``pivot rows``: the frames those held (a frame's pivoting iterations, summed);
* ``spd solves``: batched Cholesky solves of free-set blocks (one per size bucket and pivoting
  iteration), ``spd rows`` the blocks in them;
* ``gn rounds`` / ``gn rows``: Gauss-Newton steps (``SequenceSolver._gn_step`` calls, or
  ``_weight_qp`` in a checkout without it) and the frames they stepped.

Also: the weight MAE against the truth (all shapes and the 8 active ones), and the ratio of
the two tracks' times (paired: one process, alternating, ``--rounds`` rounds), as wall time and
as the process's CPU time (``time.process_time``; one torch thread, so on a machine shared with
other jobs it is the steadier of the two).

    python benchmarks/still_face.py [--frames 1000] [--rounds 1] [--focal F] [--out FILE.md]
"""

from __future__ import annotations

import argparse
import contextlib
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "video"))  # test_sequence: the known-truth curves

COUNTERS = ("qp calls", "qp rows", "pivots", "pivot rows", "spd solves", "spd rows",
            "gn rounds", "gn rows")


def make_tracks(rig, T: int) -> dict:
    """``name -> (LandmarkTrack, true weights (T, N))`` for the still and the moving face."""
    from test_sequence import truth_curves  # known weight bumps, a turning head, tz ~ -60 cm

    from torchface.synthetic import synthesize_landmarks

    still_pose = np.zeros((T, 6))
    still_pose[:, 5] = -60.0
    out = {}
    for name, (W, pose) in {"still": (np.zeros((T, rig.num_shapes)), still_pose),
                            "moving": truth_curves(rig, T)}.items():
        out[name] = (synthesize_landmarks(rig, W, pose, noise_px=0.5, seed=0), W)
    return out


@contextlib.contextmanager
def counting():
    """Count the box-QP's and the Gauss-Newton's work (wrappers; the solvers unchanged)."""
    import torchface.core.solvers as S
    from torchface.video.fitting.solver import SequenceSolver

    c = dict.fromkeys(COUNTERS, 0)
    # the Gauss-Newton step: _gn_step, or _weight_qp in checkouts before it
    step_name = "_gn_step" if hasattr(SequenceSolver, "_gn_step") else "_weight_qp"
    saved = S._free_solve, S._spd_solve, S.solve_box_qp, getattr(SequenceSolver, step_name)

    def free_solve(Q, rhs, free, *args):
        c["pivots"] += 1
        c["pivot rows"] += rhs.shape[0]
        return saved[0](Q, rhs, free, *args)

    def spd_solve(A, b):
        c["spd solves"] += 1
        c["spd rows"] += b.shape[0]
        return saved[1](A, b)

    def box_qp(Q, q, *a, **k):
        c["qp calls"] += 1
        c["qp rows"] += q.shape[0] if q.ndim == 2 else 1
        return saved[2](Q, q, *a, **k)

    def gn_step(self, uv, *a, **k):
        c["gn rounds"] += 1
        c["gn rows"] += uv.shape[0]
        return saved[3](self, uv, *a, **k)

    S._free_solve, S._spd_solve, S.solve_box_qp = free_solve, spd_solve, box_qp
    setattr(SequenceSolver, step_name, gn_step)
    try:
        yield c
    finally:
        S._free_solve, S._spd_solve, S.solve_box_qp = saved[:3]
        setattr(SequenceSolver, step_name, saved[3])


def run_one(rig, lt, W, count: bool, focal=None) -> dict:
    from test_sequence import ACTIVE

    from torchface.video.tracking.tracker import track

    ctx = counting() if count else contextlib.nullcontext(None)
    with ctx as c:
        t0, c0 = time.perf_counter(), time.process_time()
        res = track(lt, rig, focal=focal)
        dt, ct = time.perf_counter() - t0, time.process_time() - c0
    w = res.weights.double().numpy()
    act = [rig.index(n) for n in ACTIVE]
    out = {"s": dt, "cpu": ct, "fps": len(w) / dt, "mae": float(np.abs(w - W).mean()),
           "mae_active": float(np.abs(w - W)[:, act].mean()), "weights": w}
    if c is not None:
        out.update(c)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=1000)
    ap.add_argument("--rounds", type=int, default=1, help="timed rounds (alternating)")
    ap.add_argument("--focal", type=float, help="give track this focal length (pixels; default: "
                    "estimated, as track does): 640 is a face near a wide-angle camera")
    ap.add_argument("--out", type=Path, help="also write the tables here (Markdown)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)

    import torchface

    rig = torchface.load_rig("ict")
    tracks = make_tracks(rig, args.frames)
    counted = {name: run_one(rig, lt, W, True, args.focal) for name, (lt, W) in tracks.items()}
    times: dict[str, list] = {name: [] for name in tracks}
    cpu: dict[str, list] = {name: [] for name in tracks}
    for _ in range(args.rounds):
        for name, (lt, W) in tracks.items():
            r = run_one(rig, lt, W, False, args.focal)
            times[name].append(r["s"])
            cpu[name].append(r["cpu"])
    lines = [f"`{' '.join(['python', 'benchmarks/still_face.py', *(argv or sys.argv[1:])])}`: "
             f"{args.frames} frames, 68 points, ICT rig, `track` defaults"
             f"{'' if args.focal is None else f' but focal={args.focal:g}'}, 1 torch thread, "
             f"torch {torch.__version__}.", "",
             "| track | " + " | ".join(COUNTERS) + " | MAE (all) | MAE (active) |",
             "|---" * (len(COUNTERS) + 3) + "|"]
    for name, r in counted.items():
        lines.append(f"| {name} | " + " | ".join(str(r[k]) for k in COUNTERS)
                     + f" | {r['mae']:.4f} | {r['mae_active']:.4f} |")
    lines += ["", "| track | wall s per run (uncounted) | median wall s | frames/s (wall) | "
              "CPU s per run | frames/s (CPU) |", "|---|---|---|---|---|---|"]
    med, medc = {}, {}
    for name, ts in times.items():
        med[name], medc[name] = statistics.median(ts), statistics.median(cpu[name])
        lines.append(f"| {name} | {', '.join(f'{t:.2f}' for t in ts)} | {med[name]:.2f} | "
                     f"{args.frames / med[name]:.0f} | {', '.join(f'{t:.2f}' for t in cpu[name])} | "
                     f"{args.frames / medc[name]:.0f} |")
    lines += ["", f"still / moving time: {med['still'] / med['moving']:.2f} (wall), "
              f"{medc['still'] / medc['moving']:.2f} (CPU)"]
    text = "\n".join(lines)
    print(text)
    if args.out:
        args.out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
