"""The focal estimate on a clip and on its mirror: is it the same, and does it know when it
cannot see?

For every real clip at hand (py-feat's test media: ``single_face.mp4``,
``WolfgangLanger_Pexels.mp4``, ``face_noface.mov``, ``noface_face.mov``, ``no_face.mp4``, and
any ``--clip``), the landmark network (``torchface.video.detect_landmarks``, the 478-point
FaceLandmarker where installed) runs once on the clip and once on its mirror (each frame
flipped with ``cv2.flip`` before the network, not the landmarks); the tracks are cached in
``--work``. The calibration frames are picked as :class:`~torchface.video.tracking.tracker.
SequenceTracker` picks them (:func:`~torchface.video.tracking.calibration.calibration_window`
with the default options) and the focal length estimated on them:

* *before*: the earlier ``estimate_focal`` (kept here verbatim as :func:`legacy_estimate_focal`):
  the least rigid-fit error over ``FOCAL_GRID`` x max(W, H), parabola refined;
* *after*: :func:`~torchface.video.tracking.calibration.focal_evidence` (the error with the
  field-of-view prior, its information measure and the fallback to the prior's median).

Per clip: the focal length (px, and as horizontal field of view), the clip / mirror ratio, the
head's distance (median over 48 calibration frames of ``|t|``, cm, the rig's units) and mean
``jawForward`` of the fit with that focal length (the calibration, then the joint fit of those
frames; no read-out, which does not touch jawForward), and the error curve's evidence: the
relative error ``e / min(e) - 1`` over the grid, its curvature in log focal and the
information ratio (docs/tracking.md, "The focal estimate when the head barely moves").
``--kt DIR``: also the rendered known-truth takes of ``track_known_truth.py`` (``takeN.mp4``
there, true focal from its ``TAKES``), whose true focal length is known.

``--weights CLIP [CLIP ...]``: ``torchface.track(CLIP)`` (defaults, 1 torch thread) with the
earlier estimate and with the new one (one process, the same working tree), and how much the
weights change; both runs are cached in ``--work`` (delete ``*_track_*.npz`` to rerun).

    python benchmarks/focal_mirror.py --work /tmp/focal_mirror [--kt /tmp/kt] \\
        [--out benchmarks/results/focal_mirror.md]
    python benchmarks/focal_mirror.py --work /tmp/focal_mirror \\
        --weights .media/feat/tests/data/WolfgangLanger_Pexels.mp4 \\
        .media/feat/tests/data/single_face.mp4
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
MEDIA = ROOT / ".media" / "feat" / "tests" / "data"
VIDEO_SUFFIXES = (".mp4", ".mov", ".avi", ".mkv", ".webm")


def legacy_estimate_focal(solver, points, image_size, max_frames: int = 48) -> float:
    """The estimate before the prior (verbatim): the least rigid-fit error over the grid,
    parabola refined in log focal; the solver's camera left at it."""
    from torchface.video.tracking.calibration import FOCAL_GRID

    if points.shape[0] > max_frames:
        points = points[torch.linspace(0, points.shape[0] - 1, max_frames).long()]
    base = max(image_size)
    cx, cy = (float(v) / 2 for v in image_size)
    errs = []
    for g in FOCAL_GRID:
        f = g * base
        solver.set_camera(torch.tensor([[f, 0, cx], [0, f, cy], [0, 0, 1]]))
        errs.append(solver.rigid_residual(points))
    k = int(np.argmin(errs))
    logf = np.log(np.asarray(FOCAL_GRID) * base)
    best = float(logf[k])
    if 0 < k < len(errs) - 1:
        a, b, c = errs[k - 1], errs[k], errs[k + 1]
        den = a - 2 * b + c
        if den > 0:
            h = (logf[k + 1] - logf[k - 1]) / 2
            best = float(logf[k] + np.clip(0.5 * h * (a - c) / den, -h, h))
    f = float(np.exp(best))
    solver.set_camera(torch.tensor([[f, 0, cx], [0, f, cy], [0, 0, 1]]))
    return f


