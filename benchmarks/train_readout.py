"""Train a learned read-out (:mod:`torchface.video.fitting.readout`) for a rig, on domain-randomised renders.

Each training take is a clip of the rig's head rendered with a random look and person, with
the random expression schedule and head motion of the known-truth benchmark
(``readout_data.py``: what is drawn, and how the head's parts are found from its geometry).
Each clip goes through the landmark network of ``--scheme`` and ``torchface.track`` with the
read-out and the smoother off; the read-out's features of every face frame
(:func:`~torchface.video.fitting.readout.readout_features`, against the person's neutral from
the frames the tracker chose) and the true weights are stacked, and a ridge regression fitted.

The lids (:data:`COACTIVATION_FOR`) are fitted on more takes too (``--coactivation-seeds``),
whose schedules add what real faces do around the eyes and mouth besides the benchmark's
shapes (cheeks raised, eyes squinting, a crying mouth, a sneer, dimples), with their own
penalty; the other shapes on the plain takes alone. The output file holds a manifest (the rig's
and the landmark network's sha256, the scheme, the seeds, each shape's penalty, the looks) that
the loader checks. docs/train-readout.md has the whole story.

Usage (from the repository root)::

    python benchmarks/train_readout.py --workdir W --out readout.npz      # the ICT face, ~50 min
    python benchmarks/train_readout.py --rig avatar.glb --workdir W --out avatar_readout.npz
    python benchmarks/train_readout.py --workdir W --seeds 200:240 --coactivation-seeds none \\
        --out small.npz

Renders and landmarks are kept in ``--workdir`` and reused (a workdir holds the takes of one
head and one set of take settings). ``--out`` is required; the files shipped in
``torchface/video/data`` are overwritten only with ``--overwrite-shipped``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
from pathlib import Path

#: the shapes a read-out gives by default (name prefixes, any ARKit spelling): the brows, the
#: lids, pucker and funnel, whose landmark motion the rig's geometry does not explain
#: (benchmarks/landmark_signal.py). Cheek puff reads a puff on a real crying face: an option
CHANNELS = ("browDown", "browInnerUp", "browOuterUp", "eyeBlink", "mouthPucker", "mouthFunnel")
#: the shapes fitted with the co-activation takes too: the lids (a real face shuts its eyes
#: with its cheeks raised, which the plain takes never show); not the brows, whose reading of
#: a real smile swings with the mix (docs/train-readout.md)
COACTIVATION_FOR = ("eyeBlink",)
#: the co-activation takes of the shipped read-out
COACTIVATION_SEEDS = "500:560"
#: the ridge penalty of the fit with the co-activation takes (keeps a real broad smile from
#: reading as shut eyes)
COACTIVATION_ALPHA = 0.01
#: read from the network's points alone, without the fit's weights (a real laugh's weights
#: come in combinations no render shows)
POINTS_ONLY = ("mouthPucker", "mouthFunnel")
#: the ridge penalties ``--alpha auto`` chooses from (times n)
ALPHAS = (1e-4, 1e-3, 3e-3, 1e-2, 3e-2, 1e-1, 3e-1)
#: where the package's own read-out files live (not written without --overwrite-shipped)
SHIPPED_DIR = Path(__file__).resolve().parents[1] / "torchface" / "video" / "data"


def rig_fingerprint(rig) -> str:
    """The project's fingerprint of a rig (names, neutral, deltas, triangles, landmarks; the
    one ``run.json`` records)."""
    from torchface.jobs.outputs import rig_fingerprint as fingerprint

    return fingerprint(rig)


def with_columns(model, other, shapes):
    """``model`` with the coefficients of ``shapes`` taken from ``other`` (a read-out of the
    same features fitted to other takes), re-expressed in ``model``'s standardisation (the
    same predictions as ``other``'s for those shapes)."""
    from torchface.video.fitting.readout import Readout

    cols = [model.names.index(s) for s in shapes]
    mu_a, sc_a = model.mean.double(), model.scale.double()
    mu_b, sc_b = other.mean.double(), other.scale.double()
    coef, bias = model.coef.double().clone(), model.bias.double().clone()
    cb = other.coef.double()[:, cols]
    coef[:, cols] = cb * (sc_a / sc_b)[:, None]
    bias[cols] = other.bias.double()[cols] + ((mu_a - mu_b) / sc_b) @ cb
    return Readout(model.ref3, model.mean, model.scale, coef, bias, model.point_ids,
                   model.vertex_ids, model.names, alpha=model.alpha, takes=model.takes,
                   channels=model.channels, scheme=model.scheme, manifest=model.manifest)


