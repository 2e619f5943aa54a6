"""``torchface track``: a face video (or landmark file) -> per-frame weights and an avatar."""

from __future__ import annotations

import argparse

from torchface.cli._safety import image_size, number

HELP = "track a face video, images or a landmark file: weights per frame, glTF, preview"
DESCRIPTION = """\
Track the face in SOURCE (a video, an image, a folder of images, or a landmark file .npz /
OpenFace .csv) and reproduce it frame by frame with the rig's blendshapes.

Writes into OUT: weights.csv (frame,time_s,face_found,rx,ry,rz,tx,ty,tz, then one column per
shape; written as frames finish), live_link.csv (Live Link Face layout, for ARKit-named rigs),
animation.glb (glTF 2.0: mesh, morph targets, weights and head-pose animation), preview.mp4
(video with landmarks and the fitted face beside the animated rig), curves.png (main weights),
track_state.npz (the calibration, for --resume), run.json (what identifies the run: source and
rig content hashes, the options), confidence.csv (per frame: face-mesh score, reprojection
error). OUT is locked while a run writes into it; an earlier run's outputs in OUT are removed
first (--resume keeps the rows of the same run and refuses another source, rig or options).
--faces all: one folder per face and faces.csv; --live: a camera, stream or file in real time,
tracked causally (see docs/video-guide.md).
"""

#: everything a run writes into OUT (removed before a fresh run, so none is left over)
OUTPUTS = ("weights.csv", "live_link.csv", "animation.glb", "preview.mp4", "curves.png",
           "track_state.npz", "run.json", "weights_arkit.csv", "weights_facs.csv",
           "confidence.csv")
#: what is rebuilt from weights.csv at the end of every run (removed first on --resume too)
DERIVED = ("live_link.csv", "animation.glb", "preview.mp4", "curves.png", "weights_arkit.csv",
           "weights_facs.csv")
#: at most this many points per curve in curves.png (a long track is drawn as its envelope)
CURVE_POINTS = 4000


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("source", help="video file, image, folder of images, or landmark file")
    parser.add_argument("--rig", default="builtin",
                        help="rig: .npz, ICT FaceKit folder, folder of OBJs, or 'builtin' "
                             "(default)")
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--smooth", type=number(float, min=0, max=1000,
                                                why="frames; the smoothing window grows with it"),
                        default=1.0,
                        help="temporal smoothing time scale in frames, 0 = off (default 1)")
    parser.add_argument("--neutral-frame", type=number(int, min=0), default=None, metavar="K",
                        help="frame K shows the neutral face (default: estimated)")
    parser.add_argument("--lam", type=number(float, min=0, max=1e6,
                                             why="far past the point where every weight is 0"),
                        default=None, help="lambda of eq (9)")
    parser.add_argument("--gamma", type=number(float, min=0, max=1e6,
                                               why="far past the point where every weight is 0"),
                        default=0.0, help="gamma of eq (9) (default 0)")
    parser.add_argument("--solver", choices=("exact", "lbfgs"), default="exact")
    parser.add_argument("--iterations", type=number(int, min=1, max=100), default=3,
                        help="pose/expression alternations per frame (default 3; 2 is about "
                             "20%% faster, a little less accurate)")
    parser.add_argument("--focal", type=number(float, min=0, min_open=True, max=1e7,
                                               why="pixels"),
                        default=None, help="focal length in pixels (default: the landmark "
                                           "file's intrinsics, else estimated)")
    parser.add_argument("--fov", type=number(float, min=1, max=179, why="degrees"),
                        default=None, metavar="DEG",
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
    parser.add_argument("--units", choices=("m", "cm", "mm"), default=None,
                        help="the rig's length units, where its files do not say")
    parser.add_argument("--mesh", default=None,
                        help="glTF rig: the mesh whose morph targets are the shapes")
    parser.add_argument("--names", choices=("arkit", "facs"), default=None,
                        help="also write weights_arkit.csv / weights_facs.csv: the weights in "
                             "ARKit or FACS AU names (torchface.names)")
    parser.add_argument("--image-size", type=image_size, default=None, metavar="WxH",
                        help="frame size in pixels of a landmark file that does not record it "
                             "(OpenFace CSV), e.g. 1280x720")
    parser.add_argument("--no-preview", action="store_true", help="skip preview.mp4")
    parser.add_argument("--resume", action="store_true",
                        help="continue an interrupted run in OUT from its last written frame")
    parser.add_argument("--chunk", type=number(int, min=1, max=65536,
                                               why="frames held in memory per batch"),
                        default=256, help="frames per batch (default 256)")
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
            "iterations": int(args.iterations),
            "fov": -1.0 if getattr(args, "fov", None) is None else float(args.fov),
            "fit": getattr(args, "fit", "joint"), "refit": not getattr(args, "no_refit", False)}


