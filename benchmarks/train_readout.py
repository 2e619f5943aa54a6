"""Train the learned read-out (:mod:`torchface.video.fitting.readout`) on domain-randomised renders.

Each training take is a clip of the ICT FaceKit head rendered by torchface's renderer with a
random look and a random person: skin tone, brow shape and darkness, lip and iris colour,
identity (the kit's 20 identity modes, ``c ~ N(0, 1)``, the eyeballs moved with their
sockets), light direction and strength, a two-colour background, framing (face width 24-40 %
of the image, off centre), focal length (550-1400 px at 640x480), and the expression schedule
and head motion of the known-truth benchmark (``track_known_truth.py``: blinks, winks, brows,
jaw, smiles, pucker, funnel, cheek puff; yaw +-15, pitch +-8, roll +-5 degrees). The seeds
(200-279) are not the benchmark's (1-9). Each clip goes through the real detector and
``torchface.track`` with the read-out and the smoother off; the read-out's features of every face frame
(:func:`~torchface.video.fitting.readout.readout_features`, against the person's neutral from the
frames the tracker chose, :func:`~torchface.video.fitting.readout.neutral_reference`) and the true
weights are stacked, and a ridge regression fitted.

The lids (:data:`COACTIVATION_FOR`) are fitted on 60 more takes too (seeds 500-559), whose
schedules add what real faces do around the eyes and mouth besides the benchmark's shapes
(:data:`COACTIVATIONS`: cheeks raised, eyes squinting, a crying mouth, a sneer, dimples), with
their own penalty (:data:`COACTIVATION_ALPHA`); the other shapes on the 80 plain takes alone.

Usage::

    python benchmarks/train_readout.py --workdir W          # 80 + 60 takes, ~50 min on 2 cores
    python benchmarks/train_readout.py --workdir W --seeds 200:240 --out readout.npz

Renders and landmarks are kept in ``--workdir`` and reused. The default ``--out`` is the file
shipped with the package.
"""

from __future__ import annotations

import argparse
import colorsys
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import track_known_truth as KT  # noqa: E402

FRAMES = 150
REST = 20
#: the shapes the shipped read-out gives by default (name prefixes): the brows, the lids,
#: pucker and funnel. Their landmark motion the rig's geometry does not explain, or not
#: fully (the fit reads browDown as nothing, a pucker as another mouth shape, a wink at a
#: third of its depth; benchmarks/landmark_signal.py), and on a real clip the read-out reads
#: them as a person shows them (a frown and shut eyes while crying; no pucker in a laugh). It
#: is trained for every shape; cheek puff also wins on the rendered takes, but on
#: WolfgangLanger_Pexels.mp4 it is read where the face does not show it (a puff while crying),
#: so it is an option (Readout.with_channels, --readout-shapes). Jaw and lip corners move as
#: the rig says, and the fit reads them on real faces.
CHANNELS = ("browDown", "browInnerUp", "browOuterUp", "eyeBlink", "mouthPucker", "mouthFunnel")
#: the shapes fitted with the co-activation takes too (name prefixes; --coactivation-for).
#: The lids: a real face closes its eyes with its cheeks raised and its eyes squeezed, which
#: the plain takes never show, and a read-out of them fitted without such takes reads the
#: shut eyes of a real cry at 0.70 (the fit: 0.84); with 30 / 60 co-activation takes 0.85 /
#: 0.91, the renders' blink gain 0.85-1.07 in every case (docs/tracking.md). Tried for the
#: brows, against a real smile read as a frown (py-feat's single_face.mp4: browDown 0.60
#: through the smiles): 5 / 10 / 20 / 30 / 60 such takes gave 0.03 / 0.30 / 0.15 / 0.07 / 0.61
#: there, and browDown gain 0.55-0.88 on the known-truth takes with 60. Not a fix, so the
#: brows are fitted without them
COACTIVATION_FOR = ("eyeBlink",)
#: the co-activation takes of the shipped read-out
COACTIVATION_SEEDS = "500:560"
#: the ridge penalty of the fit with the co-activation takes: at the plain fit's 0.001 the
#: lids read 0.41 through a real broad smile (single_face.mp4), at 0.01 0.23
COACTIVATION_ALPHA = 0.01
POINTS_ONLY = ("mouthPucker", "mouthFunnel")


