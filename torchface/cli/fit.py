"""``torchface fit``: Algorithm 1 on one sketched mesh (weights, best gamma, optimised mesh)."""

from __future__ import annotations

import argparse
from typing import NamedTuple

from torchface.cli._safety import number, number_or

HELP = "fit blendshape weights to a sketched mesh (Algorithm 1: gamma sweep, best e_rms)"

DESCRIPTION = """\
Explain a sketched expression with the rig's blendshapes (Yu & Liu 2014, Algorithm 1).
For every gamma, eq (9) is solved on the chosen vertices, the full face is rebuilt (rig(W), or
Laplacian deformation of the neutral from the fitted feature points), and e_rms against the
full sketch picks the gamma. Writes DIR/result.json, DIR/optimized.obj, DIR/gamma_curve.png.

The sketch must have the rig's vertices in the rig's order. A sketch of another face (own
topology) needs --neutral TARGET_NEUTRAL.obj: the intermediate model space (registration).

Index files (--vertices FILE, --landmarks FILE) hold 0-based vertex indices: a text file of
integers (whitespace or comma separated, '#' starts a comment), a JSON list (or an object with
a "landmarks", "indices" or "vertices" list), or a .npy integer array.

The output folder is checked (and locked) before anything is computed; each output is written
to a temporary file and renamed, so a failed run leaves no half-written file.
"""

#: what a fit writes into --out (an earlier fit's are removed first)
OUTPUTS = ("result.json", "optimized.obj", "gamma_curve.png")
#: at most this many gammas in one sweep: each is a solve and a whole optimised mesh kept in
#: memory (10x the paper's 101)
MAX_GAMMAS = 1001
#: lambda and gamma above this drive every weight to 0 long before (and overflow float32)
MAX_REG = 1e6


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--rig", required=True, help="rig: .npz, rig folder, or 'builtin'")
    parser.add_argument("--sketch", required=True, help="sketched expression mesh (.obj)")
    parser.add_argument(
        "--vertices", default="all",
        help="vertices to fit: 'all' (default), 'landmarks' (the rig's ibug68 set), the name of "
             "another landmark set of the rig, or an index FILE (a simplified mesh)",
    )
    parser.add_argument("--lam", type=number_or("auto", min=0, max=MAX_REG,
                                                  why="far past the point where every weight "
                                                      "is 0"),
                        default=None,
                        help="lambda of eq (9), or 'auto' (chosen from the sketch's noise, "
                             "torchface.core.lam) (default: chosen by the number of vertices "
                             "fitted, torchface.core.fit.default_lambda)")
    g = parser.add_mutually_exclusive_group()
    g.add_argument("--gamma", type=number(float, min=0, max=MAX_REG,
                                          why="far past the point where every weight is 0"),
                   default=None, help="fix gamma (no sweep)")
    g.add_argument("--gammas", default="0:100:1",
                   help="sweep START:STOP:STEP, STOP included (default 0:100:1, the paper's)")
    parser.add_argument("--rebuild", choices=["blendshape", "laplacian"], default="blendshape",
                        help="full-mesh rebuild after fitting a vertex subset (default blendshape)")
    parser.add_argument("--alpha", type=number(float, min=0, min_open=True, max=1e6),
                        default=0.5,
                        help="anchor weight of eq (12) for --rebuild laplacian (default 0.5)")
    parser.add_argument("--laplacian", choices=["uniform", "cotangent"], default="uniform",
                        help="Laplacian weights for --rebuild laplacian (default uniform)")
    parser.add_argument("--lower", type=number(float, min=-1e3, max=1e3), default=0.0,
                        help="lower weight bound (default 0)")
    parser.add_argument("--upper", type=number(float, min=-1e3, max=1e3), default=1.0,
                        help="upper weight bound (default 1)")
    parser.add_argument("--neutral", default=None,
                        help="the target's own neutral mesh: fit a sketch of another face through "
                             "the intermediate model space (registration)")
    parser.add_argument("--landmarks", default=None,
                        help="with --neutral: index FILE of the target's landmark vertices")
    parser.add_argument("--top", type=number(int, min=0, max=10000), default=8,
                        help="shapes shown in the table (default 8, 0: no table)")
    parser.add_argument("--units", choices=("m", "cm", "mm"), default=None,
                        help="the rig's length units, where its files do not say")
    parser.add_argument("--mesh", default=None,
                        help="glTF rig: the mesh whose morph targets are the shapes")
    from torchface.cli._safety import add_max_rig_mb

    add_max_rig_mb(parser)
    parser.add_argument("--landmark-set", default="ibug68",
                        help="with --neutral: the rig's landmark set the --landmarks FILE "
                             "follows (default ibug68; any set of 5+ points the rig has)")
    parser.add_argument("--names", choices=("arkit", "facs"), default=None,
                        help="also give the weights in ARKit or FACS AU names (result.json "
                             "'weights_arkit' / 'weights_facs'; the table uses them)")
    parser.add_argument("--out", required=True, help="output folder")