def landmarks(clip: Path, mirror: bool, work: Path):
    """The clip's landmark track (its mirror's: every frame flipped before the network),
    cached in ``work``."""
    import cv2

    from torchface.video import detect_landmarks, open_frames, read_landmarks, write_landmarks

    path = work / f"{clip.stem}{'_mirror' if mirror else ''}.npz"
    if path.exists():
        return read_landmarks(path)
    t0 = time.perf_counter()
    if mirror:
        frames = open_frames(clip)
        flipped = np.stack([cv2.flip(image, 1) for _, _, image in frames])
        lt = detect_landmarks(flipped, progress=False)
        lt.fps = frames.fps
    else:
        lt = detect_landmarks(clip, progress=False)
    write_landmarks(path, lt)
    print(f"  landmarks {path.name}: {len(lt.landmarks)} frames, {int(lt.valid.sum())} faces, "
          f"{time.perf_counter() - t0:.1f} s", flush=True)
    return lt


def calibration_frames(lt, rig):
    """``(run, P, valid, frames)``: a default :class:`SequenceTracker` on the track and its
    calibration frames, stacked as the tracker stacks them."""
    from torchface.video.tracking.calibration import calibration_window
    from torchface.video.tracking.tracker import SequenceTracker

    run = SequenceTracker(lt, rig)
    pending = calibration_window(run.stream.points(0), run.options)
    P, valid = run._stack(pending)
    return run, P, valid, [item[0] for item in pending]


def fit_with(run, P, valid, frames, focal: float, rig, n: int = 48) -> dict:
    """Head distance (cm) and mean jawForward of the calibration frames fitted at ``focal``."""
    from torchface.video.tracking.calibration import calibrate

    W, H = run.stream.image_size
    run.solver.set_camera(torch.tensor([[focal, 0, W / 2], [0, focal, H / 2], [0, 0, 1]]))
    calibrate(run.solver, P, valid, frames, run.options, estimate=False, focal_source="given")
    idx = np.nonzero(valid)[0]
    idx = idx[np.linspace(0, idx.size - 1, min(n, idx.size)).round().astype(int)]
    with torch.no_grad():
        r = run.solver.solve(torch.from_numpy(P[idx]))
    pose, w = r["pose"].double().numpy(), r["weights"].double().numpy()
    return {"dist": float(np.median(np.linalg.norm(pose[:, 3:], axis=1))),
            "jaw": float(w[:, rig.index("jawForward")].mean())}


def measure(clip: Path, work: Path, rig) -> dict | None:
    from torchface.video.tracking.calibration import focal_evidence, fov_of_focal

    out = {}
    for mirror in (False, True):
        lt = landmarks(clip, mirror, work)
        run, P, valid, frames = calibration_frames(lt, rig)
        if not valid.any():
            return None
        pts = torch.from_numpy(P)[torch.from_numpy(valid)]
        size = run.stream.image_size
        t0 = time.perf_counter()
        before = legacy_estimate_focal(run.solver, pts, size)
        t1 = time.perf_counter()
        ev = focal_evidence(run.solver, pts, size)
        t2 = time.perf_counter()
        out["mirror" if mirror else "clip"] = {
            "size": size, "frames": len(frames), "faces": int(valid.sum()),
            "before": before, "before_fov": fov_of_focal(before, size),
            "before_fit": fit_with(run, P, valid, frames, before, rig),
            "ev": ev, "after": ev.focal, "after_fov": fov_of_focal(ev.focal, size),
            "after_fit": fit_with(run, P, valid, frames, ev.focal, rig),
            "s_before": t1 - t0, "s_after": t2 - t1}
    return out


def _ratio(a: float, b: float) -> str:
    return f"{a / b:.3f}"