def _hsv(h, s, v):
    return np.array(colorsys.hsv_to_rgb(h, s, v))


class RandomHead:
    """The ICT head with a random look and identity per take (module docstring)."""

    def __init__(self) -> None:
        from torchface import load_rig

        self.rig = load_rig(KT.DATA / "ict_head.npz")
        d = np.load(KT.DATA / "ict_head.npz")
        n = d["neutral"].astype(np.float64)
        V = n.shape[0]
        faces = d["faces"].astype(np.int64)
        drop = np.zeros(V, bool)
        drop[KT._ranges([(24591, 25350)])] = True  # the kit's see-through helper meshes
        self.faces = torch.as_tensor(faces[~drop[faces].any(1)])
        self.n, self.V, self.lm = n, V, d["landmarks_ibug68"]
        self.face = np.arange(9409)
        self.lip_dist = self._dist(n[self.lm[48:68]])
        self.modes = np.load(KT.DATA / "ict_face.npz")["identity_modes"].astype(np.float64)
        # the head's other vertices follow the nearest face vertex
        rest = np.arange(9409, V)
        nn = np.empty(len(rest), np.int64)
        for a in range(0, len(rest), 2000):
            nn[a:a + 2000] = ((n[rest[a:a + 2000], None] - n[None, :9409]) ** 2).sum(-1).argmin(1)
        self.rest, self.nearest = rest, nn
        self.balls = [np.arange(21451, 23021), np.arange(23021, 24591)]

    def _dist(self, points):
        return np.linalg.norm(self.n[self.face][:, None] - points[None], axis=-1).min(1)

    def colours(self, rng) -> torch.Tensor:
        n, V, face, R = self.n, self.V, self.face, KT._ranges
        skin = _hsv(rng.uniform(0.02, 0.09), rng.uniform(0.25, 0.6), rng.uniform(0.35, 0.95))
        col = np.tile(skin, (V, 1))
        col *= 1 + 0.04 * rng.standard_normal((V, 1))
        lip = skin * np.array([rng.uniform(0.7, 0.95), rng.uniform(0.4, 0.7),
                               rng.uniform(0.45, 0.7)])
        col[face[self.lip_dist < rng.uniform(0.35, 0.55)]] = lip
        off, rad = rng.uniform(0.1, 0.4), rng.uniform(0.35, 0.8)
        brow = n[self.lm[17:27]] + np.array([0, off, 0])
        pts = np.concatenate([brow[i] + np.linspace(0, 1, 6)[:, None] * (brow[i + 1] - brow[i])
                              for i in (0, 1, 2, 3, 5, 6, 7, 8)])
        bcol = skin * rng.uniform(0.15, 0.6) * np.array([1.0, rng.uniform(0.8, 1.0),
                                                         rng.uniform(0.7, 1.0)])
        col[face[self._dist(pts) < rad]] = bcol
        col[R([(11248, 13293)])] = skin * rng.uniform(0.2, 0.4) * np.array([1, 0.4, 0.4])
        col[R([(13294, 14061)])] = skin * rng.uniform(0.1, 0.3)
        col[R([(14062, 17038)])] = np.array([0.5, 0.15, 0.15]) * rng.uniform(0.7, 1.2)
        col[R([(17039, 21450)])] = np.array([0.88, 0.85, 0.78]) * rng.uniform(0.8, 1.05)
        iris = _hsv(rng.uniform(0.05, 0.6), rng.uniform(0.3, 0.8), rng.uniform(0.1, 0.5))
        for a, b in ((21451, 23020), (23021, 24590)):
            ball = np.arange(a, b + 1)
            u = n[ball] - (n[ball].min(0) + n[ball].max(0)) / 2
            cos = u[:, 2] / np.linalg.norm(u, axis=1).clip(1e-9)
            col[ball] = np.array([0.88, 0.85, 0.82]) * rng.uniform(0.75, 1.0)
            col[ball[cos > np.cos(np.radians(rng.uniform(24, 32)))]] = iris
            col[ball[cos > np.cos(np.radians(12))]] = 0.03
        col[R([(25351, 26718)])] = bcol * 0.5  # eyelashes
        return torch.as_tensor(np.clip(col, 0, 1), dtype=torch.float32)

    def identity(self, rng) -> torch.Tensor:
        c = rng.standard_normal(len(self.modes))
        disp = np.zeros((self.V, 3))
        disp[:9409] = np.einsum("k,kvc->vc", c, self.modes)
        disp[self.rest] = disp[self.nearest]
        for ball in self.balls:  # eyeballs move rigidly with their sockets
            ring = np.argsort(((self.n[:9409] - self.n[ball].mean(0)) ** 2).sum(1))[:60]
            disp[ball] = disp[ring].mean(0)
        return torch.as_tensor(disp, dtype=torch.float32)

    def render(self, path, W, Rm, rng, size=(640, 480)) -> None:
        import cv2

        from torchface.geometry.camera import PinholeCamera
        from torchface.render.raster import render_mesh

        col = self.colours(rng)
        ident = self.identity(rng)
        focal, frac = float(rng.uniform(550, 1400)), float(rng.uniform(0.24, 0.40))
        w_img, h_img = size
        light = (rng.uniform(-0.6, 0.6), rng.uniform(-0.2, 0.8), 1.0)
        amb = float(rng.uniform(0.2, 0.5))
        spec = float(rng.uniform(0.0, 0.15))
        bg0, bg1 = rng.uniform(0.05, 0.8, 3), rng.uniform(0.05, 0.8, 3)
        yy = np.linspace(0, 1, h_img)[:, None, None]
        background = torch.as_tensor(bg0 * (1 - yy) + bg1 * yy * np.ones((1, w_img, 1)),
                                     dtype=torch.float32)
        neutral = self.rig.neutral + ident
        centre = neutral[:9409].mean(0)
        width = float(neutral[:9409, 0].max() - neutral[:9409, 0].min())
        dist = focal * width / (frac * w_img)
        off = rng.uniform(-0.15, 0.15, 2) * np.array([w_img, h_img]) / focal * dist
        writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 30.0, size)
        if not writer.isOpened():
            raise RuntimeError(f"cannot write {path}")
        Wt, Rt = torch.as_tensor(W, dtype=torch.float32), torch.as_tensor(Rm, dtype=torch.float32)
        for k in range(W.shape[0]):
            verts = neutral + torch.einsum("n,nvc->vc", Wt[k], self.rig.deltas)
            t = -Rt[k] @ centre + torch.tensor([float(off[0]), float(off[1]), -dist])
            cam = PinholeCamera(focal=focal, rotation=Rt[k], translation=t)
            img = render_mesh(verts, self.faces, image_size=size, camera=cam, color=col,
                              background=background, light_dir=light, ambient=amb,
                              diffuse=1.0 - amb, specular=spec)
            writer.write(np.ascontiguousarray(img.numpy()[..., ::-1]))
        writer.release()