def parse_gammas(text: str) -> list[float]:
    """``"START:STOP:STEP"`` (STOP included when a step lands on it) or ``"a,b,c"`` -> floats."""
    import math

    import numpy as np

    from torchface.cli import CommandError

    text = text.strip()
    try:
        if ":" in text:
            parts = [float(p) for p in text.split(":")]
            if len(parts) == 2:
                parts.append(1.0)
            if len(parts) != 3:
                raise ValueError
            if not all(math.isfinite(p) for p in parts):
                raise CommandError(f"--gammas {text!r}: START, STOP and STEP must be finite")
            start, stop, step = parts
            if step <= 0 or stop < start:
                raise CommandError(f"--gammas {text!r}: need STOP >= START and STEP > 0")
            n = int(np.floor((stop - start) / step + 1e-9)) + 1
            if n > MAX_GAMMAS:
                raise CommandError(
                    f"--gammas {text!r}: {n} gammas, at most {MAX_GAMMAS} (each is a solve and a "
                    "whole optimised mesh kept in memory); take a larger STEP")
            values = [start + i * step for i in range(n)]
        else:
            values = [float(p) for p in text.replace(",", " ").split()]
    except ValueError:
        raise CommandError(f"--gammas {text!r}: expected START:STOP:STEP (e.g. 0:100:1)") from None
    if not values:
        raise CommandError("--gammas is empty")
    if len(values) > MAX_GAMMAS:
        raise CommandError(f"--gammas: {len(values)} gammas, at most {MAX_GAMMAS} (each is a solve "
                           "and a whole optimised mesh kept in memory)")
    if not all(math.isfinite(v) for v in values):
        raise CommandError(f"--gammas {text!r}: every gamma must be a finite number")
    if min(values) < 0:
        raise CommandError(f"--gammas {text!r}: gamma must be >= 0")
    if max(values) > MAX_REG:
        raise CommandError(f"--gammas {text!r}: gamma must be <= {MAX_REG:g} (far past the point "
                           "where every weight is 0)")
    return values


def read_index_file(path) -> list[int]:
    """Vertex indices from a text, JSON or ``.npy`` file (see the command's description)."""
    import json
    from pathlib import Path

    import numpy as np

    from torchface.cli import CommandError

    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no such index file")
    try:
        if p.suffix.lower() == ".npy":
            arr = np.load(p, allow_pickle=False)
        elif p.suffix.lower() == ".json":
            data = json.loads(p.read_text())
            if isinstance(data, dict):
                key = next((k for k in ("landmarks", "indices", "vertices") if k in data), None)
                if key is None:
                    raise CommandError(
                        f"{p}: a JSON object needs a 'landmarks', 'indices' or 'vertices' list"
                    )
                data = data[key]
            arr = np.asarray(data)
        else:
            lines = [ln.split("#", 1)[0] for ln in p.read_text().splitlines()]
            tokens = " ".join(lines).replace(",", " ").split()
            arr = np.asarray([float(t) for t in tokens])
    except (ValueError, json.JSONDecodeError) as exc:
        raise CommandError(f"{p}: cannot read vertex indices ({exc})") from None
    arr = np.asarray(arr).reshape(-1)
    if arr.size == 0:
        raise CommandError(f"{p}: no vertex indices")
    if arr.dtype.kind == "f":
        if not np.all(np.isfinite(arr)) or not np.all(arr == np.round(arr)):
            raise CommandError(f"{p}: vertex indices must be integers")
    elif arr.dtype.kind not in "iu":
        raise CommandError(f"{p}: vertex indices must be integers, got {arr.dtype}")
    ids = arr.astype(np.int64)
    if ids.min() < 0:
        raise CommandError(f"{p}: vertex indices must be >= 0 (0-based)")
    return ids.tolist()


