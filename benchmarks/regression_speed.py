"""Speed of eq (9): torchface's exact solver against SciPy, side by side in one run.

1. A 101-gamma sweep (gamma = 0..100) of one sketch on the ICT face rig (9,409 vertices, 53
   shapes), the Gram matrix cached:
   * torchface ``sweep_gamma`` (exact, all gammas in one batch);
   * scipy ``lsq_linear(method="trf")`` on the full 28k-row system (the reflective method the
     paper used; the l1 term folded into the target exactly) — timed on a few gammas, per gamma;
   * scipy ``minimize(method="L-BFGS-B")`` on the Gram-reduced problem, all 101 gammas.
   Objective values are compared (torchface must not be worse).
2. Batched exact solves of 68-landmark problems (B = 10,000 frames): solves per second.
3. ``solver="lbfgs"`` (torch.optim.LBFGS with clamping): time per solve.

Usage::

    python benchmarks/regression_speed.py [--threads 2] [--trf-gammas 3]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch
from scipy.optimize import lsq_linear, minimize

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from torchface import default_lambda, fit_weights, load_rig, sweep_gamma  # noqa: E402
from torchface.core.fit import system  # noqa: E402
from torchface.synthetic import known_au_sketches  # noqa: E402


def best_of(fn, repeat):
    times = []
    out = None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return min(times), out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rig", default=str(ROOT.parent / "shared/data/ict-facekit/ict_face.npz"))
    ap.add_argument("--threads", type=int, default=torch.get_num_threads())
    ap.add_argument("--trf-gammas", type=int, default=3)
    ap.add_argument("--batch", type=int, default=10000)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)

    rig = load_rig(args.rig)
    W, S = known_au_sketches(rig, 4, seed=0)
    sketch = S[0]
    lam = default_lambda(rig.num_vertices)
    gammas = np.arange(0, 101, dtype=np.float64)
    print(f"rig: {rig.num_vertices} vertices, {rig.num_shapes} shapes; lambda {lam:.4g}; "
          f"torch threads {args.threads}\n")

    # --- 1. the sweep ---------------------------------------------------------------------
    sweep_gamma(rig, sketch, gammas)  # warm: forms and caches the Gram matrix
    t_ours, res = best_of(lambda: sweep_gamma(rig, sketch, gammas), args.repeat)

    s = system(rig)
    D = s.basis.double().numpy().T
    dev = s.deviation(sketch.double()).numpy()
    ns2 = s.num_vertices * float(s.s2)
    G = D.T @ D
    b = D.T @ dev

    def objective(w, g):
        r = D @ w - dev
        return r @ r / ns2 + lam * (w.sum() + g * w @ w)

    # L-BFGS-B on the Gram-reduced problem, every gamma
    def lbfgsb_sweep():
        out = []
        x0 = np.zeros(rig.num_shapes)
        for g in gammas:
            def f(w, g=g):
                return ((w @ G @ w - 2 * w @ b) / ns2 + lam * (w.sum() + g * w @ w),
                        2 * (G @ w - b) / ns2 + lam * (1 + 2 * g * w))
            r = minimize(f, x0, jac=True, method="L-BFGS-B", bounds=[(0, 1)] * rig.num_shapes,
                         options=dict(ftol=1e-15, gtol=1e-12, maxiter=20000))
            out.append(r.x)
        return np.array(out)

    t_lb, w_lb = best_of(lbfgsb_sweep, 1)

    # trf on the full system: ||A w - c||^2 with the l1 term folded into c exactly:
    # ||D w - dev||^2 + ns2 lam 1'w = ||D w - (dev - (ns2 lam / 2) D G^-1 1)||^2 + const
    shift = D @ np.linalg.solve(G, np.ones(rig.num_shapes)) * (ns2 * lam / 2)
    trf_idx = np.linspace(0, 100, args.trf_gammas).round().astype(int)
    t0 = time.perf_counter()
    w_trf = []
    for i in trf_idx:
        g = gammas[i]
        A = np.vstack([D, np.sqrt(ns2 * lam * g) * np.eye(rig.num_shapes)])
        c = np.concatenate([dev - shift, np.zeros(rig.num_shapes)])
        w_trf.append(lsq_linear(A, c, bounds=(0, 1), method="trf", tol=1e-12).x)
    t_trf = (time.perf_counter() - t0) / len(trf_idx)

    ours_w = res.weights.double().numpy()
    worse = max(objective(ours_w[i], gammas[i]) - objective(w_lb[i], gammas[i]) for i in range(101))
    worse_trf = max(objective(ours_w[i], gammas[i]) - objective(w_trf[k], gammas[i])
                    for k, i in enumerate(trf_idx))
    print("| 101-gamma sweep, ICT face | time | ratio to torchface |")
    print("| --- | --- | --- |")
    print(f"| torchface sweep_gamma (exact, batched) | {t_ours * 1e3:.1f} ms | 1 |")
    print(f"| scipy L-BFGS-B, Gram-reduced, 101 gammas | {t_lb * 1e3:.0f} ms | {t_lb / t_ours:.0f}x |")
    print(f"| scipy lsq_linear trf, full system, per gamma x 101 | {t_trf * 101:.1f} s "
          f"({t_trf * 1e3:.0f} ms/gamma) | {t_trf * 101 / t_ours:.0f}x |")
    print("| paper (MATLAB, 2.6 GHz), per expression | 1.52 s | "
          f"{1.52 / t_ours:.0f}x |")
    print(f"\nobjective: torchface minus L-BFGS-B, worst over gammas {worse:+.2e}; "
          f"minus trf {worse_trf:+.2e} (<= 0 means torchface is at least as low)\n")

    # --- 2. batched landmark solves -------------------------------------------------------
    lm = rig.landmarks["ibug68"]
    sub = rig.subset(lm)
    Wb, _ = known_au_sketches(sub, args.batch, seed=1, twist_fraction=0.0)
    g = torch.Generator().manual_seed(2)
    Sb = sub(Wb) + 0.05 * torch.randn(args.batch, 68, 3, generator=g)
    fit_weights(rig, Sb[:100], vertex_ids=lm)
    t_b, _ = best_of(lambda: fit_weights(rig, Sb, vertex_ids=lm), max(2, args.repeat // 2))
    print(f"| batched exact, 68 landmarks, B = {args.batch} | {t_b * 1e3:.0f} ms | "
          f"{args.batch / t_b:,.0f} solves/s |")

    # --- 3. LBFGS ------------------------------------------------------------------------
    nl = 8
    t_l, _ = best_of(lambda: fit_weights(rig, Sb[:nl], vertex_ids=lm, solver="lbfgs"), 1)
    t_e, _ = best_of(lambda: fit_weights(rig, Sb[:nl], vertex_ids=lm), 3)
    print(f"| lbfgs, 68 landmarks, batch of {nl} | {t_l / nl * 1e3:.0f} ms/solve | "
          f"exact: {t_e / nl * 1e3:.2f} ms/solve ({t_l / t_e:.0f}x faster) |")


if __name__ == "__main__":
    main()