def summary_table(rows: dict) -> list[str]:
    lines = [
        "| clip | W x H | calib. frames (faces) | before: focal clip / mirror (FOV deg) | "
        "ratio | distance cm | jawForward | after: focal clip / mirror (FOV deg) | "
        "ratio | distance cm | jawForward | source (information) |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for name, r in rows.items():
        c, m = r["clip"], r["mirror"]
        lines.append(
            f"| {name} | {c['size'][0]} x {c['size'][1]} | {c['frames']} ({c['faces']}) | "
            f"{c['before']:.0f} / {m['before']:.0f} ({c['before_fov']:.0f} / "
            f"{m['before_fov']:.0f}) | {_ratio(c['before'], m['before'])} | "
            f"{c['before_fit']['dist']:.0f} / {m['before_fit']['dist']:.0f} | "
            f"{c['before_fit']['jaw']:.3f} / {m['before_fit']['jaw']:.3f} | "
            f"{c['after']:.0f} / {m['after']:.0f} ({c['after_fov']:.0f} / {m['after_fov']:.0f}) "
            f"| {_ratio(c['after'], m['after'])} | "
            f"{c['after_fit']['dist']:.0f} / {m['after_fit']['dist']:.0f} | "
            f"{c['after_fit']['jaw']:.3f} / {m['after_fit']['jaw']:.3f} | "
            f"{c['ev'].source} ({c['ev'].information:.2f}) / {m['ev'].source} "
            f"({m['ev'].information:.2f}) |")
    return lines


def evidence_table(rows: dict) -> list[str]:
    from torchface.video.tracking.calibration import FOCAL_GRID

    head = " | ".join(f"{g:g}" for g in FOCAL_GRID)
    lines = [f"| clip | least error px | e min px | relative error at {head} (x max(W, H)) | "
             "curvature | rise | information | source |",
             "| --- | --- | --- | " + " | ".join("---" for _ in FOCAL_GRID) +
             " | --- | --- | --- | --- |"]
    for name, r in rows.items():
        for side in ("clip", "mirror"):
            ev = r[side]["ev"]
            e = np.asarray(ev.errors)
            rel = " | ".join(f"{v:.4f}" for v in e / np.nanmin(e) - 1)
            lines.append(f"| {name} {side} | {ev.least_error:.0f} | {np.nanmin(e):.3f} | {rel} | "
                         f"{ev.curvature:.3f} | {ev.rise:.4f} | {ev.information:.2f} | "
                         f"{ev.source} |")
    return lines


def truth_table(rows: dict, truth: dict) -> list[str]:
    lines = ["| take | true focal | before clip / mirror | after clip / mirror | "
             "abs log error before | after | source |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    eb, ea = [], []
    for name, r in rows.items():
        f = truth[name]
        c, m = r["clip"], r["mirror"]
        b = np.mean([abs(math.log(c["before"] / f)), abs(math.log(m["before"] / f))])
        a = np.mean([abs(math.log(c["after"] / f)), abs(math.log(m["after"] / f))])
        eb.append(b)
        ea.append(a)
        lines.append(f"| {name} | {f:.0f} | {c['before']:.0f} / {m['before']:.0f} | "
                     f"{c['after']:.0f} / {m['after']:.0f} | {b:.2f} | {a:.2f} | "
                     f"{c['ev'].source} / {m['ev'].source} |")
    lines.append(f"| mean | | | | {np.mean(eb):.2f} | {np.mean(ea):.2f} | |")
    return lines


def weights_change(clip: Path, work: Path) -> list[str]:
    """``track(clip)`` with the earlier estimate and the new one (1 torch thread)."""
    import torchface
    import torchface.video.tracking.calibration as cal

    torch.set_num_threads(1)
    new = cal.estimate_focal
    res = {}
    for name, fn in (("before", legacy_estimate_focal), ("after", new)):
        cache = work / f"{clip.stem}_track_{name}.npz"
        if not cache.exists():
            cal.estimate_focal = fn
            try:
                t0 = time.perf_counter()
                r = torchface.track(clip)
                dt = time.perf_counter() - t0
            finally:
                cal.estimate_focal = new
            np.savez(cache, weights=r.weights.double().numpy(), pose=r.pose.double().numpy(),
                     focal=float(r.camera[0, 0]), names=np.array(r.names), seconds=dt,
                     found=r.face_found.numpy())
        with np.load(cache) as d:
            res[name] = {k: d[k] for k in d.files}
    b, a = res["before"], res["after"]
    names = [str(n) for n in b["names"]]
    found = b["found"] & a["found"]
    dw = np.abs(a["weights"] - b["weights"])[found]
    per = dw.mean(0)
    top = np.argsort(-per)[:8]
    dist_b = np.linalg.norm(b["pose"][found, 3:], axis=1)
    dist_a = np.linalg.norm(a["pose"][found, 3:], axis=1)
    jf = names.index("jawForward")
    lines = [f"`torchface.track({clip.name})`, defaults, 1 torch thread: focal "
             f"{float(b['focal']):.0f} px before, {float(a['focal']):.0f} px after "
             f"({int(found.sum())} face frames).", "",
             f"* weights: max abs change {dw.max():.3f}, mean abs change {dw.mean():.4f} "
             f"(over all {len(names)} shapes and frames); frames whose largest change is "
             f"above 0.05: {float((dw.max(1) > 0.05).mean()):.1%}, above 0.1: "
             f"{float((dw.max(1) > 0.1).mean()):.1%}",
             f"* jawForward mean {b['weights'][found, jf].mean():.3f} -> "
             f"{a['weights'][found, jf].mean():.3f}; sum of weights per frame "
             f"{b['weights'][found].sum(1).mean():.2f} -> {a['weights'][found].sum(1).mean():.2f}",
             f"* head distance (median |t|) {np.median(dist_b):.1f} -> {np.median(dist_a):.1f} cm",
             "* the shapes that change most (mean abs change; mean before -> after): " +
             ", ".join(f"{names[i]} {per[i]:.3f} ({b['weights'][found, i].mean():.2f} -> "
                       f"{a['weights'][found, i].mean():.2f})" for i in top)]
    return lines


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", type=Path, required=True, help="landmark cache folder")
    ap.add_argument("--media", type=Path, default=MEDIA, help="py-feat's test media")
    ap.add_argument("--clip", type=Path, action="append", default=[], help="another clip")
    ap.add_argument("--kt", type=Path, help="track_known_truth.py's take folder (takeN.mp4)")
    ap.add_argument("--weights", type=Path, nargs="+",
                    help="compare track(CLIP)'s weights instead (one or more clips)")
    ap.add_argument("--out", type=Path, help="also write the tables here (Markdown)")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)
    args.work.mkdir(parents=True, exist_ok=True)
    command = " ".join(["python", "benchmarks/focal_mirror.py", *(argv or sys.argv[1:])])
    if args.weights is not None:
        lines = [f"`{command}`"]
        for clip in args.weights:
            lines += ["", *weights_change(clip, args.work)]
    else:
        import torchface

        torch.set_num_threads(args.threads)
        rig = torchface.load_rig("ict")
        clips = sorted(p for p in args.media.iterdir() if p.suffix.lower() in VIDEO_SUFFIXES) \
            if args.media.is_dir() else []
        clips += args.clip
        rows, skipped = {}, []
        for clip in clips:
            r = measure(clip, args.work, rig)
            if r is None:
                skipped.append(clip.name)
            else:
                rows[clip.name] = r
                print(summary_table({clip.name: r})[-1], flush=True)
        lines = [f"`{command}`", "", *summary_table(rows), "",
                 f"No face in any calibration frame: {', '.join(skipped) or 'none'}.", "",
                 "The evidence (`focal_evidence`):", "", *evidence_table(rows)]
        if args.kt is not None:
            sys.path.insert(0, str(ROOT / "benchmarks"))
            from track_known_truth import TAKES

            kt = {}
            for seed, f in TAKES:
                clip = args.kt / f"take{seed}.mp4"
                if clip.exists():
                    kt[clip.name] = (measure(clip, args.work, rig), f)
                    print(summary_table({clip.name: kt[clip.name][0]})[-1], flush=True)
            rows_kt = {k: v[0] for k, v in kt.items()}
            lines += ["", "Rendered known-truth takes (`track_known_truth.py`, 640 x 480, the "
                      "real detector):", "", *summary_table(rows_kt), "",
                      *truth_table(rows_kt, {k: v[1] for k, v in kt.items()}), "",
                      *evidence_table(rows_kt)]
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