def choose_alpha(X, Y, give, folds: int = 5) -> float:
    """The penalty of :data:`ALPHAS` with the least MAE of the (clamped) predictions of the
    shapes ``give`` on takes left out (take ``i`` in fold ``i % folds``); prints the table."""
    import numpy as np
    import torch

    n = len(X)
    err = np.zeros(len(ALPHAS))
    for k in range(folds):
        train = torch.cat([X[i] for i in range(n) if i % folds != k])
        target = torch.cat([Y[i] for i in range(n) if i % folds != k]).double()
        test = torch.cat([X[i] for i in range(n) if i % folds == k])
        truth = torch.cat([Y[i] for i in range(n) if i % folds == k]).double()[:, give]
        mean, scale = train.mean(0), train.std(0) + 1e-9
        Z, Zt = (train - mean) / scale, (test - mean) / scale
        G, ym = Z.T @ Z, target.mean(0)
        b = Z.T @ (target - ym)
        for j, a in enumerate(ALPHAS):
            coef = torch.linalg.solve(G + a * len(Z) * torch.eye(len(G), dtype=G.dtype), b)
            pred = (Zt @ coef + ym)[:, give].clamp(0, 1)
            err[j] += float((pred - truth).abs().sum())
    err /= sum(len(Y[i]) for i in range(n)) * len(give)
    print("cross-validated MAE of the read-out's shapes: "
          + ", ".join(f"alpha {a:g} {e:.4f}" for a, e in zip(ALPHAS, err, strict=True)))
    return float(ALPHAS[int(np.argmin(err))])


def seed_list(text: str) -> list[int]:
    """``A:B[,C:D...]`` (half-open ranges) or ``none`` -> the seeds."""
    return [] if text == "none" else [k for part in text.split(",")
                                      for k in range(*(int(v) for v in part.split(":")))]


def is_shipped(path: Path) -> bool:
    """``True`` for a path among the package's own read-out files."""
    return path.suffix == ".npz" and path.resolve().parent == SHIPPED_DIR.resolve()


def _label(path) -> str:
    """A path as the manifest keeps it: relative to the repository root where it is near it
    (``../shared/data/...``), so no machine's folders end up in a shipped file."""
    import os

    p = Path(path).resolve()
    root = Path(__file__).resolve().parents[1]
    return os.path.relpath(p, root) if p.is_relative_to(root.parent) else str(path)


def _array_sha256(a) -> str:
    import numpy as np
    import torch

    a = np.ascontiguousarray(np.asarray(torch.as_tensor(a).cpu(), np.float32))
    return hashlib.sha256(str(a.shape).encode() + a.tobytes()).hexdigest()


def resolve_inputs(args, rig):
    """``(head rig or None, head label, identity modes or None, identity label)`` of
    ``--head`` and ``--identity-modes`` (``auto``: for the ICT face rig, the kit's whole head
    and its float32 identity modes from ``../shared/data`` where present)."""
    import torch
    import track_known_truth as KT

    from torchface import load_rig

    ict = rig_fingerprint(rig) == rig_fingerprint(load_rig("ict"))
    head, head_label = None, "rig"
    if args.head == "auto" and ict and (KT.DATA / "ict_head.npz").is_file():
        head_label = _label(KT.DATA / "ict_head.npz")
    elif args.head not in ("auto", "rig"):
        head_label = args.head
    if head_label != "rig":
        head = load_rig(KT.DATA / "ict_head.npz" if args.head == "auto" else args.head)
    modes, modes_label = None, "rig"
    src = args.identity_modes
    if src == "auto" and ict and (KT.DATA / "ict_face.npz").is_file():
        src = str(KT.DATA / "ict_face.npz")
    if src == "none":
        modes, modes_label = torch.zeros(0, rig.neutral.shape[0], 3), "none"
    elif src not in ("auto", "rig"):
        modes, modes_label = load_rig(src).identity_modes, _label(src)
        if modes is None:
            raise SystemExit(f"--identity-modes {src}: that rig has no identity modes")
    if modes is None and getattr(rig, "identity_modes", None) is None:
        modes_label = "none (the rig has no identity modes: every take is the same person)"
    return head, head_label, modes, modes_label


