"""How much of each expression the landmark network's points carry, whatever fits them.

The known-truth takes of ``track_known_truth.py`` (the ICT head rendered at known weights and
head pose, run through the real landmark network) are read two ways:

* **the tracker**: :func:`torchface.track` with defaults, the rig's geometry fitted to the
  points (per shape group: Pearson r of estimate and truth);
* **a linear read-out**: the network's 468 face points (x, y), each frame similarity-aligned to
  a reference face and the take's rest frames subtracted, mapped to the true weights by ridge
  regression trained on the *other* takes (leave one take out). No geometry: whatever in the
  points moves with a shape, in any form, counts. Its r is a rough floor on what the points
  carry (a better read-out could only do better) and a ceiling on nothing.
* **a control**: the same read-out trained on truth shifted in time by a third of a take, so
  its r is what a read-out of these short takes reaches by chance;
* with ``--plain``: the read-out trained instead on takes of the *tracked* rig (the ICT face
  without eyes or mouth interior, one plain skin colour: what the detector-aware basis
  renders) and tested on the head takes: does what the network reports carry over from one
  appearance of the same shapes to another?

Where the read-out is well above the control and the tracker is not, the points carry the
shape in a form the rig's geometry does not predict: the network reports that motion
somewhere or in some direction other than the rig's vertices move.

Usage::

    python benchmarks/landmark_signal.py --workdir W            # 8 takes, about 5 minutes
    python benchmarks/landmark_signal.py --workdir W --plain --out benchmarks/results/landmark_signal.md
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import track_known_truth as KT  # noqa: E402

#: the takes of track_known_truth.py (seed, focal length in px)
TAKES = KT.TAKES
#: --plain: takes of the tracked rig itself, plain skin colour (other seeds)
PLAIN_TAKES = [(11, 900.0), (12, 700.0), (13, 1100.0), (14, 800.0), (15, 1000.0), (16, 600.0)]
REST = 20  # the schedules' neutral frames at the start
FACE = 468  # the face points (the irises left out)


def _align(points: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """``(T, P, 2)`` each frame's points similarity-aligned (translation, rotation, scale) to
    ``ref (P, 2)``, centred."""
    rc = ref - ref.mean(0)
    out = np.empty_like(points)
    for t, x in enumerate(points):
        x = x - x.mean(0)
        u, s, vt = np.linalg.svd(x.T @ rc)
        out[t] = (s.sum() / (x * x).sum()) * x @ (u @ vt)
    return out


def features(landmarks: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """``(T, 2 FACE)``: aligned face points minus the take's rest frames, in units of the
    reference's inter-ocular distance (outer eye corners, points 33 and 263)."""
    a = _align(landmarks[:, :FACE, :2].astype(np.float64), ref)
    a = a - a[:REST].mean(0)
    return a.reshape(len(a), -1) / np.linalg.norm(ref[33] - ref[263])


def read_out(train_x, train_y, test_x, alpha: float = 0.01) -> np.ndarray:
    """Ridge regression of ``train_y (n, N)`` on standardised ``train_x (n, F)``
    (penalty ``alpha n``); the prediction for ``test_x``."""
    mu, sd = train_x.mean(0), train_x.std(0) + 1e-9
    z = (train_x - mu) / sd
    ym = train_y.mean(0)
    coef = np.linalg.solve(z.T @ z + alpha * len(z) * np.eye(z.shape[1]), z.T @ (train_y - ym))
    return ((test_x - mu) / sd) @ coef + ym


def _fmt(v: float) -> str:
    return "const" if np.isnan(v) else f"{v:.2f}"


def _mean(values) -> float:
    v = np.asarray(values, np.float64)
    return float(v[~np.isnan(v)].mean()) if (~np.isnan(v)).any() else float("nan")


def group_r(names, truth, est) -> dict:
    idx = {n: i for i, n in enumerate(names)}
    out = {}
    for g, shapes in KT.GROUPS.items():
        cols = [idx[s] for s in shapes if truth[:, idx[s]].max() > 0.05]
        if cols:
            out[g] = KT._r(truth[:, cols].ravel(), est[:, cols].ravel())
    return out


