"""Speed of the anchored Laplacian deformation (eq 12-15) against a SciPy baseline, one run.

For the ICT face (9,409 vertices) and the whole ICT head (26,719 vertices), 68 anchors (the
iBUG-68 landmarks), alpha = 0.5, uniform Laplacian:

* factorisation of the normal matrix ``A^T A``: ``cholespy.CholeskySolverD`` (ours) against
  SciPy ``splu`` (SuperLU) of the same matrix; also the whole ``LaplacianDeformer(...)``
  construction (Laplacian + assembly + factor);
* one solve of all three coordinates: ours (``method="solve"``) against ``splu.solve`` and
  ``spsolve`` (which factors every call);
* a batch of 100 anchor sets (300 right-hand sides): ours by the factor, ours by the response
  matrix (``method="auto"``), against ``splu.solve``.

Targets (issue 3, ICT face): factorisation <= 150 ms, one solve <= 3 ms, batch of 100 <= 100 ms.
The machine is shared: numbers are approximate; each is the median of several repeats.

Run: ``python benchmarks/laplacian_speed.py [--repeats 7] [--threads 1] [--json out.json]``
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from torchface.core.laplacian import LaplacianDeformer  # noqa: E402

DATA = ROOT.parent / "shared" / "data" / "ict-facekit"
TARGETS = {"factor": 150.0, "solve": 3.0, "batch100": 100.0}  # ms, ICT face


def timeit(fn, repeats: int) -> float:
    """Median wall time of ``fn()`` in milliseconds (one warm-up call first)."""
    fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t) * 1e3)
    return statistics.median(times)


def bench(name: str, path: Path, repeats: int) -> dict:
    import cholespy

    data = np.load(path)
    rest = torch.from_numpy(data["neutral"].astype(np.float64))
    faces = torch.from_numpy(data["faces"].astype(np.int64))
    anchors = torch.from_numpy(data["landmarks_ibug68"].astype(np.int64))
    V, K = rest.shape[0], anchors.numel()
    g = torch.Generator().manual_seed(0)
    one = rest[anchors] + 0.3 * torch.randn(K, 3, generator=g, dtype=torch.float64)
    batch = rest[anchors] + 0.3 * torch.randn(100, K, 3, generator=g, dtype=torch.float64)

    build_ms = timeit(lambda: LaplacianDeformer(rest, faces, anchors), max(3, repeats // 2))
    deformer = LaplacianDeformer(rest, faces, anchors, method="solve")
    rows, cols, vals = deformer._normal
    factor_ms = timeit(
        lambda: cholespy.CholeskySolverD(V, rows, cols, vals, cholespy.MatrixType.COO), repeats
    )
    solve_ms = timeit(lambda: deformer(one), repeats * 3)
    batch_solve_ms = timeit(lambda: deformer(batch), repeats)
    auto = LaplacianDeformer(rest, faces, anchors)
    response_ms = timeit(lambda: (auto._responses.clear(), auto.response()), repeats)
    batch_resp_ms = timeit(lambda: auto(batch), repeats)
    one_resp_ms = timeit(lambda: auto(one), repeats * 3)

    # SciPy baseline on the same normal matrix and right-hand sides
    N = sp.csc_matrix((vals.numpy(), (rows.numpy(), cols.numpy())), shape=(V, V))
    moves_one = (one - rest[anchors]).numpy()
    rhs_one = np.zeros((V, 3))
    np.add.at(rhs_one, anchors.numpy(), 0.25 * moves_one)
    moves_b = (batch - rest[anchors]).permute(1, 0, 2).reshape(K, -1).numpy()
    rhs_b = np.zeros((V, moves_b.shape[1]))
    np.add.at(rhs_b, anchors.numpy(), 0.25 * moves_b)
    sp_factor_ms = timeit(lambda: spla.splu(N), repeats)
    lu = spla.splu(N)
    sp_solve_ms = timeit(lambda: lu.solve(rhs_one), repeats * 3)
    sp_batch_ms = timeit(lambda: lu.solve(rhs_b), max(1, repeats // 3))
    sp_spsolve_ms = timeit(lambda: spla.spsolve(N, rhs_one), max(3, repeats // 2))

    # accuracy: ours against SciPy, and the rest mesh with anchors at rest
    ours = deformer(one).numpy()
    ref = rest.numpy() + lu.solve(rhs_one)
    rest_err = float((deformer(rest[anchors]) - rest).abs().max())
    rest_err32 = float((deformer(rest[anchors].float()).double() - rest).abs().max())
    return {
        "mesh": name, "vertices": V, "anchors": K, "pinned": int(deformer.pinned.sum()),
        "build_ms": build_ms, "factor_ms": factor_ms, "solve_ms": solve_ms,
        "batch100_solve_ms": batch_solve_ms, "response_build_ms": response_ms,
        "batch100_response_ms": batch_resp_ms, "solve_response_ms": one_resp_ms,
        "scipy_splu_factor_ms": sp_factor_ms, "scipy_splu_solve_ms": sp_solve_ms,
        "scipy_splu_batch100_ms": sp_batch_ms, "scipy_spsolve_ms": sp_spsolve_ms,
        "max_diff_vs_scipy": float(np.abs(ours - ref).max()),
        "rest_error_float64": rest_err, "rest_error_float32_input": rest_err32,
    }


def report(r: dict) -> str:
    lines = [
        f"### {r['mesh']}: {r['vertices']} vertices, {r['anchors']} anchors "
        f"({r['pinned']} vertices in anchor-free components kept at rest)",
        "",
        "| step | torchface (cholespy, float64) | SciPy | ratio (SciPy / ours) |",
        "| --- | --- | --- | --- |",
        f"| factorisation | {r['factor_ms']:.1f} ms (whole constructor {r['build_ms']:.1f} ms) "
        f"| splu {r['scipy_splu_factor_ms']:.1f} ms "
        f"| {r['scipy_splu_factor_ms'] / r['factor_ms']:.1f}x |",
        f"| one solve, 3 coordinates | {r['solve_ms']:.2f} ms (response matmul "
        f"{r['solve_response_ms']:.2f} ms) | splu.solve {r['scipy_splu_solve_ms']:.2f} ms, spsolve "
        f"{r['scipy_spsolve_ms']:.1f} ms | {r['scipy_splu_solve_ms'] / r['solve_ms']:.1f}x |",
        f"| batch of 100 anchor sets | factor {r['batch100_solve_ms']:.1f} ms, response "
        f"{r['batch100_response_ms']:.1f} ms (+{r['response_build_ms']:.1f} ms once) "
        f"| splu.solve {r['scipy_splu_batch100_ms']:.1f} ms "
        f"| {r['scipy_splu_batch100_ms'] / r['batch100_response_ms']:.1f}x |",
        "",
        f"max |ours - SciPy| = {r['max_diff_vs_scipy']:.1e}; rest mesh with anchors at rest: "
        f"{r['rest_error_float64']:.1e} (float64), {r['rest_error_float32_input']:.1e} "
        "(float32 anchors)",
    ]
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--json", default=None, help="also write the numbers as JSON here")
    ap.add_argument("--threads", type=int, default=None,
                    help="torch threads (on a busy machine 1 avoids waiting for a second core)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    meshes = [("ICT face", DATA / "ict_face.npz"), ("ICT head", DATA / "ict_head.npz")]
    results = []
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads\n")
    for name, path in meshes:
        if not path.exists():
            print(f"{path} absent: skipped")
            continue
        r = bench(name, path, args.repeats)
        results.append(r)
        print(report(r) + "\n")
    if results and results[0]["mesh"] == "ICT face":
        r = results[0]
        got = {"factor": r["factor_ms"], "solve": r["solve_ms"],
               "batch100": min(r["batch100_solve_ms"], r["batch100_response_ms"])}
        print("targets (ICT face): " + ", ".join(
            f"{k} {got[k]:.1f} ms <= {v:g} ms: {'ok' if got[k] <= v else 'MISSED'}"
            for k, v in TARGETS.items()))
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