def _neutral_options(args, rig) -> dict:
    """``neutral_frames`` / ``neutral`` of track_iter from the options."""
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
    return out


def _envelope(blocks, T: int, points: int):
    """Times, weights and face flags of a track for plotting, at most ``points`` rows: a long
    track is cut into buckets and each bucket drawn by its minimum and maximum (peaks kept)."""
    import numpy as np

    if T <= points:
        parts = list(blocks)
        return (np.concatenate([p["time_s"] for p in parts]),
                np.concatenate([p["weights"] for p in parts]),
                np.concatenate([p["face_found"] for p in parts]))
    n_b = points // 2
    size = -(-T // n_b)
    n_b = -(-T // size)
    t_lo, t_hi = np.full(n_b, np.nan), np.full(n_b, np.nan)
    w_lo = w_hi = None
    found = np.ones(n_b, bool)
    for p in blocks:
        b = (p["frame"] // size).astype(np.int64)
        w = p["weights"]
        if w_lo is None:
            w_lo = np.full((n_b, w.shape[1]), np.inf)
            w_hi = np.full((n_b, w.shape[1]), -np.inf)
        np.minimum.at(w_lo, b, w)
        np.maximum.at(w_hi, b, w)
        np.fmin.at(t_lo, b, p["time_s"])
        np.fmax.at(t_hi, b, p["time_s"])
        np.logical_and.at(found, b, p["face_found"])
    keep = np.isfinite(t_lo)
    t = np.stack([t_lo[keep], t_hi[keep]], 1).reshape(-1)
    w = np.stack([w_lo[keep], w_hi[keep]], 1).reshape(-1, w_lo.shape[1])
    f = np.repeat(found[keep], 2)
    # a one-frame bucket has equal times: nudge so times still increase
    same = np.r_[False, np.diff(t) <= 0]
    t[same] = t[np.flatnonzero(same) - 1] + 1e-9
    return t, w, f


def _plot_memory():
    """Agg draws a long track's min/max envelope (a dense zig-zag) with memory that grows with
    the area it covers; drawing the path in chunks keeps it flat."""
    import matplotlib

    return matplotlib.rc_context({"agg.path.chunksize": 500})


def _open_source(args, source):
    """A landmark file as a stream (memory independent of its length), else the path."""
    from torchface.cli import CommandError
    from torchface.video.landmark_files import is_landmark_file

    if source.is_file() and is_landmark_file(source):
        from torchface.video.landmark_stream import open_landmark_stream

        stream = open_landmark_stream(source, image_size=args.image_size)
        if args.neutral_frame is not None:
            k = args.neutral_frame
            if k >= len(stream):
                raise CommandError(f"--neutral-frame {k}: {source} has {len(stream)} frames "
                                   f"(0..{len(stream) - 1})")
            if not stream.valid[k]:
                raise CommandError(f"--neutral-frame {k}: {source} has no face in frame {k}")
        return stream
    if args.image_size is not None:
        raise CommandError("--image-size is for landmark files (a video's or image's frames "
                           "have their own size)")
    return str(source)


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

        face_tracker = largest_face_tracker(model=getattr(args, "model", "auto")) \
            if faces == "largest" else SelectedFaceTracker(faces)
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
    from pathlib import Path

    from torchface.cli import CommandError
    from torchface.cli._safety import OutputLock, check_output_files, prepare_out
    from torchface.io.rigs import load_rig

    source = Path(args.source)
    if not source.exists():
        raise CommandError(f"{source}: no such file or folder")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise CommandError(f"--out {out} is a file, not a folder")
    if rig is None:
        rig = load_rig(args.rig, units=args.units, mesh=args.mesh)
    src = _open_source(args, source)
    created = not out.exists()
    prepare_out(out)
    lock = OutputLock(out, getattr(args, "_command_line", "torchface track"))
    try:
        lock.acquire()
    except BaseException:
        if created:
            _rmdir_quietly(out)
        raise
    try:
        check_output_files(out, OUTPUTS)
        return _run_locked(args, rig, source, src, out, tracker, lock.took_over)
    finally:
        lock.release()
        if created:
            _rmdir_quietly(out)  # only when the run left nothing in it (rmdir of an empty one)


def _rmdir_quietly(path) -> None:
    import contextlib

    with contextlib.suppress(OSError):
        path.rmdir()


def _run_locked(args, rig, source, src, out, tracker=None, took_over=None) -> dict:
    import json
    import sys

    import numpy as np
    import torch

    from torchface.cli import CommandError
    from torchface.cli._safety import (
        MANIFEST_NAME,
        atomic_path,
        describe_holder,
        manifest_mismatch,
        read_manifest,
        remove_outputs,
        rig_fingerprint,
        source_fingerprint,
        write_text_atomic,
    )
    from torchface.export.csv import WeightsCSVWriter
    from torchface.video.tracker import track_iter

    csv_path, state_path = out / "weights.csv", out / "track_state.npz"
    settings = _settings(args)
    options = {**settings, "neutral_frame": args.neutral_frame, "scheme": args.scheme,
               "image_size": None if getattr(src, "image_size", None) is None
               else list(src.image_size)}
    manifest = {
        "version": 1, "command": "track",
        "source": source_fingerprint(source),
        "rig": {"spec": str(args.rig), "sha256": rig_fingerprint(rig)},
        "options": options,
    }

    neutral, start = None, 0
    resuming = bool(args.resume and csv_path.exists())
    if resuming:
        old = read_manifest(out)
        if old is None:
            raise CommandError(f"cannot resume {out}: it has no {MANIFEST_NAME} (what "
                               "identifies the run it holds); run again without --resume")
        why = manifest_mismatch(old, manifest)
        if why:
            raise CommandError(f"cannot resume {out}: {why}; run again without --resume or "
                               "with the same source, rig and options")
        remove_outputs(out, DERIVED)
        writer = WeightsCSVWriter(csv_path, rig.names, resume=True)
        start = writer.next_frame
        if state_path.exists():
            try:
                with np.load(state_path, allow_pickle=False) as st:
                    neutral = torch.from_numpy(np.array(st["neutral"])).to(rig.dtype)
                    camera = np.array(st["camera"]) if "camera" in st.files else None
            except Exception as exc:  # noqa: BLE001 - any damage is the same one line
                writer.close()
                raise CommandError(
                    f"cannot resume {out}: {state_path.name} is damaged ({type(exc).__name__}: "
                    f"{exc}); run again without --resume") from None
            if args.focal is None and args.fov is None and camera is not None:
                args.focal = float(camera[0, 0])  # the run's (maybe estimated) camera
    else:
        if args.resume:
            print(f"torchface track: nothing to resume in {out}; starting afresh", file=sys.stderr)
        remove_outputs(out, OUTPUTS)
        write_text_atomic(out / MANIFEST_NAME, json.dumps(manifest, indent=1) + "\n")
        writer = WeightsCSVWriter(csv_path, rig.names)
    if took_over:
        print(f"torchface track: note: took over the lock of a run that is gone "
              f"({describe_holder(took_over)})", file=sys.stderr)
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
    ok = False
    conf = None  # confidence.csv
    if tracker is not None and not hasattr(tracker, "scores"):
        from torchface.export.confidence import ScoreRecorder

        tracker = ScoreRecorder(tracker)
    try:
        for chunk in track_iter(src, rig, smooth=args.smooth,
                                neutral_frame=args.neutral_frame, solver=args.solver,
                                lam=args.lam, gamma=args.gamma, focal=args.focal,
                                scheme=args.scheme, chunk_size=args.chunk, start=start,
                                iterations=args.iterations, fov=args.fov, fit=args.fit,
                                refit=not args.no_refit,
                                estimate_focal=not args.no_focal_estimate,
                                tracker=tracker,
                                **{"neutral": neutral, **extra}, progress=None, info=info):
            if n_rows == 0 and neutral is None:
                sol = info["solver"]
                with atomic_path(state_path) as tmp:
                    np.savez(tmp, neutral=sol.lifter.neutral.cpu().numpy(),
                             camera=sol.camera.cpu().numpy(), scheme=np.str_(info["scheme"]),
                             fps=np.float64(info["fps"]),
                             image_size=np.asarray(info["image_size"], np.int64),
                             **{k: np.asarray(v) for k, v in settings.items()})
            writer.write(chunk.frames, chunk.times, chunk.face_found, chunk.pose,
                         chunk.weights)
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
        ok = True
    finally:
        writer.close()
        if not ok and n_rows == 0 and not resuming:
            # a run that tracked nothing leaves nothing behind
            remove_outputs(out, OUTPUTS)
        if conf is not None:
            conf.close()
    if not info:
        raise CommandError("nothing was tracked")
    T = writer.next_frame
    if T == 0:
        remove_outputs(out, OUTPUTS)
        raise CommandError(f"{args.source}: no frames were tracked")
    degenerate = getattr(src, "degenerate", 0)
    if degenerate:
        print(f"torchface track: warning: {degenerate} frames have all their landmarks at one "
              "point (not a face): tracked as frames without a face", file=sys.stderr)
    sol = info["solver"]
    fps = float(info["fps"])
    yfov = 2.0 * float(np.arctan(info["image_size"][1] / (2.0 * float(sol.camera[1, 1]))))

    if args.no_preview:
        n_found, wrote_ll = _export_streamed(out, rig, csv_path, T, fps, yfov)
    else:
        n_found, wrote_ll = _export_whole(out, rig, csv_path, T, fps, yfov, sol, info, acc,
                                          getattr(args, "_preview_frames", None))
    if n_found == 0:
        print(f"torchface track: warning: no face found in any of the {T} frames",
              file=sys.stderr)
    if args.names is not None:
        _export_names(out, rig, csv_path, args.names)
    extra = ", live_link.csv" if wrote_ll else ""
    print(f"tracked {T} frames ({n_found} with a face) -> {out}/weights.csv{extra}, "
          f"animation.glb, curves.png" + ("" if args.no_preview else ", preview.mp4"))
    return {"frames": T, "faces": n_found, "out": out}


def _export_names(out, rig, csv_path, kind: str) -> None:
    """``weights_<kind>.csv``: the weights in ARKit or FACS AU names, block by block."""
    from torchface.cli._safety import atomic_path
    from torchface.export.csv import WeightsCSVWriter, iter_weights_csv
    from torchface.names import convert_weights

    with atomic_path(out / f"weights_{kind}.csv") as tmp:
        writer = None
        for d in iter_weights_csv(csv_path):
            conv, names = convert_weights(d["weights"], rig.names, kind)
            if writer is None:
                writer = WeightsCSVWriter(tmp, names)
            writer.write(d["frame"], d["time_s"], d["face_found"], d["pose"], conv.numpy())
        if writer is not None:
            writer.close()


def _export_streamed(out, rig, csv_path, T, fps, yfov):
    """glb, curves.png and live_link.csv from weights.csv block by block: memory independent
    of the track's length."""
    from torchface.cli._safety import atomic_path
    from torchface.export.csv import has_live_link, iter_weights_csv, write_live_link_csv
    from torchface.export.gltf_stream import write_animation_glb_stream
    from torchface.export.video import write_curves_png

    rows = iter_weights_csv
    n_found = [0]

    def counted():
        for d in rows(csv_path):
            n_found[0] += int(d["face_found"].sum())
            yield d

    t, w, f = _envelope(counted(), T, CURVE_POINTS)
    with atomic_path(out / "animation.glb") as tmp:
        write_animation_glb_stream(
            tmp, rig, lambda: ((d["time_s"], d["weights"], d["pose"]) for d in rows(csv_path)),
            fps=fps, yfov=yfov)
    with atomic_path(out / "curves.png") as tmp, _plot_memory():
        write_curves_png(tmp, w, rig.names, t, f)
    wrote_ll = has_live_link(rig.names)
    if wrote_ll:
        with atomic_path(out / "live_link.csv") as tmp:
            for i, d in enumerate(rows(csv_path)):
                write_live_link_csv(tmp, rig.names, d["time_s"], d["weights"], d["pose"], fps,
                                    append=i > 0)
    return n_found[0], wrote_ll


def _export_whole(out, rig, csv_path, T, fps, yfov, sol, info, acc, preview_frames=None):
    """All exports with the preview video (which needs every frame's landmarks anyway)."""
    import numpy as np
    import torch

    from torchface.cli._safety import atomic_path
    from torchface.export.csv import read_weights_csv, write_live_link_csv
    from torchface.export.gltf import write_animation_glb
    from torchface.export.video import write_curves_png, write_preview

    data = read_weights_csv(csv_path)
    found = data["face_found"]
    with atomic_path(out / "animation.glb") as tmp:
        write_animation_glb(tmp, rig, data["weights"], pose=data["pose"], fps=fps,
                            times=data["time_s"], yfov=yfov)
    t, w, f = _envelope(iter([data]), T, CURVE_POINTS)
    with atomic_path(out / "curves.png") as tmp, _plot_memory():
        write_curves_png(tmp, w, rig.names, t, f)
    with atomic_path(out / "live_link.csv") as tmp:
        wrote_ll = write_live_link_csv(tmp, rig.names, data["time_s"], data["weights"],
                                       data["pose"], fps)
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
            w_m = torch.from_numpy(data["weights"][miss]).to(rig.dtype)
            p_m = torch.from_numpy(data["pose"][miss]).to(rig.dtype)
            fit[miss] = sol.project_fitted(p_m, w_m).numpy()
    with atomic_path(out / "preview.mp4") as tmp:
        images = info.get("frame_source")
        if images is None:  # --faces all: a face's landmarks, drawn over the source's frames
            images = preview_frames
        write_preview(tmp, rig, data["weights"], data["pose"], sol.camera,
                      info["image_size"], fps=fps, frames=images,
                      face_found=found, landmarks=lm, fitted=fit, progress=None)
    return int(found.sum()), wrote_ll
