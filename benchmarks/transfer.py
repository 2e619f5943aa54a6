"""The intermediate model space on faces that are not the rig's: registration, transfer, fit.

Each case is a new ICT identity (``neutral + sum_k c_k identity_modes[k]``, ``c ~ N(0, 1)``),
re-meshed to another topology and vertex count (midpoint subdivision or not, then random
half-edge-collapse decimation to 5-8k or 11-14k vertices), in millimetres, with a random
rigid motion; its sketch is the same person with known ICT shape weights (1-6 shapes, weights
in [0.2, 1]) plus the known-AU benchmark's noise and twists (0.05 cm Gaussian on every vertex,
5 % of the vertices offset by 0.3 cm), re-meshed the same way. The target landmarks are the
nearest target vertices to the rig's 68 iBUG landmark vertices.

Reported per case and summarised:
* registration error: template to target surface (mean, 95th percentile, mm) and, since the
  truth is known here, registered template vertex to where it belongs (mm);
* transfer: per shape, the correlation between source and transferred per-vertex displacement
  magnitudes (through the registration's correspondence: same template vertex), the minimum
  over the 53 shapes;
* recovered weights (best gamma of the 0..100 sweep) against the known ones: F1 (active above
  0.05) and MAE; the reference is the same sketch fitted directly on the person's own
  rig-topology mesh with the source shapes (no registration, no transfer);
* e_rms of the mapped-back expression against the target sketch (mm), next to the e_rms the
  noise alone leaves;
* one-off cost (registration + transfer + map) and per-sketch cost (seconds).

Run: ``python benchmarks/transfer.py`` (50 cases, about 15 s each on 2 busy cores);
``--cases 5`` for a quick look; ``--compare-trimesh`` also times
``trimesh.registration.nricp_amberg`` on the first case.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from torchface.core.fit import fit_weights  # noqa: E402
from torchface.core.rig import BlendshapeRig  # noqa: E402
from torchface.io.rigs import load_rig  # noqa: E402
from torchface.retarget.intermediate import IntermediateSpace  # noqa: E402
from torchface.synthetic import random_weights, synthetic_target  # noqa: E402

ICT = ROOT.parent / "shared" / "data" / "ict-facekit" / "ict_face.npz"


def f1_mae(w_true: np.ndarray, w_est: np.ndarray, active: float = 0.05):
    a, b = w_true > active, w_est > active
    f1 = 2 * (a & b).sum() / max(a.sum() + b.sum(), 1)
    return float(f1), float(np.abs(w_true - w_est).mean())


def magnitude_correlation(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    a, b = np.linalg.norm(src, axis=-1), np.linalg.norm(dst, axis=-1)
    return np.array([np.corrcoef(x, y)[0, 1] for x, y in zip(a, b, strict=True)])


def compare_trimesh(d, target) -> dict:
    import trimesh

    from torchface.retarget.registration import register, similarity_transform

    lm = d["landmarks_ibug68"]
    tgt = trimesh.Trimesh(target.neutral, target.faces, process=False)
    t0 = time.perf_counter()
    ours = register(d["neutral"], d["faces"], tgt, template_landmarks=lm,
                    target_landmarks=target.landmarks)
    t_ours = time.perf_counter() - t0
    t0 = time.perf_counter()
    s, R, t = similarity_transform(d["neutral"][lm].astype(float), target.neutral[target.landmarks])
    src = trimesh.Trimesh(s * d["neutral"].astype(float) @ R.T + t, d["faces"], process=False)
    theirs = trimesh.registration.nricp_amberg(src, tgt, source_landmarks=lm,
                                               target_positions=target.neutral[target.landmarks])
    t_theirs = time.perf_counter() - t0
    _, dist, _ = trimesh.proximity.closest_point(tgt, theirs)
    out = {}
    for name, verts, dd, sec in (("torchface", ours.vertices, ours.distance, t_ours),
                                 ("trimesh.nricp_amberg", theirs, dist, t_theirs)):
        c = np.linalg.norm(verts - target.truth, axis=1)
        out[name] = dict(seconds=sec, surface_mean=float(dd.mean()),
                         surface_p95=float(np.percentile(dd, 95)), corr_mean=float(c.mean()),
                         corr_p95=float(np.percentile(c, 95)))
        print(f"  {name:22s} {sec:6.1f} s  surface {dd.mean():.3f} / {np.percentile(dd, 95):.3f}"
              f" mm  correspondence {c.mean():.2f} / {np.percentile(c, 95):.2f} mm", flush=True)
    print(f"  speed ratio trimesh / torchface: {t_theirs / t_ours:.1f}x")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cases", type=int, default=50)
    ap.add_argument("--seed", type=int, default=0, help="first case's seed")
    ap.add_argument("--compare-trimesh", action="store_true")
    ap.add_argument("--json", type=Path, help="write per-case numbers here")
    args = ap.parse_args(argv)
    if not ICT.exists():
        print(f"{ICT} is absent (see ../shared/data/README.md)")
        return 1
    d = np.load(ICT)
    rig = load_rig(ICT)
    D = d["deltas"].astype(np.float64)
    names = list(rig.names)
    rows = []
    print(f"{'case':>4} {'V_t':>6} {'surf mm':>12} {'corr mm':>11} {'corr_min':>8} "
          f"{'F1':>5} {'MAE':>6} {'refF1':>5} {'refMAE':>6} {'gamma':>5} {'e_rms':>6} "
          f"{'noise':>6} {'oneoff':>6} {'sketch':>6}")
    for i in range(args.cases):
        seed = args.seed + i
        target = synthetic_target(d["neutral"], d["faces"], d["identity_modes"],
                                  d["landmarks_ibug68"], seed=1000 + seed)
        w = random_weights(rig.num_shapes, seed=seed)
        sketch = target.sketch(D, w, seed=seed)
        if i == 0 and args.compare_trimesh:
            print("registration, case 0: ours against trimesh's nricp_amberg")
            cmp = compare_trimesh(d, target)
        t0 = time.perf_counter()
        space = IntermediateSpace(rig, target.trimesh(), landmarks=target.landmarks)
        oneoff = time.perf_counter() - t0
        res = space.fit(target.trimesh(sketch))
        reg = space.registration
        surf = reg.surface_error()
        corr = np.linalg.norm(reg.vertices - target.truth, axis=1)
        trans = magnitude_correlation(D, space.target_rig.deltas.numpy())
        f1, mae = f1_mae(w, res.weights.double().numpy())
        # reference: the same noisy sketch on the person's own rig-topology mesh, source shapes
        rng = np.random.default_rng(seed)
        V = len(target.identity)
        x = target.identity + np.einsum("n,nvd->vd", w, D) + 0.05 * rng.standard_normal((V, 3))
        idx = rng.permutation(V)[: int(round(0.05 * V))]
        dd = rng.standard_normal((len(idx), 3))
        x[idx] += 0.3 * dd / np.linalg.norm(dd, axis=1, keepdims=True)
        own = BlendshapeRig(torch.tensor(target.identity), torch.tensor(D), rig.faces, names)
        ref_f1, ref_mae = f1_mae(w, fit_weights(own, torch.tensor(x), gamma=0.0).numpy())
        clean = target.to_target(target.identity + np.einsum("n,nvd->vd", w, D))
        noise = float(np.sqrt(((clean - sketch) ** 2).sum(1).mean()))
        row = dict(case=seed, target_vertices=len(target.neutral), surface_mean=surf[0],
                   surface_p95=surf[1], corr_mean=float(corr.mean()),
                   corr_p95=float(np.percentile(corr, 95)), transfer_corr_min=float(trans.min()),
                   f1=f1, mae=mae, ref_f1=ref_f1, ref_mae=ref_mae, best_gamma=res.best_gamma,
                   e_rms=res.mesh_rms, noise_rms=noise, oneoff_s=oneoff, sketch_s=res.seconds,
                   register_s=space.seconds["register"], transfer_s=space.seconds["transfer"])
        rows.append(row)
        print(f"{seed:4d} {row['target_vertices']:6d} {surf[0]:5.3f}/{surf[1]:5.3f} "
              f"{row['corr_mean']:4.2f}/{row['corr_p95']:5.2f} {row['transfer_corr_min']:8.4f} "
              f"{f1:5.2f} {mae:6.4f} {ref_f1:5.2f} {ref_mae:6.4f} {res.best_gamma:5.0f} "
              f"{res.mesh_rms:6.3f} {noise:6.3f} {oneoff:6.1f} {res.seconds:6.2f}", flush=True)
    m = {k: float(np.mean([r[k] for r in rows])) for k in rows[0] if k != "case"}
    print("\nsummary over", len(rows), "cases (means; mm, s)")
    print(f"  registration surface error   mean {m['surface_mean']:.3f} mm, "
          f"95th pct {m['surface_p95']:.3f} mm")
    print(f"  correspondence error (truth) mean {m['corr_mean']:.2f} mm, "
          f"95th pct {m['corr_p95']:.2f} mm")
    print(f"  transferred shapes: min per-shape magnitude correlation "
          f"{min(r['transfer_corr_min'] for r in rows):.4f} (target >= 0.9)")
    print(f"  weights: F1 {m['f1']:.3f} (target >= 0.9), MAE {m['mae']:.4f} (target <= 0.05); "
          f"reference without registration/transfer F1 {m['ref_f1']:.3f}, MAE {m['ref_mae']:.4f}"
          f"; ratio F1 {m['f1'] / max(m['ref_f1'], 1e-9):.3f}")
    print(f"  e_rms mapped back vs target sketch {m['e_rms']:.3f} mm (noise alone "
          f"{m['noise_rms']:.3f} mm)")
    print(f"  one-off {m['oneoff_s']:.1f} s (register {m['register_s']:.1f} s, transfer "
          f"{m['transfer_s']:.2f} s), per sketch {m['sketch_s']:.2f} s (101 gammas)")
    ok = m["f1"] >= 0.9 and m["mae"] <= 0.05 and min(r["transfer_corr_min"] for r in rows) >= 0.9
    print("  PASS" if ok else "  FAIL")
    if args.json:
        out = {"cases": rows, "summary": m}
        if args.compare_trimesh:
            out["trimesh"] = cmp
        args.json.write_text(json.dumps(out, indent=1))
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