def _resolve_rig_vertices(rig, spec: str):
    from pathlib import Path

    from torchface.cli import CommandError

    if spec == "all":
        return None
    sets = rig.landmarks
    if spec == "landmarks":
        if "ibug68" in sets:
            return sets["ibug68"]
        if len(sets) == 1:
            return next(iter(sets.values()))
        raise CommandError(
            f"--vertices landmarks: the rig has no 'ibug68' landmark set (it has "
            f"{sorted(sets) or 'none'}); name one or give an index file"
        )
    if spec in sets:
        return sets[spec]
    if Path(spec).exists():
        ids = read_index_file(spec)
        if max(ids) >= rig.num_vertices:
            raise CommandError(
                f"--vertices {spec}: index {max(ids)} is outside the rig's {rig.num_vertices} "
                "vertices"
            )
        return ids
    raise CommandError(
        f"--vertices {spec!r}: not 'all', 'landmarks', a landmark set of the rig "
        f"({sorted(sets) or 'none'}) or an existing index file"
    )


def _check_topology(rig, verts, faces, path) -> None:
    """A sketch in another vertex count or order than the rig's is a clear error."""
    import numpy as np

    from torchface.cli import CommandError

    if verts.shape[0] != rig.num_vertices:
        raise CommandError(
            f"{path}: the sketch has {verts.shape[0]} vertices but the rig has "
            f"{rig.num_vertices}; a sketch must share the rig's topology (for another face, "
            "give its neutral with --neutral to go through the intermediate model space)"
        )
    rf = rig.faces.cpu().numpy()
    if faces.size == 0 or rf.size == 0:
        return

    def edges(f):
        e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
        e.sort(axis=1)
        return np.unique(e[:, 0] * (rig.num_vertices + 1) + e[:, 1])

    # another triangulation of the same polygons still shares most edges; another vertex
    # order shares almost none
    shared = np.isin(edges(rf), edges(faces)).mean()
    if shared < 0.5:
        raise CommandError(
            f"{path}: the sketch's triangles do not match the rig's ({shared:.0%} of the rig's "
            "edges found): its vertex order differs from the rig's"
        )


def _table(names, weights, top: int) -> str:
    import numpy as np

    if top <= 0:
        return ""
    w = np.asarray(weights, dtype=np.float64)
    order = [i for i in np.argsort(-w, kind="stable") if w[i] > 1e-3][:top]
    if not order:
        return "  (all weights are ~0: the sketch is explained by the neutral)"
    width = max(len(names[i]) for i in order)
    lines = [f"  {'shape':<{width}}  weight"]
    for i in order:
        lines.append(f"  {names[i]:<{width}}  {w[i]:6.3f}  {'#' * int(round(20 * min(w[i], 1)))}")
    return "\n".join(lines)


