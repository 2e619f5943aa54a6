"""``torchface track``: a face video (or landmark file) -> per-frame weights and an avatar."""

from __future__ import annotations

import argparse

HELP = "track a face video, images or a landmark file: weights per frame, glTF, preview"
DESCRIPTION = """\
Track the face in SOURCE (a video, an image, a folder of images, or a landmark file .npz /
OpenFace .csv) and reproduce it frame by frame with the rig's blendshapes.

Writes into OUT: weights.csv (frame,time_s,face_found,rx,ry,rz,tx,ty,tz, then one column per
shape; written as frames finish), live_link.csv (Live Link Face layout, for ARKit-named rigs),
animation.glb (glTF 2.0: mesh, morph targets, weights and head-pose animation), preview.mp4
(video with landmarks and the fitted face beside the animated rig), curves.png (main weights),
track_state.npz (the calibration, for --resume).
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("source", help="video file, image, folder of images, or landmark file")
    parser.add_argument("--rig", default="builtin",
                        help="rig: .npz, ICT FaceKit folder, folder of OBJs, or 'builtin' "
                             "(default)")
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--smooth", type=float, default=1.0,
                        help="temporal smoothing time scale in frames, 0 = off (default 1)")
    parser.add_argument("--neutral-frame", type=int, default=None, metavar="K",
                        help="frame K shows the neutral face (default: estimated)")
    parser.add_argument("--lam", type=float, default=None, help="lambda of eq (9)")
    parser.add_argument("--gamma", type=float, default=0.0, help="gamma of eq (9) (default 0)")
    parser.add_argument("--solver", choices=("exact", "lbfgs"), default="exact")
    parser.add_argument("--iterations", type=int, default=3,
                        help="pose/expression alternations per frame (default 3; 2 is about "
                             "20%% faster, a little less accurate)")
    parser.add_argument("--focal", type=float, default=None,
                        help="focal length in pixels (default max(W, H))")
    parser.add_argument("--fov", type=float, default=None, metavar="DEG",
                        help="horizontal field of view in degrees (instead of --focal; "
                             "default: the landmark file's intrinsics, else estimated)")
    parser.add_argument("--no-focal-estimate", action="store_true",
                        help="with no --focal/--fov, assume max(W, H) instead of estimating")
    parser.add_argument("--neutral-frames", default=None, metavar="A:B",
                        help="frames A..B-1 show the neutral face")
    parser.add_argument("--neutral", default=None, metavar="FILE",
                        help="the person's neutral from an earlier run (its track_state.npz)")
    parser.add_argument("--model", choices=("auto", "478", "468"), default="auto",
                        help="landmark network for videos/images (default: 478 points where "
                             "installed, else 468)")
    parser.add_argument("--fit", choices=("joint", "alternate"), default="joint",
                        help="pose and weights fitted to the image together (default) or the "
                             "older fixed alternation")
    parser.add_argument("--no-refit", action="store_true",
                        help="plain eq (9): keep the L1 penalty's shrinkage")
    parser.add_argument("--scheme", choices=("ibug68", "mediapipe468", "mediapipe478"),
                        default=None,
                        help="landmark scheme to fit (default: the source's / automatic)")
    parser.add_argument("--no-preview", action="store_true", help="skip preview.mp4")
    parser.add_argument("--resume", action="store_true",
                        help="continue an interrupted run in OUT from its last written frame")
    parser.add_argument("--chunk", type=int, default=256, help="frames per batch (default 256)")


def _settings(args) -> dict:
    return {"smooth": float(args.smooth), "lam": -1.0 if args.lam is None else float(args.lam),
            "gamma": float(args.gamma), "solver": args.solver,
            "focal": -1.0 if args.focal is None else float(args.focal),
            "iterations": int(args.iterations),
            "fov": -1.0 if getattr(args, "fov", None) is None else float(args.fov),
            "fit": getattr(args, "fit", "joint"), "refit": not getattr(args, "no_refit", False)}


def _neutral_options(args, rig) -> dict:
    """``neutral_frames`` / ``neutral`` / ``tracker`` of track_iter from the options."""
    from pathlib import Path

    import numpy as np
    import torch

    from torchface.cli import CommandError

    out = {}
    if args.neutral_frames:
        try:
            a, b = (int(v) for v in args.neutral_frames.split(":"))
        except ValueError:
            raise CommandError(f"--neutral-frames must be A:B (two frame numbers), got "
                               f"{args.neutral_frames!r}") from None
        if not 0 <= a < b:
            raise CommandError(f"--neutral-frames A:B needs 0 <= A < B, got {a}:{b}")
        out["neutral_frames"] = (a, b)
    if args.neutral:
        path = Path(args.neutral)
        try:
            with np.load(path, allow_pickle=False) as z:
                out["neutral"] = torch.from_numpy(z["neutral"]).to(rig.dtype)
        except (OSError, KeyError, ValueError) as exc:
            raise CommandError(f"--neutral {path}: not a track_state.npz with a 'neutral' "
                               f"array ({exc})") from None
    if args.model != "auto" and not str(args.source).lower().endswith((".npz", ".csv")):
        from torchface.video import FaceTracker

        out["tracker"] = FaceTracker(model=args.model)
    return out


def run(args) -> int:
    import sys
    from pathlib import Path

    import numpy as np
    import torch

    from torchface.cli import CommandError
    from torchface.export.csv import WeightsCSVWriter, read_weights_csv, write_live_link_csv
    from torchface.io.rigs import load_rig
    from torchface.video.tracker import track_iter

    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise CommandError(f"--out {out} is a file, not a folder")
    if args.smooth < 0:
        raise CommandError(f"--smooth must be >= 0, got {args.smooth}")
    if args.chunk < 1:
        raise CommandError(f"--chunk must be >= 1, got {args.chunk}")
    if args.iterations < 1:
        raise CommandError(f"--iterations must be >= 1, got {args.iterations}")
    rig = load_rig(args.rig)
    out.mkdir(parents=True, exist_ok=True)
    csv_path, state_path = out / "weights.csv", out / "track_state.npz"
    settings = _settings(args)

    neutral, start = None, 0
    if args.resume and csv_path.exists():
        writer = WeightsCSVWriter(csv_path, rig.names, resume=True)
        start = writer.next_frame
        if state_path.exists():
            st = np.load(state_path, allow_pickle=False)
            old = {k: st[k].item() for k in settings if k in st.files}
            if old and old != {k: settings[k] for k in old}:
                writer.close()
                raise CommandError(
                    f"cannot resume {out}: it was tracked with other settings {old}; run "
                    "again without --resume or with the same options")
            neutral = torch.from_numpy(st["neutral"]).to(rig.dtype)
            if args.focal is None and args.fov is None and "camera" in st.files:
                args.focal = float(st["camera"][0, 0])  # the (maybe estimated) camera
    else:
        if args.resume:
            print(f"torchface track: nothing to resume in {out}; starting afresh", file=sys.stderr)
        writer = WeightsCSVWriter(csv_path, rig.names)
    if args.focal is not None and args.fov is not None:
        raise CommandError("give --focal or --fov, not both")
    try:
        extra = _neutral_options(args, rig)
    except ValueError as exc:
        raise CommandError(str(exc)) from None
    if neutral is not None:
        extra.pop("neutral", None)
    keep_landmarks = not args.no_preview
    acc = {"frames": [], "landmarks": [], "fitted": []}
    info: dict = {}
    n_rows = 0
    try:
        for chunk in track_iter(args.source, rig, smooth=args.smooth,
                                neutral_frame=args.neutral_frame, solver=args.solver,
                                lam=args.lam, gamma=args.gamma, focal=args.focal,
                                scheme=args.scheme, chunk_size=args.chunk, start=start,
                                iterations=args.iterations, fov=args.fov, fit=args.fit,
                                refit=not args.no_refit,
                                estimate_focal=not args.no_focal_estimate,
                                **{"neutral": neutral, **extra}, progress=None, info=info):
            if n_rows == 0 and not (args.resume and state_path.exists()):
                sol = info["solver"]
                np.savez(state_path, neutral=sol.lifter.neutral.cpu().numpy(),
                         camera=sol.camera.cpu().numpy(), scheme=np.str_(info["scheme"]),
                         fps=np.float64(info["fps"]),
                         image_size=np.asarray(info["image_size"], np.int64),
                         **{k: np.asarray(v) for k, v in settings.items()})
            writer.write(chunk.frames, chunk.times, chunk.face_found, chunk.pose, chunk.weights)
            n_rows += len(chunk)
            if keep_landmarks:
                acc["frames"].append(chunk.frames.numpy())
                acc["landmarks"].append(chunk.landmarks.numpy())
                acc["fitted"].append(chunk.fitted.numpy())
    finally:
        writer.close()
    if not info:
        raise CommandError("nothing was tracked")

    data = read_weights_csv(csv_path)
    T = len(data["frame"])
    if T == 0:
        raise CommandError(f"{args.source}: no frames were tracked")
    found = data["face_found"]
    if not found.any():
        print(f"torchface track: warning: no face found in any of the {T} frames",
              file=sys.stderr)
    sol = info["solver"]
    fps = float(info["fps"])

    from torchface.export.gltf import write_animation_glb
    from torchface.export.video import write_curves_png

    yfov = 2.0 * float(np.arctan(info["image_size"][1] / (2.0 * float(sol.camera[1, 1]))))
    write_animation_glb(out / "animation.glb", rig, data["weights"], pose=data["pose"], fps=fps,
                        times=data["time_s"], yfov=yfov)
    write_curves_png(out / "curves.png", data["weights"], rig.names, data["time_s"], found)
    wrote_ll = write_live_link_csv(out / "live_link.csv", rig.names, data["time_s"],
                                   data["weights"], data["pose"], fps)

    if not args.no_preview:
        from torchface.export.video import write_preview

        lm = fit = None
        if acc["frames"]:
            frames = np.concatenate(acc["frames"])
            lm_new = np.concatenate(acc["landmarks"])
            fit_new = np.concatenate(acc["fitted"])
            lm = np.full((T, *lm_new.shape[1:]), np.nan, np.float32)
            fit = np.full((T, *fit_new.shape[1:]), np.nan, np.float32)
            pos = np.searchsorted(data["frame"], frames)
            lm[pos], fit[pos] = lm_new, fit_new
        if fit is not None:
            # frames from an earlier run (--resume): their fitted landmarks from the CSV
            miss = ~np.isfinite(fit).all((1, 2))
            if miss.any():
                w = torch.from_numpy(data["weights"][miss]).to(rig.dtype)
                p = torch.from_numpy(data["pose"][miss]).to(rig.dtype)
                fit[miss] = sol.project_fitted(p, w).numpy()
        write_preview(out / "preview.mp4", rig, data["weights"], data["pose"], sol.camera,
                      info["image_size"], fps=fps, frames=info.get("frame_source"),
                      face_found=found, landmarks=lm, fitted=fit, progress=None)

    n_found = int(found.sum())
    extra = ", live_link.csv" if wrote_ll else ""
    print(f"tracked {T} frames ({n_found} with a face) -> {out}/weights.csv{extra}, "
          f"animation.glb, curves.png" + ("" if args.no_preview else ", preview.mp4"))
    return 0