def plain_takes(workdir: Path, rig, frames: int) -> tuple[list, list]:
    """Render (where missing) and detect :data:`PLAIN_TAKES` of ``rig`` (the ICT face) in one
    plain colour; ``(landmarks per take, truth per take)``."""
    from torchface.video import FaceTracker, detect_landmarks, read_landmarks, write_landmarks

    names = list(rig.names)
    colour = torch.tensor([0.78, 0.62, 0.52]).expand(rig.neutral.shape[0], 3).contiguous()
    workdir.mkdir(parents=True, exist_ok=True)
    points, truth = [], []
    for seed, focal in PLAIN_TAKES:
        rng = np.random.default_rng(seed)
        w = KT.schedule(names, frames, rng, rest=REST)[0]
        video = workdir / f"plain{seed}.mp4"
        if not video.exists():
            R = KT.euler_to_matrix(KT.head_motion(frames, rng))
            KT.render_take(video, (rig, rig.faces.long(), colour), w, R, focal=focal)
        lm_file = workdir / f"plain{seed}_auto.landmarks.npz"
        if not lm_file.exists():
            write_landmarks(lm_file, detect_landmarks(str(video), tracker=FaceTracker()))
        points.append(np.asarray(read_landmarks(lm_file).landmarks))
        truth.append(w)
    return points, truth


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workdir", required=True, help="rendered clips and landmarks (reused)")
    ap.add_argument("--takes", type=int, default=len(TAKES))
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--alpha", type=float, default=0.01, help="ridge penalty (times n)")
    ap.add_argument("--plain", action="store_true",
                    help="also: the read-out trained on plain renders of the tracked rig")
    ap.add_argument("--out", default=None, help="write the markdown table here")
    args = ap.parse_args()
    torch.set_num_threads(1)
    Path(args.workdir).mkdir(parents=True, exist_ok=True)
    from torchface import load_rig
    from torchface.video import read_landmarks

    face_rig = load_rig(KT.DATA / "ict_face.npz")
    names = list(face_rig.names)
    takes = TAKES[:args.takes]
    tracked = KT.run(takes, args.frames, {}, args.workdir, quiet=True)  # renders what is missing
    truth, points = [], []
    for seed, _ in takes:
        rng = np.random.default_rng(seed)
        truth.append(KT.schedule(names, args.frames, rng, rest=REST)[0])
        lm = read_landmarks(Path(args.workdir) / f"take{seed}_auto.landmarks.npz")
        points.append(np.asarray(lm.landmarks))
    ref = points[0][:REST, :FACE, :2].mean(0)
    x = [features(p, ref) for p in points]
    shift = args.frames // 3
    rows, summary = [], {}
    for k, (seed, focal) in enumerate(takes):
        others = [j for j in range(len(takes)) if j != k]
        tx = np.concatenate([x[j] for j in others])
        ty = np.concatenate([truth[j] for j in others])
        ty_shifted = np.concatenate([np.roll(truth[j], shift, 0) for j in others])
        r_read = group_r(names, truth[k], read_out(tx, ty, x[k], args.alpha))
        r_ctrl = group_r(names, truth[k], read_out(tx, ty_shifted, x[k], args.alpha))
        r_track = {g: v["r"] for g, v in tracked[k]["groups"].items()}
        cells = []
        for g in KT.GROUPS:
            if g not in r_read:
                cells.append("-")
                continue
            cells.append(" / ".join(_fmt(v) for v in (r_track[g], r_read[g], r_ctrl[g])))
            for name, v in (("track", r_track[g]), ("read", r_read[g]), ("ctrl", r_ctrl[g])):
                summary.setdefault(g, {}).setdefault(name, []).append(v)
        rows.append(f"| {seed} (f {focal:.0f}) | " + " | ".join(cells) + " |")
    head = ["| take | " + " | ".join(KT.GROUPS) + " |",
            "| --- | " + " | ".join("---" for _ in KT.GROUPS) + " |"]
    mean = "| mean | " + " | ".join(
        " / ".join(_fmt(_mean(summary[g][n])) for n in ("track", "read", "ctrl"))
        if g in summary else "-" for g in KT.GROUPS) + " |"
    extra = []
    if args.plain:
        px, py = plain_takes(Path(args.workdir), face_rig, args.frames)
        fx = np.concatenate([features(p, ref) for p in px])
        fy = np.concatenate(py)
        got: dict = {}
        for k in range(len(takes)):
            for g, v in group_r(names, truth[k], read_out(fx, fy, x[k], args.alpha)).items():
                got.setdefault(g, []).append(v)
        # within the plain renders, one left out
        own: dict = {}
        pf = [features(p, ref) for p in px]
        for k in range(len(px)):
            rest = [j for j in range(len(px)) if j != k]
            pred = read_out(np.concatenate([pf[j] for j in rest]),
                            np.concatenate([py[j] for j in rest]), pf[k], args.alpha)
            for g, v in group_r(names, py[k], pred).items():
                own.setdefault(g, []).append(v)
        extra = ["| read-out trained on the plain face rig, on these takes, mean | " + " | ".join(
            _fmt(_mean(got[g])) if g in got else "-" for g in KT.GROUPS) + " |",
                 "| (the same, on the plain takes, one left out, mean) | " + " | ".join(
            _fmt(_mean(own[g])) if g in own else "-" for g in KT.GROUPS) + " |"]
    text = "\n".join([
        "Cells: Pearson r with truth of the tracker (defaults) / a linear read-out of the "
        "network's points trained on the other takes / the same read-out trained on "
        f"time-shifted truth (chance); \"const\": the estimate never moves (r undefined). "
        f"{len(takes)} takes, {args.frames} frames each, ridge "
        f"alpha {args.alpha}.", "", *head, *rows, mean, *extra])
    print(text)
    if args.out:
        Path(args.out).write_text(
            "# What the landmark network's points carry (`benchmarks/landmark_signal.py`)\n\n"
            f"`python benchmarks/landmark_signal.py --workdir W{' --plain' if args.plain else ''}"
            f" --out {args.out}`\n\n"
            + text + "\n")


if __name__ == "__main__":
    main()