def run(args) -> int:
    from pathlib import Path

    from torchface.cli import CommandError
    from torchface.jobs.outputs import (
        OutputLock,
        atomic_path,
        check_output_files,
        prepare_out,
        remove_outputs,
    )

    lam = args.lam
    if args.lower >= args.upper:
        raise CommandError(f"--lower {args.lower:g} must be below --upper {args.upper:g}")
    if args.landmarks is not None and args.neutral is None:
        raise CommandError("--landmarks needs --neutral (the target face's landmark vertices)")
    gammas = [args.gamma] if args.gamma is not None else parse_gammas(args.gammas)
    for flag in ("sketch", "neutral", "landmarks"):
        p = getattr(args, flag)
        if p is not None and not Path(p).is_file():
            raise CommandError(f"--{flag} {p}: no such file")
    out = Path(args.out)
    created = not out.exists()
    prepare_out(out)
    lock = OutputLock(out, getattr(args, "_command_line", "torchface fit"))
    try:
        lock.acquire()
        check_output_files(out, OUTPUTS)
        remove_outputs(out, OUTPUTS)
        return _fit(args, out, lam, gammas, atomic_path)
    finally:
        lock.release()
        if created:
            import contextlib

            with contextlib.suppress(OSError):
                out.rmdir()  # only if the run left nothing


class _Fit(NamedTuple):
    """One fit's summary (``result.json``), its curve and the optimised mesh."""

    result: dict
    names: list
    weights: list
    gammas: list
    rms: list
    best_gamma: float
    fit_rms: list | None
    mesh_vertices: object
    mesh_faces: object


def _fit(args, out, lam, gammas, atomic_path) -> int:
    import json
    import math
    import sys
    from pathlib import Path

    import torch

    from torchface.cli import CommandError
    from torchface.export.gamma_plot import plot_gamma_curve
    from torchface.io.obj import read_obj, write_obj
    from torchface.io.rigs import load_rig

    rig = load_rig(args.rig, units=args.units, mesh=args.mesh,
                   max_mb=getattr(args, "max_rig_mb", None))
    sketch_v, sketch_f = read_obj(args.sketch)
    if args.neutral is not None:
        fit = _fit_intermediate(args, rig, sketch_v, sketch_f, lam, gammas)
    else:
        fit = _fit_direct(args, rig, sketch_v, sketch_f, lam, gammas)
    result, names, weights, res_gammas, rms, best_gamma, fit_rms, mesh_v, mesh_f = fit

    result.update(rig=str(args.rig), sketch=str(args.sketch))
    if args.names is not None:
        from torchface.names import convert_weights

        conv, names = convert_weights(torch.tensor(weights, dtype=torch.float64), names,
                                      args.names)
        weights = conv.tolist()
        result[f"weights_{args.names}"] = dict(zip(names, weights, strict=True))
    bad = [k for k, v in (("weights", weights), ("e_rms", rms))
           if not all(math.isfinite(float(x)) for x in v)]
    if bad or not torch.isfinite(torch.as_tensor(mesh_v)).all():
        raise CommandError(f"the fit of {args.sketch} gave non-finite {' and '.join(bad) or 'mesh'}"
                           " (is the sketch or the rig finite and in sensible units?)")
    try:
        text = json.dumps(result, indent=2, allow_nan=False) + "\n"
    except ValueError:
        raise CommandError(f"the fit of {args.sketch} gave a non-finite number") from None
    with atomic_path(out / "result.json") as tmp:
        tmp.write_text(text)
    with atomic_path(out / "optimized.obj") as tmp:
        write_obj(tmp, mesh_v, mesh_f)
    title = f"{Path(args.sketch).name}: e_rms against gamma"
    units = rig.units if args.neutral is None else ""
    with atomic_path(out / "gamma_curve.png") as tmp:
        plot_gamma_curve(res_gammas, rms, tmp, best_gamma=best_gamma,
                         fit_rms=fit_rms, units=units, title=title,
                         weights_rms=result.get("weights_rms")
                         if result.get("rebuild") == "laplacian" else None)

    best_i = min(range(len(res_gammas)), key=lambda i: abs(res_gammas[i] - best_gamma))
    unit = "" if units in ("", "unknown") else f" {units}"
    lam_used = result.get("lam")
    lam_text = "default" if lam_used is None else f"{lam_used:.4g}"
    print(f"best gamma {best_gamma:g} of {len(res_gammas)}  e_rms {rms[best_i]:.4g}{unit}  "
          f"(lambda {lam_text})")
    if args.top > 0:
        print(_table(names, weights, args.top))
    print(f"wrote {out / 'result.json'}, {out / 'optimized.obj'}, {out / 'gamma_curve.png'}",
          file=sys.stderr)
    return 0