def build_manifest(*, rig_spec, rig, scheme, model_file, model_sha, head_label, head_sha,
                   parts, modes_label, modes_sha, n_modes, seeds, co_seeds, alpha_arg,
                   penalties, points_only, co_shapes, channels, frames, size, takes, n_frames,
                   command) -> dict:
    """The manifest a trained read-out keeps (docs/train-readout.md, "The manifest")."""
    import readout_data as RD

    import torchface

    return {
        "format": 1,
        "torchface": torchface.__version__,
        "scheme": scheme,
        "rig": {"spec": str(rig_spec), "sha256": rig_fingerprint(rig),
                "shapes": len(rig.names), "vertices": int(rig.neutral.shape[0])},
        "landmark_model": {"file": model_file, "sha256": model_sha},
        "head": {"spec": head_label, "sha256": head_sha, "parts": parts},
        "identity_modes": {"source": modes_label, "count": int(n_modes), "sha256": modes_sha},
        "seeds": seeds,
        "coactivation_seeds": co_seeds,
        "takes": takes,
        "frames": n_frames,
        "alpha": alpha_arg,
        "penalties": penalties,
        "points_only": list(points_only),
        "coactivation_shapes": list(co_shapes),
        "channels": list(channels),
        "settings": {"frames_per_take": frames, "rest_frames": RD.REST,
                     "image_size": list(size), "look": RD.LOOK,
                     "schedule": "track_known_truth.schedule and head_motion",
                     "coactivations": RD.COACTIVATIONS},
        "command": command,
    }


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rig", default="ict",
                    help="the rig the read-out is for: any rig torchface.load_rig reads "
                         "(default: ict, the tracking face); ARKit-style shape names")
    ap.add_argument("--scheme", default="mediapipe478", choices=("mediapipe478", "mediapipe468"),
                    help="the landmark scheme (and so the network) it reads (default "
                         "mediapipe478)")
    ap.add_argument("--out", required=True, type=Path,
                    help="the read-out file to write (.npz); the package's own files are "
                         "refused without --overwrite-shipped")
    ap.add_argument("--overwrite-shipped", action="store_true",
                    help="allow --out to be one of the files shipped in torchface/video/data")
    ap.add_argument("--workdir", required=True, type=Path, help="renders and landmarks (reused)")
    ap.add_argument("--head", default="auto",
                    help="the mesh rendered: a rig with the same shapes holding the rig's "
                         "vertices (e.g. a whole head with eyes and teeth), 'rig' (the rig "
                         "itself), or auto (for the ICT face: the kit's head from "
                         "../shared/data where present; else the rig)")
    ap.add_argument("--identity-modes", default="auto",
                    help="identity modes the takes' people are drawn from: a rig file with "
                         "them, 'rig' (the rig's own), 'none', or auto (for the ICT face: the "
                         "kit's float32 modes from ../shared/data where present; else the rig's)")
    ap.add_argument("--seeds", default="200:280",
                    help="A:B[,C:D...], the training takes' seeds (default 200:280)")
    ap.add_argument("--frames", type=int, default=150,
                    help="frames per take (default 150, the benchmark's; the first 20 at rest)")
    ap.add_argument("--size", default="640x480", help="WxH of the renders (default 640x480)")
    ap.add_argument("--alpha", default="0.001",
                    help="ridge penalty (times n; default 0.001), or auto: the one of ALPHAS "
                         "with the least cross-validated MAE on the read-out's shapes (takes "
                         "left out by fold; docs/train-readout.md)")
    ap.add_argument("--channels", default=",".join(CHANNELS),
                    help="name prefixes of the shapes the read-out gives (default: "
                         + ", ".join(CHANNELS) + ")")
    ap.add_argument("--points-only", default=",".join(POINTS_ONLY),
                    help="name prefixes of the shapes read from the network's points alone, "
                         "without the fit's weights (default: " + ", ".join(POINTS_ONLY)
                         + "; 'none': every shape uses them)")
    ap.add_argument("--coactivation-seeds", default=COACTIVATION_SEEDS,
                    help="A:B[,C:D...] or none: takes with the co-activations too (not among "
                         "--seeds; default " + COACTIVATION_SEEDS + ")")
    ap.add_argument("--coactivation-for", default=",".join(COACTIVATION_FOR),
                    help="name prefixes of the shapes fitted with the co-activation takes too "
                         "(default: " + ", ".join(COACTIVATION_FOR) + "; the others without)")
    ap.add_argument("--coactivation-alpha", type=float, default=COACTIVATION_ALPHA,
                    help="ridge penalty of the fit with the co-activation takes (default "
                         f"{COACTIVATION_ALPHA:g})")
    ap.add_argument("--reuse-features", action="store_true",
                    help="reuse the features of an earlier run kept in --workdir (the same "
                         "torchface; for trying other --alpha / --channels)")
    args = ap.parse_args(argv)
    out = args.out
    if is_shipped(out) and not args.overwrite_shipped:
        ap.error(f"--out {out} is a read-out file shipped with the package; write elsewhere, or "
                 "give --overwrite-shipped to replace it")
    if out.suffix != ".npz":
        ap.error(f"--out {out}: a read-out file ends in .npz")
    try:
        size = tuple(int(v) for v in args.size.lower().split("x"))
        assert len(size) == 2 and min(size) > 0
    except (ValueError, AssertionError):
        ap.error(f"--size {args.size!r}: WxH expected, e.g. 640x480")
    seeds, co_seeds = seed_list(args.seeds), seed_list(args.coactivation_seeds)
    if not seeds:
        ap.error("--seeds: at least one training take")
    if set(seeds) & set(co_seeds):
        ap.error("--seeds and --coactivation-seeds overlap (their renders share file names)")
    # the heavy imports after the arguments: --help and their errors are instant
    import readout_data as RD
    import torch
    import track_known_truth as KT

    if args.frames < RD.REST + 12:
        ap.error(f"--frames: at least {RD.REST + 12} (the first {RD.REST} rest)")
    torch.set_num_threads(1)
    from torchface import load_rig
    from torchface.video.fitting.readout import (
        SCHEME_MODEL_FILE,
        VERSION,
        Readout,
        match_channels,
    )
    from torchface.video.landmarks.models import model_sha256

    rig = load_rig(args.rig)
    names = list(rig.names)
    shapes = RD.ShapeMap(names)
    needed = sorted({s for ev in KT.EVENTS.values() for s in ev} & set(shapes.missing))
    if needed:
        print(f"note: the rig has no shape for {', '.join(needed)} (ARKit meaning); the takes "
              "schedule them, the renders cannot show them", file=sys.stderr)
    try:
        channels = match_channels(names, args.channels)
        points_only = ([] if args.points_only == "none"
                       else match_channels(names, args.points_only))
        co_shapes = match_channels(names, args.coactivation_for) if co_seeds else []
    except ValueError as exc:
        ap.error(f"{exc} (the rig's shapes: {', '.join(names[:8])}...)")
    model_file = SCHEME_MODEL_FILE[args.scheme]
    model_sha = model_sha256(model_file)
    head, head_label, modes, modes_label = resolve_inputs(args, rig)
    made: list = []

    def make_head():
        if not made:
            made.append(RD.RandomHead(rig, head, modes))
        return made[0]

    head_rig = rig if head is None else head
    parts = RD.describe_head(rig, head_rig)
    use_modes = modes if modes is not None else getattr(rig, "identity_modes", None)
    n_modes = 0 if use_modes is None else int(use_modes.shape[0])
    modes_sha = None if use_modes is None or n_modes == 0 else _array_sha256(use_modes)
    takes_what = {"rig": rig_fingerprint(rig), "head": rig_fingerprint(head_rig),
                  "identity_modes": modes_sha, "scheme": args.scheme,
                  "landmark_model": model_sha, "frames": args.frames, "size": list(size),
                  "look": hashlib.sha256(json.dumps(RD.LOOK, sort_keys=True).encode())
                  .hexdigest()[:16]}
    workdir = args.workdir
    workdir.mkdir(parents=True, exist_ok=True)
    RD.check_workdir(workdir, takes_what)
    print(f"rig {args.rig} ({len(names)} shapes), head {head_label}, identity modes "
          f"{modes_label}, scheme {args.scheme}", flush=True)

    ref3, X, Y = None, [], []
    t0 = time.time()
    for seed in seeds + co_seeds:
        W, lm_file = RD.take(seed, workdir, shapes, make_head, args.scheme, seed in co_seeds,
                             args.frames, size)
        cached = workdir / f"rand{seed}_features_v{VERSION}.pt"
        if args.reuse_features and cached.exists():
            x, ok, ref3, point_ids, vertex_ids = torch.load(cached)
        else:
            x, ok, ref3, res = RD.take_features(lm_file, rig, ref3)
            point_ids, vertex_ids = res.point_ids, res.vertex_ids
            torch.save((x, ok, ref3, point_ids, vertex_ids), cached)
        X.append(x[ok])
        Y.append(torch.as_tensor(W)[ok])
        print(f"take {seed}: {int(ok.sum())} frames ({time.time() - t0:.0f} s)", flush=True)
    give = [names.index(c) for c in channels]
    n = len(seeds)
    alpha = choose_alpha(X[:n], Y[:n], give) if args.alpha == "auto" else float(args.alpha)
    penalties = {s: (args.coactivation_alpha if s in co_shapes else alpha) for s in names}
    manifest = build_manifest(
        rig_spec=args.rig, rig=rig, scheme=args.scheme, model_file=model_file,
        model_sha=model_sha, head_label=head_label, head_sha=takes_what["head"], parts=parts,
        modes_label=modes_label, modes_sha=modes_sha, n_modes=n_modes, seeds=args.seeds,
        co_seeds=args.coactivation_seeds if co_seeds else "none", alpha_arg=args.alpha,
        penalties=penalties, points_only=points_only, co_shapes=co_shapes, channels=channels,
        frames=args.frames, size=size, takes={"plain": n, "coactivation": len(co_seeds)},
        n_frames=sum(len(x) for x in X),
        command=" ".join(["python", "benchmarks/train_readout.py", *sys.argv[1:]]))
    kw = dict(ref3=ref3, point_ids=point_ids, vertex_ids=vertex_ids, names=names, alpha=alpha,
              channels=channels, points_only=points_only, scheme=args.scheme,
              manifest=manifest)
    model = Readout.fit(torch.cat(X[:n]), torch.cat(Y[:n]), takes=len(X), **kw)
    if co_seeds:
        both = Readout.fit(torch.cat(X), torch.cat(Y), takes=len(X),
                           **(kw | {"alpha": args.coactivation_alpha}))
        model = with_columns(model, both, co_shapes)
    out.parent.mkdir(parents=True, exist_ok=True)
    model.save(out)
    print(f"{out}: {len(seeds)} takes and {len(co_seeds)} co-activation takes, "
          f"{sum(len(x) for x in X)} frames, {model.coef.shape[0]} features, alpha {alpha:g}, "
          f"gives {len(channels)} shapes; rig sha256 {manifest['rig']['sha256'][:12]}...")


if __name__ == "__main__":
    main()
