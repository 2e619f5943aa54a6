"""Rigs as users have them: known-truth F1 / MAE per rig, built from the ICT rig.

Rigs (each built here, written to disk in the user's format and loaded back with
``load_rig`` where it is a file):

* ``obj-metres``: the ICT rig as an OBJ folder an exporter writes (``Neutral.obj``, one OBJ per
  shape, metres declared in ``units.txt``, ``landmarks.json`` a plain list of 68 ids);
* ``glb-quantised``: the ICT rig as a GLB with ``KHR_mesh_quantization`` morph targets (int16)
  under a node transform (rotation, scale 2, translation), metres;
* ``other-topology``: a new ICT identity re-meshed to 5-14k vertices, millimetres, moved
  (``torchface.synthetic.synthetic_target``), through the intermediate model space;
* ``coarse-1200``: the same with decimation to 1,200 vertices (a subset of the ICT vertices);
* ``coarse-1200-sub``: midpoint subdivision first, then decimation to ~1,200 vertices: an
  irregular coarse mesh whose nearest-vertex landmarks are about 11 mm off.

Sketches: random expressions of 1-6 shapes with weights in [0.2, 1] (``random_weights``),
Gaussian noise of 0.13 % of the face's size per coordinate (0.05 cm on the ICT face) and 5 %
of the vertices offset by 0.3 cm (scaled with the rig's units), the known-AU protocol. F1:
active above 0.05; MAE over all 53 weights. Direct rigs are fitted on the full mesh with the
default lambda and ``lam="auto"``; registered targets with ``optimize_sketch``'s defaults
(``fit_on="target"``, ``lam="auto"``) and with the paper's layout (``fit_on="template"``,
lambda 0.003).

Run: ``python benchmarks/rigs.py`` (about 5 minutes on 2 busy cores; ``--sketches 10`` halves it)
``--out benchmarks/results/rigs.md``.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from torchface.core.fit import fit_weights  # noqa: E402
from torchface.io.gltf_write import write_morph_gltf  # noqa: E402
from torchface.io.obj import write_obj  # noqa: E402
from torchface.io.rigs import load_rig  # noqa: E402
from torchface.retarget.intermediate import IntermediateSpace  # noqa: E402
from torchface.synthetic import random_weights, synthetic_target  # noqa: E402

ICT = ROOT.parent / "shared" / "data" / "ict-facekit" / "ict_face.npz"


def f1_mae(w, e, active=0.05):
    a, b = w > active, e > active
    return float(2 * (a & b).sum() / max(a.sum() + b.sum(), 1)), float(np.abs(w - e).mean())


def sketch_on_rig(rig, w, seed, scale):
    """The known-AU sketch on the rig's own mesh (noise and twist in cm times ``scale``)."""
    rng = np.random.default_rng(seed)
    V = rig.num_vertices
    x = rig(torch.as_tensor(w, dtype=rig.dtype)).double().numpy()
    x = x + 0.05 * scale * rng.standard_normal((V, 3))
    idx = rng.permutation(V)[: int(round(0.05 * V))]
    d = rng.standard_normal((len(idx), 3))
    x[idx] += 0.3 * scale * d / np.linalg.norm(d, axis=1, keepdims=True)
    return torch.as_tensor(x, dtype=rig.dtype)


def build_obj_folder(ict, folder: Path) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    v = ict.neutral.double().numpy() * 0.01
    write_obj(folder / "Neutral.obj", v, ict.faces, precision=8)
    for i, n in enumerate(ict.names):
        write_obj(folder / f"{n}.obj", v + ict.deltas[i].double().numpy() * 0.01, ict.faces,
                  precision=8)
    (folder / "units.txt").write_text("m\n")
    (folder / "landmarks.json").write_text(json.dumps(ict.landmarks["ibug68"].tolist()))
    return folder


