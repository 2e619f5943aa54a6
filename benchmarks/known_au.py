"""Known-AU recovery: the paper's first experiment, on a real rig.

300 random expressions of 1 to 6 shapes with weights in [0.2, 1]; Gaussian noise of 0.05 (rig
units: cm for ICT) on every vertex; "twists": 5 % of the vertices offset by 0.3 in random
directions. Weights are recovered with eq (9) on the full mesh and on the 68 landmark vertices;
a weight counts as active above 0.05. Reported: support precision / recall / F1 and weight MAE,

* at gamma = 0,
* at the gamma Algorithm 1 suggests per sketch (least e_rms on the *full* sketch; on the full
  mesh that is always gamma = 0, see docs/method.md),
* for a grid of lambda values (how the default lambda was chosen).

Usage::

    python benchmarks/known_au.py [--rig ../shared/data/ict-facekit/ict_face.npz | builtin]
        [--count 300] [--seed 0]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from torchface import (  # noqa: E402
    default_lambda,
    fit_weights,
    load_rig,
    sweep_gamma,
)
from torchface.core.fit import system  # noqa: E402
from torchface.synthetic import known_au_sketches  # noqa: E402


def scores(w, W, thresh=0.05):
    act, true = w > thresh, W > thresh
    tp = (act & true).sum().item()
    p = tp / max(act.sum().item(), 1)
    r = tp / max(true.sum().item(), 1)
    f1 = 2 * p * r / max(p + r, 1e-12)
    return p, r, f1, (w - W).abs().mean().item()


def full_rms(rig, weights, sketch):
    """e_rms of rig(W) against the full sketch, through the Gram matrix (no meshes built).

    weights (B, G, N), sketch (B, V, 3) -> (B, G).
    """
    return system(rig).fit_rms(weights, sketch)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    default_rig = Path(__file__).resolve().parents[2] / "shared/data/ict-facekit/ict_face.npz"
    ap.add_argument("--rig", default=str(default_rig))
    ap.add_argument("--count", type=int, default=300)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--lams", default="0.001,0.003,0.01,0.03,0.1")
    args = ap.parse_args(argv)

    rig = load_rig(args.rig)
    W, S = known_au_sketches(rig, args.count, seed=args.seed)
    lm = rig.landmarks["ibug68"]
    gammas = torch.arange(0, 101, dtype=torch.float64)
    print(f"rig {args.rig}: {rig.num_vertices} vertices, {rig.num_shapes} shapes, units {rig.units}")
    print(f"{args.count} sketches, seed {args.seed}; active above 0.05\n")
    print("| vertices | lambda | gamma | precision | recall | F1 | MAE | time/sketch |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    lams = sorted(float(x) for x in args.lams.split(",")) + [None]
    for where, verts in (("full mesh", None), ("68 landmarks", lm)):
        for lam in lams:
            t = time.perf_counter()
            w0 = fit_weights(rig, S if verts is None else S[:, verts], lam=lam, vertex_ids=verts)
            dt = (time.perf_counter() - t) / args.count
            p, r, f1, mae = scores(w0, W)
            n = rig.num_vertices if verts is None else len(verts)
            mark = f"default ({default_lambda(n):.4f})" if lam is None else f"{lam:g}"
            print(f"| {where} | {mark} | 0 | {p:.3f} | {r:.3f} | {f1:.3f} | {mae:.4f} | {dt * 1e3:.2f} ms |")
            if verts is None:
                continue
            # Algorithm 1's suggestion: the gamma of least e_rms against the full sketch
            t = time.perf_counter()
            res = sweep_gamma(rig, S[:, verts], gammas, lam=lam, vertex_ids=verts)
            rms = full_rms(rig, res.weights, S)
            best = rms.argmin(-1)
            wb = res.weights[torch.arange(args.count), best].float()
            dt = (time.perf_counter() - t) / args.count
            p, r, f1, mae = scores(wb, W)
            med = gammas[best].median().item()
            print(f"| {where} | {mark} | best (median {med:g}) | {p:.3f} | {r:.3f} | {f1:.3f} | {mae:.4f} | {dt * 1e3:.2f} ms (101-gamma sweep) |")


if __name__ == "__main__":
    main()
