"""Algorithm 1 on the ICT face: e_rms on the full mesh for both rebuilds, and the gamma curve.

Sketches are made like the known-AU benchmark: 1-6 random shapes with weights in [0.2, 1],
0.05 cm Gaussian noise on every coordinate, 5 % of the vertices twisted by 0.3 cm (a random
direction). Each sketch is fitted with gamma swept 0..100 (step 1) and the default lambda
(``torchface.core.fit.default_lambda`` of the number of vertices fitted):

* ``full``: eq (9) on all 9,409 vertices (rebuild = ``rig(W)``);
* ``68 lm + blendshape``: eq (9) on the 68 iBUG landmarks, full face = ``rig(W)``;
* ``68 lm + laplacian``: the paper's simplified-mesh path, full face = Laplacian deformation of
  the neutral with the feature points ``S0 + D W`` as anchors (uniform and cotangent weights).

Reported per path (mean over sketches): e_rms of the chosen gamma against the full sketch,
the same for the true weights (the noise floor) and for the neutral (doing nothing), the chosen
gamma, the mean absolute weight error, the F1 of the active shapes (weight > 0.05), the time
per expression. With ``--figure PATH`` it also runs ``torchface fit`` (landmarks + Laplacian
rebuild) on one sketch, by default the first whose curve has its minimum at a gamma > 0 (so the
figure shows the shape of the paper's Fig. 8), and copies its ``gamma_curve.png`` there.

Run: ``python benchmarks/algorithm1.py [--sketches 20] [--figure docs/images/gamma_curve.png]``
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from torchface.core.algorithm import optimize_expression  # noqa: E402
from torchface.core.fit import default_lambda  # noqa: E402
from torchface.core.regression import rms_error  # noqa: E402
from torchface.io.rigs import load_rig  # noqa: E402

ICT_FACE = ROOT.parent / "shared" / "data" / "ict-facekit" / "ict_face.npz"
PATHS = [
    ("full", dict(vertex_ids=None, rebuild="blendshape")),
    ("68 lm + blendshape", dict(vertex_ids="ibug68", rebuild="blendshape")),
    ("68 lm + laplacian (uniform)", dict(vertex_ids="ibug68", rebuild="laplacian")),
    ("68 lm + laplacian (cotangent)", dict(vertex_ids="ibug68", rebuild="laplacian",
                                           kind="cotangent")),
]


def known_au_sketch(rig, seed: int):
    g = torch.Generator().manual_seed(seed)
    N, V = rig.num_shapes, rig.num_vertices
    k = int(torch.randint(1, 7, (1,), generator=g))
    idx = torch.randperm(N, generator=g)[:k]
    w = torch.zeros(N, dtype=rig.dtype)
    w[idx] = 0.2 + 0.8 * torch.rand(k, generator=g, dtype=rig.dtype)
    sketch = rig(w) + 0.05 * torch.randn(V, 3, generator=g, dtype=rig.dtype)
    twisted = torch.randperm(V, generator=g)[: V // 20]
    d = torch.randn(len(twisted), 3, generator=g, dtype=rig.dtype)
    sketch[twisted] += 0.3 * d / d.norm(dim=1, keepdim=True)
    return sketch, w


def f1(pred: torch.Tensor, true: torch.Tensor, thr: float = 0.05) -> float:
    p, t = pred > thr, true > thr
    tp = float((p & t).sum())
    return 2 * tp / max(float(p.sum() + t.sum()), 1.0)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sketches", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0, help="seed of the first sketch")
    ap.add_argument("--figure", default=None, help="write the README's gamma-curve figure here")
    ap.add_argument("--figure-seed", type=int, default=None,
                    help="sketch seed of the figure (default: the first sketch whose Laplacian-"
                         "rebuild curve has its minimum inside the sweep, gamma > 0)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    if not ICT_FACE.exists():
        print(f"{ICT_FACE} absent")
        return 1
    rig = load_rig(ICT_FACE)
    rows = {name: [] for name, _ in PATHS}
    curves = {name: [] for name, _ in PATHS}
    floor, nothing = [], []
    for i in range(args.sketches):
        sketch, w_true = known_au_sketch(rig, args.seed + i)
        floor.append(float(rms_error(rig(w_true), sketch)))
        nothing.append(float(rms_error(rig.neutral, sketch)))
        for name, kw in PATHS:
            t = time.perf_counter()
            res = optimize_expression(rig, sketch, **kw)
            dt = time.perf_counter() - t
            rows[name].append({
                "rms": float(res.rms[res.best_index]), "gamma": res.best_gamma,
                "mae": float((res.best_weights - w_true).abs().mean()),
                "f1": f1(res.best_weights, w_true), "seconds": dt,
                "rms_gamma0": float(res.rms[0]),
            })
            curves[name].append(res.rms.double())

    def mean(xs):
        return sum(xs) / len(xs)

    print(f"Algorithm 1 on the ICT face, {args.sketches} known-AU sketches (seeds {args.seed}.."
          f"{args.seed + args.sketches - 1}), gamma 0..100, default lambda (by vertex count: "
          f"{default_lambda(rig.num_vertices):.4f} on the full mesh, {default_lambda(68):.4f} on "
          "68 landmarks)\n")
    print(f"noise floor (true weights): e_rms {mean(floor):.4f} cm; "
          f"neutral: {mean(nothing):.4f} cm\n")
    print("| path | e_rms at chosen gamma (cm) | at gamma 0 | chosen gamma (mean) | weight MAE "
          "| F1 | s / expression |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    summary = {}
    for name, _ in PATHS:
        r = rows[name]
        s = {k: mean([x[k] for x in r]) for k in r[0]}
        summary[name] = s
        print(f"| {name} | {s['rms']:.4f} | {s['rms_gamma0']:.4f} | {s['gamma']:.1f} | "
              f"{s['mae']:.4f} | {s['f1']:.2f} | {s['seconds']:.2f} |")
    print("\nmean e_rms (cm) against gamma:")
    picks = [0, 5, 10, 25, 50, 100]
    print("| path | " + " | ".join(f"gamma {g}" for g in picks) + " |")
    print("| --- |" + " --- |" * len(picks))
    for name, _ in PATHS:
        c = torch.stack(curves[name]).mean(0)
        print(f"| {name} | " + " | ".join(f"{float(c[g]):.4f}" for g in picks) + " |")

    if args.figure:
        from torchface.cli import main as cli
        from torchface.io.obj import write_obj

        fig_seed = args.figure_seed
        if fig_seed is None:
            lap = rows["68 lm + laplacian (uniform)"]
            fig_seed = args.seed + next((i for i, r in enumerate(lap) if r["gamma"] > 0), 0)
        sketch, _ = known_au_sketch(rig, fig_seed)
        with tempfile.TemporaryDirectory() as tmp:
            write_obj(Path(tmp) / f"known_au_seed{fig_seed}.obj", sketch, rig.faces)
            cmd = ["fit", "--rig", str(ICT_FACE), "--sketch",
                   str(Path(tmp) / f"known_au_seed{fig_seed}.obj"), "--vertices", "landmarks",
                   "--rebuild", "laplacian", "--out", str(Path(tmp) / "out")]
            print("\n$ torchface " + " ".join(cmd))
            cli(cmd)
            Path(args.figure).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy(Path(tmp) / "out" / "gamma_curve.png", args.figure)
        print(f"figure: {args.figure} (sketch seed {fig_seed})")
    if args.json:
        Path(args.json).write_text(json.dumps({"summary": summary, "rows": rows,
                                               "noise_floor": floor, "neutral": nothing},
                                              indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