def _fit_intermediate(args, rig, sketch_v, sketch_f, lam, gammas) -> _Fit:
    """``--neutral``: the sketch is on another face, fitted in the intermediate model space."""
    import torch

    from torchface.cli import CommandError
    from torchface.io.obj import read_obj

    try:
        from torchface.retarget.intermediate import optimize_sketch
    except ModuleNotFoundError as exc:
        if exc.name and exc.name.startswith("torchface"):
            raise CommandError(
                "--neutral needs the intermediate model space (torchface.retarget), "
                "which this installation lacks"
            ) from None
        raise
    import trimesh

    neutral_v, neutral_f = read_obj(args.neutral)
    if neutral_v.shape[0] != sketch_v.shape[0]:
        raise CommandError(
            f"the target neutral ({neutral_v.shape[0]} vertices) and the sketch "
            f"({sketch_v.shape[0]}) must share one topology"
        )
    target_neutral = trimesh.Trimesh(neutral_v, neutral_f, process=False)
    target_sketch = trimesh.Trimesh(sketch_v, neutral_f if sketch_f.size == 0 else sketch_f,
                                    process=False)
    landmarks = None
    if args.landmarks is not None:
        landmarks = read_index_file(args.landmarks)
        if max(landmarks) >= neutral_v.shape[0]:
            raise CommandError(
                f"--landmarks: index {max(landmarks)} is outside the target's "
                f"{neutral_v.shape[0]} vertices"
            )
    res = optimize_sketch(rig, target_neutral, target_sketch, landmarks=landmarks,
                          gammas=gammas, lam=lam, gamma=args.gamma,
                          landmark_set=args.landmark_set)
    names = list(res.names)
    weights = [float(x) for x in torch.as_tensor(res.weights).double().flatten()]
    res_gammas = [float(x) for x in torch.as_tensor(res.gammas).double().flatten()]
    rms = [float(x) for x in torch.as_tensor(res.rms).double().flatten()]
    best_gamma = float(res.best_gamma)
    mesh_v, mesh_f = res.mesh.vertices, res.mesh.faces
    result = {
        "names": names, "weights": weights, "best_gamma": best_gamma, "gammas": res_gammas,
        "rms": rms, "units": "the target mesh's", "lam": getattr(res, "lam", None),
        "path": "intermediate", "landmarks": None if landmarks is None else len(landmarks),
    }
    if getattr(res, "mesh_rms", None) is not None:
        result["mesh_rms"] = float(res.mesh_rms)
    return _Fit(result, names, weights, res_gammas, rms, best_gamma, None, mesh_v, mesh_f)


def _fit_direct(args, rig, sketch_v, sketch_f, lam, gammas) -> _Fit:
    """The sketch is on the rig's own mesh: Algorithm 1 directly."""
    import torch

    _check_topology(rig, sketch_v, sketch_f, args.sketch)
    from torchface.core.algorithm import optimize_expression
    from torchface.io.rigs import check_vertex_order

    check_vertex_order(rig.neutral.cpu().numpy(), rig.faces.cpu().numpy(), sketch_v,
                       name=str(args.sketch))

    vertices = _resolve_rig_vertices(rig, args.vertices)
    sketch = torch.as_tensor(sketch_v, dtype=rig.dtype)
    res = optimize_expression(
        rig, sketch, vertex_ids=vertices, gammas=gammas, lam=lam, alpha=args.alpha,
        rebuild=args.rebuild, lower=args.lower, upper=args.upper, kind=args.laplacian,
    )
    result = res.to_dict()
    result["path"] = "direct"
    names, weights = result["names"], result["weights"]
    res_gammas, rms, best_gamma = result["gammas"], result["rms"], result["best_gamma"]
    fit_rms = result["fit_rms"] if vertices is not None else None
    mesh_v, mesh_f = res.best_mesh, rig.faces
    return _Fit(result, names, weights, res_gammas, rms, best_gamma, fit_rms, mesh_v, mesh_f)
