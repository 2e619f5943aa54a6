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
track_state.npz (the calibration, for --resume), confidence.csv (per frame: face-mesh
score, reprojection error). --faces all: one folder per face and faces.csv; --live: a
camera, stream or file in real time, tracked causally (see docs/video-guide.md).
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
    parser.add_argument("--scheme", choices=("ibug68", "mediapipe468"), default=None,
                        help="landmark scheme to fit (default: the source's / automatic)")
    parser.add_argument("--no-preview", action="store_true", help="skip preview.mp4")
    parser.add_argument("--resume", action="store_true",
                        help="continue an interrupted run in OUT from its last written frame")
    parser.add_argument("--chunk", type=int, default=256, help="frames per batch (default 256)")
    parser.add_argument("--units", choices=("m", "cm", "mm"), default=None,
                        help="the rig's length units, where its files do not say")
    parser.add_argument("--mesh", default=None,
                        help="glTF rig: the mesh whose morph targets are the shapes")
    parser.add_argument("--names", choices=("arkit", "facs"), default=None,
                        help="also write weights_arkit.csv / weights_facs.csv: the weights in "
                             "ARKit or FACS AU names (torchface.names)")
    parser.add_argument("--live", action="store_true",
                        help="SOURCE is a camera index, a stream URL or a video file played in "
                             "real time: track causally, print each frame's latency")
    parser.add_argument("--latency", type=float, default=33.0, metavar="MS",
                        help="--live: lag budget of the causal (One-Euro) filter in ms, 0 = "
                             "off (default 33)")
    parser.add_argument("--max-frames", type=int, default=None, metavar="N",
                        help="--live: stop after N frames")
    parser.add_argument("--faces", default="largest", metavar="largest|all|N",
                        help="which faces: the largest (default), all (one folder per face, "
                             "ids kept across frames, faces.csv), or the face with id N")


def _settings(args) -> dict:
    return {"smooth": float(args.smooth), "lam": -1.0 if args.lam is None else float(args.lam),
            "gamma": float(args.gamma), "solver": args.solver,
            "focal": -1.0 if args.focal is None else float(args.focal),
            "iterations": int(args.iterations)}


def run(args) -> int:
    if getattr(args, "live", False):
        from torchface.cli.track_live import run_live

        return run_live(args)
    from torchface.video.faces import parse_faces
    from torchface.video.landmark_files import is_landmark_file

    faces = parse_faces(getattr(args, "faces", "largest"))
    if faces == "all":
        from torchface.cli.track_faces import run_all_faces

        return run_all_faces(args, run)
    face_tracker = None
    if faces != "largest" and is_landmark_file(args.source):
        from torchface.cli import CommandError

        raise CommandError(f"{args.source}: --faces {faces} needs a video or images (a "
                           "landmark file holds one face)")
    if not is_landmark_file(args.source):
        from torchface.video.faces import SelectedFaceTracker, largest_face_tracker

        face_tracker = largest_face_tracker() if faces == "largest" else \
            SelectedFaceTracker(faces)
    track_clip(args, tracker=face_tracker)
    seen = getattr(face_tracker, "max_faces", 0)
    if seen > 1:
        import sys

        which = "the largest" if faces == "largest" else f"face {faces}"
        print(f"torchface track: note: up to {seen} faces in a frame; tracked {which} "
              "(--faces all tracks each)", file=sys.stderr)
    return 0