#: the co-activation takes' extra events (shape -> relative weight): what real faces do
#: around the eyes and mouth besides the benchmark's shapes (cheeks raised in a smile, eyes
#: squinting, a crying mouth, a sneer, dimples)
COACTIVATIONS = {
    "cheekRaise": {"cheekSquint_L": 1.0, "cheekSquint_R": 1.0},
    "squint": {"eyeSquint_L": 1.0, "eyeSquint_R": 1.0, "cheekSquint_L": 0.7,
               "cheekSquint_R": 0.7},
    "cryMouth": {"mouthFrown_L": 1.0, "mouthFrown_R": 1.0, "mouthPress_L": 0.7,
                 "mouthPress_R": 0.7, "mouthShrugLower": 0.5},
    "sneer": {"noseSneer_L": 1.0, "noseSneer_R": 1.0, "cheekSquint_L": 0.5,
              "cheekSquint_R": 0.5},
    "dimple": {"mouthDimple_L": 1.0, "mouthDimple_R": 1.0, "mouthStretch_L": 0.5,
               "mouthStretch_R": 0.5},
}


def training_schedule(seed: int, names, coactivations: bool = False):
    """``(W (T, N), R (T, 3, 3))`` of training take ``seed``: the benchmark's random schedule
    and head motion; with ``coactivations``, events of :data:`COACTIVATIONS` on top (a
    timeline of their own, overlapping the others at random)."""
    rng = np.random.default_rng(seed)
    W = KT.schedule(names, FRAMES, rng, rest=REST)[0]
    R = KT.euler_to_matrix(KT.head_motion(FRAMES, rng))
    if coactivations:
        rng = np.random.default_rng(seed + 777)
        idx = {n: i for i, n in enumerate(names)}
        t, kinds = REST + int(rng.integers(0, 10)), list(COACTIVATIONS)
        while t < FRAMES - 12:
            ev = kinds[int(rng.integers(len(kinds)))]
            length, amp = int(rng.integers(20, 40)), float(rng.uniform(0.5, 1.0))
            for shape, rel in COACTIVATIONS[ev].items():
                W[:, idx[shape]] += KT._bump(FRAMES, t, length, amp * rel)
            t += length + int(rng.integers(3, 15))
        W = np.clip(W, 0, 1)
    return W, R


