"""A sketched expression OBJ -> AU weights and the optimised face (Algorithm 1).

    python examples/sketch_to_expression.py SKETCH.obj [--rig builtin|RIG.npz|ICT_FOLDER]
        [--landmarks] [--out optimized.obj]
    python examples/sketch_to_expression.py --self-test [--rig ...]

With ``--self-test`` (or without SKETCH) a sketch is made from the rig itself and written to a
temporary OBJ first: AU12L at 0.7 and AU25 at 0.4 on the built-in rig (on a rig without those
names, its first shape at 0.7 and its sixth at 0.4), with 2 % of the vertices pushed 1 mm off.
The result is written to ``optimized.obj`` next to the sketch (as ``torchface fit`` names it),
or to ``--out``.
"""

import argparse
import tempfile
from pathlib import Path

import torch

from torchface.core.algorithm import optimize_expression
from torchface.io.obj import read_obj, write_obj
from torchface.io.rigs import load_rig


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("sketch", nargs="?")
    p.add_argument("--self-test", action="store_true",
                   help="make the sketch from the rig itself (see the module docstring)")
    p.add_argument("--rig", default="builtin")
    p.add_argument("--landmarks", action="store_true", help="fit on ibug68 + Laplacian rebuild")
    p.add_argument("--out", default=None)
    p.add_argument("--expressions", nargs="*", default=None, help="shapes to load from a folder")
    args = p.parse_args(argv)
    rig = load_rig(args.rig, expressions=args.expressions)
    if args.self_test and args.sketch is not None:
        p.error("give either SKETCH or --self-test")
    if args.sketch is None:
        w = torch.zeros(rig.num_shapes)
        if "AU12L" in rig.names and "AU25" in rig.names:
            a, b = rig.index("AU12L"), rig.index("AU25")
        else:
            a, b = 0, min(5, rig.num_shapes - 1)
        w[a], w[b] = 0.7, 0.4
        print(f"self-test sketch: {rig.names[a]} 0.7, {rig.names[b]} 0.4, 2 % of the vertices "
              "pushed 1 mm")
        sk = rig(w)
        sk[: sk.shape[0] // 50] += 0.1  # cm
        args.sketch = str(Path(tempfile.mkdtemp()) / "sketch.obj")
        write_obj(args.sketch, sk.numpy(), rig.faces.numpy())
    v, _ = read_obj(args.sketch)
    sketch = torch.as_tensor(v, dtype=rig.dtype)
    kw = {"vertex_ids": "ibug68", "rebuild": "laplacian"} if args.landmarks else {}
    res = optimize_expression(rig, sketch, gammas=range(0, 101, 5), **kw)
    print(f"suggested gamma {res.best_gamma:g}, e_rms {float(res.rms[res.best_index]):.4f} "
          f"{rig.units}")
    for name, wt in res.dominant(8):
        print(f"  {name:<20s} {wt:.3f}")
    out = args.out or str(Path(args.sketch).with_name("optimized.obj"))
    write_obj(out, res.best_mesh.numpy(), rig.faces.numpy())
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