def track_clip(args, *, rig=None, tracker=None) -> dict:
    """Everything ``torchface track`` does for one clip, from its parsed arguments.

    ``torchface batch`` calls this for each clip so that a batch gives the same weights as
    single runs. ``rig`` (a loaded :class:`~torchface.core.rig.BlendshapeRig`) and ``tracker``
    (a :class:`~torchface.video.FaceTracker`, reset by the caller) let a worker reuse what it
    loaded for earlier clips; by default both are made from ``args``.

    Returns:
        dict with ``frames`` (rows in ``weights.csv``), ``faces`` (rows with a face) and
        ``out`` (the output folder).

    Raises:
        CommandError, ValueError, FileNotFoundError: a user error (one line).
    """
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
    if rig is None:
        rig = load_rig(args.rig, units=args.units, mesh=args.mesh)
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
    else:
        if args.resume:
            print(f"torchface track: nothing to resume in {out}; starting afresh", file=sys.stderr)
        writer = WeightsCSVWriter(csv_path, rig.names)
    keep_landmarks = not args.no_preview
    acc = {"frames": [], "landmarks": [], "fitted": []}
    info: dict = {}
    n_rows = 0
    conf = None  # confidence.csv
    if tracker is not None and not hasattr(tracker, "scores"):
        from torchface.export.confidence import ScoreRecorder

        tracker = ScoreRecorder(tracker)
    try:
        for chunk in track_iter(args.source, rig, smooth=args.smooth,
                                neutral_frame=args.neutral_frame, solver=args.solver,
                                lam=args.lam, gamma=args.gamma, focal=args.focal,
                                scheme=args.scheme, chunk_size=args.chunk, start=start,
                                iterations=args.iterations,
                                tracker=tracker,
                                neutral=neutral, progress=None, info=info):
            if n_rows == 0 and not (args.resume and state_path.exists()):
                sol = info["solver"]
                np.savez(state_path, neutral=sol.lifter.neutral.cpu().numpy(),
                         camera=sol.camera.cpu().numpy(), scheme=np.str_(info["scheme"]),
                         fps=np.float64(info["fps"]),
                         image_size=np.asarray(info["image_size"], np.int64),
                         **{k: np.asarray(v) for k, v in settings.items()})
            writer.write(chunk.frames, chunk.times, chunk.face_found, chunk.pose, chunk.weights)
            if conf is None:
                from torchface.export.confidence import ConfidenceCSVWriter
                from torchface.video.tracker import EYE_CORNERS

                conf = ConfidenceCSVWriter(out / "confidence.csv", EYE_CORNERS[info["scheme"]],
                                           resume=bool(args.resume and start > 0))
                # the tracker saw every frame in order from the first one the stream read
                first_read = 0 if neutral is None else max(0, start - info["margin"])
            rec = getattr(tracker, "scores", None)
            conf.write(chunk, None if rec is None else
                       (lambda f, rec=rec, o=first_read: rec[f - o] if 0 <= f - o < len(rec)
                        else None))
            n_rows += len(chunk)
            if keep_landmarks:
                acc["frames"].append(chunk.frames.numpy())
                acc["landmarks"].append(chunk.landmarks.numpy())
                acc["fitted"].append(chunk.fitted.numpy())
    finally:
        writer.close()
        if conf is not None:
            conf.close()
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
    if args.names is not None:
        from torchface.names import convert_weights

        conv, conv_names = convert_weights(data["weights"], rig.names, args.names)
        with WeightsCSVWriter(out / f"weights_{args.names}.csv", conv_names) as w_conv:
            w_conv.write(data["frame"], data["time_s"], found, data["pose"], conv.numpy())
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
        images = info.get("frame_source")
        if images is None:  # --faces all: a face's landmarks, drawn over the source's frames
            images = getattr(args, "_preview_frames", None)
        write_preview(out / "preview.mp4", rig, data["weights"], data["pose"], sol.camera,
                      info["image_size"], fps=fps, frames=images,
                      face_found=found, landmarks=lm, fitted=fit, progress=None)

    n_found = int(found.sum())
    extra = ", live_link.csv" if wrote_ll else ""
    print(f"tracked {T} frames ({n_found} with a face) -> {out}/weights.csv{extra}, "
          f"animation.glb, curves.png" + ("" if args.no_preview else ", preview.mp4"))
    return {"frames": T, "faces": n_found, "out": out}