def take(seed: int, workdir: Path, names, head: RandomHead | None,
         coactivations: bool = False):
    """``(true weights (T, N), landmark file)`` of training take ``seed`` (rendered and
    detected where missing)."""
    from torchface.video import FaceTracker, detect_landmarks, write_landmarks

    W, Rm = training_schedule(seed, names, coactivations)
    video = workdir / f"rand{seed}.mp4"
    lm = workdir / f"rand{seed}_auto.landmarks.npz"
    if not lm.exists():
        if not video.exists():
            head = head or RandomHead()
            head.render(video, W, Rm, np.random.default_rng(seed + 10000))
        write_landmarks(lm, detect_landmarks(str(video), tracker=FaceTracker()))
    return W, lm, head


def take_features(lm_file, rig, ref3=None):
    """Track a training take with the read-out off; ``(features (T, F), usable (T,) bool,
    ref3)`` (``ref3``: the alignment's reference, from this take when not given)."""
    from torchface.video import read_landmarks
    from torchface.video.fitting.readout import neutral_reference, readout_features
    from torchface.video.landmarks.schemes import FACE_POINTS
    from torchface.video.tracking.tracker import track

    # per frame, before any smoothing: what the tracker gives the read-out
    # the fit's own pose, as the tracker gives the read-out (before the fused rotation)
    res = track(read_landmarks(lm_file), rig, readout="off", smooth=0.0, rotation="fit")
    frames = torch.as_tensor(res.info.neutral_frames).long()
    lm = res.landmarks.double()
    if ref3 is None:
        ref3 = lm[frames, :FACE_POINTS, :3].mean(0)
    ref = neutral_reference(res.info.solver, lm[frames], ref3)
    X = readout_features(lm.nan_to_num(), res.fitted.double(), res.weights.double(), ref,
                         res.point_ids, ref3)
    ok = res.face_found & torch.isfinite(lm).all(-1).all(-1)
    return X, ok, ref3, res


#: the ridge penalties ``--alpha auto`` chooses from (times n)
ALPHAS = (1e-4, 1e-3, 3e-3, 1e-2, 3e-2, 1e-1, 3e-1)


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
                   channels=model.channels)


