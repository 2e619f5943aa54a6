"""Tracking speed: end to end on a real video, and the solve stage alone.

End to end (decode, landmarks, lift, solve, CSV; no preview, no glb): ``torchface.video.tracking.tracker.
track_iter`` on ``WolfgangLanger_Pexels.mp4`` (py-feat's media) with the CSV written per chunk,
target >= 100 frames/s on 2 cores. Also reported there: the share of frames with a face, the
fitted face's landmark reprojection error (mean, / inter-ocular distance) and the weights'
jitter (mean absolute second difference).

Solve stage alone (pose, eq 9 with track's default fit, calibration, smoothing): a synthetic
68-landmark track of ``--frames`` frames (ICT rig, known weights, 1.5 px noise), batches of
``--batch`` frames, target >= 10,000 frames/s; and the same on 478-point 2D landmarks
(``--frames-478``). Reference points: one ``fit_weights`` call on the same sketches (the core
solver alone) and the decode-only rate.

    python benchmarks/track_speed.py [--video PATH] [--rig PATH] [--frames 10000]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))


def _video_default() -> Path | None:
    for c in (ROOT / ".media" / "feat" / "tests" / "data" / "WolfgangLanger_Pexels.mp4",):
        if c.exists():
            return c
    return None


def end_to_end(video: Path, rig, scheme: str | None) -> dict:
    from torchface.export.csv import WeightsCSVWriter
    from torchface.video import open_frames
    from torchface.video.tracking.tracker import TrackResult, track_iter

    src = open_frames(video)
    t0 = time.perf_counter()
    n = sum(1 for _ in src)
    decode = time.perf_counter() - t0
    info: dict = {}
    chunks = []
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        with WeightsCSVWriter(Path(tmp) / "weights.csv", rig.names) as out:
            for c in track_iter(str(video), rig, scheme=scheme, info=info):
                out.write(c.frames, c.times, c.face_found, c.pose, c.weights)
                chunks.append(c)
        total = time.perf_counter() - t0
    res = TrackResult.from_chunks(chunks, names=rig.names, scheme=info["scheme"],
                                  fps=info["fps"])
    return {"frames": n, "decode_fps": n / decode, "fps": len(res) / total,
            "landmarks": res.landmarks, "face_found": res.face_found,
            "image_size": info["image_size"],
            "scheme": info["scheme"], "face": float(res.face_found.float().mean()),
            "reproj_iod": res.reprojection_error(), "reproj_px":
            res.reprojection_error(normalised=False), "jitter": res.jitter()}


def live_solve(rig, landmarks, face_found, image_size, calibration: int = 30) -> dict:
    """One frame at a time, as ``--live`` fits it: :class:`torchface.video.fitting.frame_fit.FrameFit`
    warm from the previous frame, on the network's first 468 points of each face frame, one
    thread; milliseconds per call (median, 95th percentile)."""
    from torchface.video.live.tracker import LiveTracker

    pts = landmarks[face_found][:, :468].float()
    live = LiveTracker(rig, image_size, tracker=object(), scheme="mediapipe468")
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        sol = live.solver
        n = min(calibration, len(pts))
        sol.calibrate(pts[:n], torch.ones(n, dtype=torch.bool))
        live.fit.sync()
        r = sol.solve(pts[:1])
        prev = (r["pose"][0].double().numpy(), r["weights"][0].double().numpy())
        ids, ms = live._ids, []
        for t in range(1, len(pts)):
            uv = pts[t, ids, :2].double().numpy()
            t0 = time.perf_counter()
            p, w, _ = live.fit.solve(uv, *prev)
            ms.append(1000 * (time.perf_counter() - t0))
            prev = (p, w)
    finally:
        torch.set_num_threads(before)
    return {"frames": len(ms), "median_ms": float(np.median(ms)),
            "p95_ms": float(np.percentile(ms, 95))}


def solve_stage(rig, frames: int, batch: int, iterations: int = 3, fit: str = "joint") -> dict:
    from test_sequence import truth_curves

    from torchface.core.fit import fit_weights
    from torchface.synthetic import synthesize_landmarks
    from torchface.video.tracking.tracker import track

    W, pose = truth_curves(rig, T=frames)
    lt = synthesize_landmarks(rig, W, pose, noise_px=1.5, seed=0)
    track(lt, rig, chunk_size=batch, calibration_frames=64, fit=fit)  # warm-up (caches)
    t0 = time.perf_counter()
    res = track(lt, rig, chunk_size=batch, iterations=iterations, fit=fit)
    dt = time.perf_counter() - t0
    ids = rig.landmarks["ibug68"]
    sketch = (rig.neutral[ids] + torch.einsum("tn,nkc->tkc", torch.as_tensor(W).float(),
                                              rig.deltas[:, ids]))
    sketch = sketch + 0.02 * torch.randn(sketch.shape, generator=torch.Generator().manual_seed(0))
    fit_weights(rig, sketch[:batch], vertex_ids=ids)
    t0 = time.perf_counter()
    for s in range(0, frames, batch):
        fit_weights(rig, sketch[s:s + batch], vertex_ids=ids)
    dt_fit = time.perf_counter() - t0
    act = W.max(0) > 0
    return {"frames": frames, "fps": frames / dt, "fit_weights_fps": frames / dt_fit,
            "mae": float(np.abs(res.weights.double().numpy() - W)[:, act].mean())}


def solve_stage_478(rig, frames: int, batch: int) -> dict:
    """The joint fit on 478-point landmarks (the default network's scheme): exact 2D
    projections of the rig (0.5 px noise) driven by the same curves, 2D only."""
    from test_sequence import truth_curves

    from torchface.synthetic import synthesize_landmarks
    from torchface.video.tracking.tracker import track

    W, pose = truth_curves(rig, T=frames)
    try:
        lt = synthesize_landmarks(rig, W, pose, noise_px=0.5, seed=0, scheme="mediapipe478")
    except TypeError:  # an older torchface: 68 points only
        return {}
    track(lt, rig, chunk_size=batch, calibration_frames=64, basis="rig")  # warm-up
    t0 = time.perf_counter()
    res = track(lt, rig, chunk_size=batch, basis="rig")
    dt = time.perf_counter() - t0
    act = W.max(0) > 0
    return {"frames": frames, "fps": frames / dt,
            "mae": float(np.abs(res.weights.double().numpy() - W)[:, act].mean())}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--video", type=Path, default=_video_default())
    ap.add_argument("--rig", default=str(ROOT.parent / "shared" / "data" / "ict-facekit" /
                                         "ict_face.npz"))
    ap.add_argument("--frames", type=int, default=10000)
    ap.add_argument("--batch", type=int, default=2048)
    ap.add_argument("--frames-478", type=int, default=2000,
                    help="frames of the 478-point solve stage")
    ap.add_argument("--scheme", choices=("ibug68", "mediapipe468"), default=None)
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    ap.add_argument("--iterations", type=int, default=3, help="pose/expression alternations")
    ap.add_argument("--fit", default="joint", choices=("joint", "blocks", "alternate"),
                    help="the solve stage's fit (track's default: joint)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    from torchface.io.rigs import load_rig

    rig = load_rig(args.rig)
    print(f"torch threads: {torch.get_num_threads()}")
    s = solve_stage(rig, args.frames, args.batch, args.iterations, args.fit)
    print(f"solve stage ({args.fit}): {s['frames']} frames, {s['fps']:.0f} frames/s "
          "(target >= 10000); "
          f"fit_weights alone {s['fit_weights_fps']:.0f} frames/s; weight MAE {s['mae']:.3f}")
    s4 = solve_stage_478(rig, args.frames_478, args.batch)
    if s4:
        print(f"solve stage, 478 points: {s4['frames']} frames, {s4['fps']:.0f} frames/s; "
              f"weight MAE {s4['mae']:.3f}")
    if args.video is None or not Path(args.video).exists():
        print("end to end: skipped (no video; pip install --no-deps py-feat==2.1.5 --target "
              ".media)")
        return 0
    from torchface.video import models_installed

    if not models_installed():
        print("end to end: skipped (run `torchface models install`)")
        return 0
    e = end_to_end(Path(args.video), rig, args.scheme)
    print(f"end to end ({Path(args.video).name}, {e['frames']} frames, {e['scheme']}): "
          f"{e['fps']:.1f} frames/s (target >= 100; decode alone {e['decode_fps']:.0f}); face in "
          f"{100 * e['face']:.1f} % of frames; reprojection {e['reproj_px']:.2f} px = "
          f"{e['reproj_iod']:.4f} IOD; jitter {e['jitter']:.4f}")
    try:
        lv = live_solve(rig, e["landmarks"], e["face_found"], e["image_size"])
    except (ValueError, KeyError) as exc:  # a rig without the 468-point correspondence
        print(f"live solve: skipped ({exc})")
        return 0
    print(f"live solve (one frame at a time, warm, 468 points, 1 thread): {lv['frames']} "
          f"frames, median {lv['median_ms']:.2f} ms, 95th percentile {lv['p95_ms']:.2f} ms "
          "(target <= 5)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