def build_glb(ict, path: Path) -> Path:
    from scipy.spatial.transform import Rotation

    M = np.eye(4)
    M[:3, :3] = Rotation.from_rotvec([0.3, -0.2, 0.1]).as_matrix() * 2.0
    M[:3, 3] = [0.1, 1.6, -0.3]
    return write_morph_gltf(path, ict.neutral.double().numpy() * 0.01,
                            ict.deltas.double().numpy() * 0.01, ict.faces.numpy(), ict.names,
                            quantize=True, matrix=M, extra_meshes=2)


def direct(rig, sketches, scale):
    out = {}
    for lam in (None, "auto"):
        f, m = [], []
        for w, seed in sketches:
            est = fit_weights(rig, sketch_on_rig(rig, w, seed, scale), lam=lam)
            a, b = f1_mae(w, est.double().numpy())
            f.append(a)
            m.append(b)
        out["default" if lam is None else "auto"] = (np.mean(f), np.mean(m))
    return out


def registered(ict, d, sketches, seed, **kw):
    target = synthetic_target(d["neutral"], d["faces"], d["identity_modes"],
                              d["landmarks_ibug68"], seed=seed, **kw)
    t0 = time.perf_counter()
    space = IntermediateSpace(ict, target.trimesh(), landmarks=target.landmarks)
    oneoff = time.perf_counter() - t0
    corr = np.linalg.norm(space.registration.vertices - target.truth, axis=1).mean()
    D = d["deltas"].astype(np.float64)
    out = {}
    for label, fkw in (("target+auto", dict(fit_on="target")),
                       ("template+0.003", dict(fit_on="template", lam=0.003))):
        f, m = [], []
        for w, s in sketches:
            res = space.fit(target.sketch(D, w, seed=s), gammas=range(0, 101, 5), **fkw)
            a, b = f1_mae(w, res.weights.double().numpy())
            f.append(a)
            m.append(b)
        out[label] = (np.mean(f), np.mean(m))
    return out, len(target.neutral), corr, oneoff


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sketches", type=int, default=20)
    ap.add_argument("--out", type=Path, default=None, help="write a markdown table here")
    args = ap.parse_args(argv)
    if not ICT.exists():
        print(f"{ICT} is absent")
        return 1
    torch.set_num_threads(2)
    d = np.load(ICT)
    ict = load_rig(ICT)
    sketches = [(random_weights(ict.num_shapes, seed=s), s) for s in range(args.sketches)]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # ICT's near-zero PupilDilate-like shapes
            rigs = {"obj-metres": load_rig(build_obj_folder(ict, tmp / "objs")),
                    "glb-quantised": load_rig(build_glb(ict, tmp / "head.glb"))}
        for name, rig in rigs.items():
            scale = 0.01 if name == "obj-metres" else 0.02  # metres; the glb's node scale 2
            res = direct(rig, sketches, scale)
            for how, (f, m) in res.items():
                rows.append((name, rig.num_vertices, rig.units, f"full mesh, lam {how}", "-",
                             f, m))
                print(rows[-1], flush=True)
    for name, seed, kw in (("other-topology", 1003, {}),
                           ("coarse-1200", 100, dict(subdivisions=0, num_vertices=1200)),
                           ("coarse-1200-sub", 101, dict(subdivisions=1, num_vertices=1200))):
        res, nv, corr, oneoff = registered(ict, d, sketches, seed, **kw)
        for how, (f, m) in res.items():
            rows.append((name, nv, "mm", f"intermediate, {how}", f"{corr:.1f}", f, m))
            print(rows[-1], f"one-off {oneoff:.0f} s", flush=True)
    lines = [
        f"Rigs benchmark (`python benchmarks/rigs.py --sketches {args.sketches}`): "
        f"{args.sketches} random sketches per rig, 0.13 % noise + 5 % twists.",
        "",
        "| rig | vertices | units | fit | correspondence error (mm) | F1 | MAE |",
        "| --- | ---: | --- | --- | ---: | ---: | ---: |",
    ]
    lines += [f"| {a} | {b} | {c} | {e} | {g} | {f:.3f} | {m:.4f} |"
              for a, b, c, e, g, f, m in rows]
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out:
        args.out.write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