def choose_alpha(X, Y, give, folds: int = 5) -> float:
    """The penalty of :data:`ALPHAS` with the least MAE of the (clamped) predictions of the
    shapes ``give`` on takes left out (take ``i`` in fold ``i % folds``); prints the table."""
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workdir", required=True, help="renders and landmarks (reused)")
    ap.add_argument("--seeds", default="200:280",
                    help="A:B[,C:D...], the training takes' seeds")
    ap.add_argument("--alpha", default="0.001",
                    help="ridge penalty (times n; default 0.001), or auto: the one of ALPHAS "
                         "with the least cross-validated MAE on the read-out's shapes (takes "
                         "left out by fold; on these renders 0.03, which reads the known-truth "
                         "takes and the real clip worse, see docs/tracking.md)")
    ap.add_argument("--channels", default=",".join(CHANNELS),
                    help="name prefixes of the shapes the read-out gives (default: "
                         + ", ".join(CHANNELS) + ")")
    ap.add_argument("--points-only", default=",".join(POINTS_ONLY),
                    help="name prefixes of the shapes read from the network's points alone, "
                         "without the fit's weights (default: " + ", ".join(POINTS_ONLY)
                         + "; 'none': every shape uses them)")
    ap.add_argument("--coactivation-seeds", default=COACTIVATION_SEEDS,
                    help="A:B[,C:D...] or none: takes with the co-activations of "
                         "COACTIVATIONS too (not among --seeds; default "
                         + COACTIVATION_SEEDS + ")")
    ap.add_argument("--coactivation-for", default=",".join(COACTIVATION_FOR),
                    help="name prefixes of the shapes fitted with the co-activation takes too "
                         "(default: " + ", ".join(COACTIVATION_FOR) + "; the others without)")
    ap.add_argument("--coactivation-alpha", type=float, default=COACTIVATION_ALPHA,
                    help="ridge penalty of the fit with the co-activation takes (default "
                         f"{COACTIVATION_ALPHA:g})")
    ap.add_argument("--reuse-features", action="store_true",
                    help="reuse the features of an earlier run kept in --workdir (the same "
                         "torchface; for trying other --alpha / --channels)")
    ap.add_argument("--out", default=None, help="read-out file (default: the shipped one)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    from torchface import load_rig
    from torchface.video.fitting.readout import SHIPPED_FILE, VERSION, Readout, match_channels

    workdir = Path(args.workdir)
    workdir.mkdir(parents=True, exist_ok=True)

    def seed_list(text):
        return [] if text == "none" else [k for part in text.split(",")
                                          for k in range(*(int(v) for v in part.split(":")))]

    seeds, co_seeds = seed_list(args.seeds), seed_list(args.coactivation_seeds)
    if set(seeds) & set(co_seeds):
        ap.error("--seeds and --coactivation-seeds overlap (their renders share file names)")
    rig = load_rig(KT.DATA / "ict_face.npz")
    names = list(rig.names)
    head, ref3, X, Y = None, None, [], []
    t0 = time.time()
    for seed in seeds + co_seeds:
        W, lm_file, head = take(seed, workdir, names, head, seed in co_seeds)
        cached = workdir / f"rand{seed}_features_v{VERSION}.pt"
        if args.reuse_features and cached.exists():
            x, ok, ref3, point_ids, vertex_ids = torch.load(cached)
        else:
            x, ok, ref3, res = take_features(lm_file, rig, ref3)
            point_ids, vertex_ids = res.point_ids, res.vertex_ids
            torch.save((x, ok, ref3, point_ids, vertex_ids), cached)
        X.append(x[ok])
        Y.append(torch.as_tensor(W)[ok])
        print(f"take {seed}: {int(ok.sum())} frames ({time.time() - t0:.0f} s)", flush=True)
    channels = match_channels(names, args.channels)
    give = [names.index(c) for c in channels]
    n = len(seeds)
    alpha = choose_alpha(X[:n], Y[:n], give) if args.alpha == "auto" else float(args.alpha)
    points_only = [] if args.points_only == "none" else match_channels(names, args.points_only)
    kw = dict(ref3=ref3, point_ids=point_ids, vertex_ids=vertex_ids, names=names, alpha=alpha,
              channels=channels, points_only=points_only)
    model = Readout.fit(torch.cat(X[:n]), torch.cat(Y[:n]), takes=len(X), **kw)
    if co_seeds:
        both = Readout.fit(torch.cat(X), torch.cat(Y), takes=len(X),
                           **(kw | {"alpha": args.coactivation_alpha}))
        model = with_columns(model, both, match_channels(names, args.coactivation_for))
    out = Path(args.out) if args.out else SHIPPED_FILE
    out.parent.mkdir(parents=True, exist_ok=True)
    model.save(out)
    print(f"{out}: {len(seeds)} takes and {len(co_seeds)} co-activation takes, "
          f"{sum(len(x) for x in X)} frames, "
          f"{model.coef.shape[0]} features, alpha {alpha:g}, gives {len(channels)} shapes")


if __name__ == "__main__":
    main()
