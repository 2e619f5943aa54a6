"""One ``torchface track`` run in its locked output folder.

The run's manifest (``run.json``) and ``--resume``, the tracking loop that writes
``weights.csv``, ``confidence.csv`` and ``track_state.npz`` as frames finish, and the summary;
what is built from ``weights.csv`` afterwards is :mod:`torchface.cli.track_exports`.
"""

from __future__ import annotations

from typing import NamedTuple

__all__ = ["DERIVED", "OUTPUTS", "run_locked"]

#: everything a run writes into OUT (removed before a fresh run, so none is left over)
OUTPUTS = ("weights.csv", "live_link.csv", "animation.glb", "preview.mp4", "curves.png",
           "track_state.npz", "run.json", "weights_arkit.csv", "weights_facs.csv",
           "confidence.csv", "face_weights.csv")
#: the tracking face's own weights, beside the avatar's weights.csv when an avatar is driven
FACE_CSV = "face_weights.csv"
#: what is rebuilt from weights.csv at the end of every run (removed first on --resume too)
DERIVED = ("live_link.csv", "animation.glb", "preview.mp4", "curves.png", "weights_arkit.csv",
           "weights_facs.csv")


def _settings(args) -> dict:
    """The options that decide the numbers (``run.json``, ``track_state.npz``)."""
    return {"smooth": float(args.smooth), "lam": -1.0 if args.lam is None else float(args.lam),
            "gamma": float(args.gamma), "solver": args.solver,
            "focal": -1.0 if args.focal is None else float(args.focal),
            "iterations": int(args.iterations),
            "fov": -1.0 if getattr(args, "fov", None) is None else float(args.fov),
            "fit": getattr(args, "fit", "joint"), "refit": not getattr(args, "no_refit", False),
            "neutral_model": getattr(args, "neutral_model", "free"),
            "readout": str(getattr(args, "readout", "auto")),
            "readout_shapes": str(getattr(args, "readout_shapes", None) or ""),
            "readout_pose": str(getattr(args, "readout_pose", "on")),
            "rotation": str(getattr(args, "rotation", "fused")),
            "drive": str(getattr(args, "drive", "auto"))}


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
                out.update(_calibration_of(z))
        except (OSError, KeyError, ValueError) as exc:
            raise CommandError(f"--neutral {path}: not a track_state.npz with a 'neutral' "
                               f"array ({exc})") from None
    return out


def _calibration_of(state) -> dict:
    """What besides the neutral a ``track_state.npz`` keeps of its run's calibration, as
    tracker options: ``readout_reference`` and ``rotation_offset`` (``None`` where absent)."""
    import torch

    from torchface.video.fitting.readout import ReadoutReference

    offset = (torch.from_numpy(state["rotation_offset"])
              if "rotation_offset" in state.files else None)
    return {"readout_reference": ReadoutReference.from_arrays(state), "rotation_offset": offset}


class _Begun(NamedTuple):
    """Where a run starts: its ``weights.csv`` writer, the first frame to track, the neutral
    of the run it resumes (``None`` for a fresh run), whether it resumes, the rest of the
    resumed run's calibration (:func:`_calibration_of`), and the ``face_weights.csv`` writer
    of a driven avatar (else ``None``)."""

    writer: object
    start: int
    neutral: object
    resuming: bool
    calibration: dict = {}
    face_writer: object = None


def run_locked(args, rig, source, src, out, tracker=None, took_over=None, driver=None) -> dict:
    """Track ``src`` (a path or a landmark stream of ``source``) with ``rig`` into ``out``,
    which the caller has locked (``took_over``: the holder of a stale lock it took over);
    ``driver`` (:class:`~torchface.retarget.drive.AvatarDriver`): the avatar driven from
    ``rig``'s weights, whose weights go to ``weights.csv`` (``rig``'s to ``face_weights.csv``).

    Returns:
        dict with ``frames``, ``faces`` and ``out`` (see :func:`~torchface.cli.track.track_clip`).
    """
    import sys

    from torchface.cli import CommandError
    from torchface.cli._safety import describe_holder

    settings = _settings(args)
    begun = _begin(args, rig, source, src, out, settings, driver)
    if took_over:
        print(f"torchface track: note: took over the lock of a run that is gone "
              f"({describe_holder(took_over)})", file=sys.stderr)
    if args.focal is not None and args.fov is not None:
        raise CommandError("give --focal or --fov, not both")
    try:
        extra = _neutral_options(args, rig)
    except ValueError as exc:
        raise CommandError(str(exc)) from None
    if begun.neutral is not None:
        extra.pop("neutral", None)
        extra.update(begun.calibration)
    info, acc = _track(args, rig, src, out, tracker, begun, settings, extra, driver)
    return _finish(args, rig, src, out, begun.writer, info, acc, driver)


def _begin(args, rig, source, src, out, settings, driver=None) -> _Begun:
    """A fresh run: its outputs cleared, ``run.json`` written, a new ``weights.csv``; with
    ``--resume``: the same run checked against ``run.json``, the rebuilt outputs cleared and
    ``weights.csv`` continued, with the neutral and camera of ``track_state.npz``."""
    import json
    import sys

    import numpy as np
    import torch

    from torchface.cli import CommandError
    from torchface.cli._safety import (
        MANIFEST_NAME,
        manifest_mismatch,
        read_manifest,
        remove_outputs,
        rig_fingerprint,
        source_fingerprint,
        write_text_atomic,
    )
    from torchface.export.csv import WeightsCSVWriter

    csv_path, state_path = out / "weights.csv", out / "track_state.npz"
    options = {**settings, "neutral_frame": args.neutral_frame, "scheme": args.scheme,
               "image_size": None if getattr(src, "image_size", None) is None
               else list(src.image_size)}
    manifest = {
        "version": 1, "command": "track",
        "source": source_fingerprint(source),
        "rig": {"spec": str(args.rig),
                "sha256": rig_fingerprint(rig if driver is None else driver.avatar)},
        "options": options,
        "drive": _drive_record(args, rig, driver),
    }
    names = rig.names if driver is None else driver.names

    neutral, start, calibration = None, 0, {}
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
        writer = WeightsCSVWriter(csv_path, names, resume=True)
        face_writer = None
        if driver is not None:
            face_writer = WeightsCSVWriter(out / FACE_CSV, rig.names, resume=True)
            if face_writer.next_frame != writer.next_frame:  # killed between the two writes
                stop = min(face_writer.next_frame, writer.next_frame)
                writer.close()
                face_writer.close()
                writer = WeightsCSVWriter(csv_path, names, resume=True, stop_at=stop)
                face_writer = WeightsCSVWriter(out / FACE_CSV, rig.names, resume=True,
                                               stop_at=stop)
        start = writer.next_frame
        if state_path.exists():
            try:
                with np.load(state_path, allow_pickle=False) as st:
                    neutral = torch.from_numpy(np.array(st["neutral"])).to(rig.dtype)
                    calibration = _calibration_of(st)
                    camera = np.array(st["camera"]) if "camera" in st.files else None
            except Exception as exc:  # noqa: BLE001 - any damage is the same one line
                writer.close()
                if face_writer is not None:
                    face_writer.close()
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
        writer = WeightsCSVWriter(csv_path, names)
        face_writer = None if driver is None else WeightsCSVWriter(out / FACE_CSV, rig.names)
    return _Begun(writer, start, neutral, resuming, calibration, face_writer)


def _drive_record(args, rig, driver) -> dict:
    """How the avatar is driven, for ``run.json``: the mode and what matched."""
    from torchface.cli._safety import rig_fingerprint

    if driver is None:
        mode = "direct" if getattr(args, "drive", "auto") == "direct" else "none"
        return {"mode": mode, "tracking_face": rig_fingerprint(rig)}
    return {**driver.report.to_dict(), "tracking_face": rig_fingerprint(rig)}


def _track(args, rig, src, out, tracker, begun: _Begun, settings, extra, driver=None):
    """The tracking loop: rows of ``weights.csv`` and ``confidence.csv`` as chunks finish,
    ``track_state.npz`` after the first chunk of a fresh run. Returns the tracker's ``info``
    and, unless ``--no-preview``, every frame's landmarks (``acc``) for the preview."""
    from torchface.cli._safety import remove_outputs
    from torchface.video.tracking.tracker import track_iter

    writer, start, neutral = begun.writer, begun.start, begun.neutral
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
                                neutral_model=getattr(args, "neutral_model", "free"),
                                readout=_readout_option(args),
                                rotation=getattr(args, "rotation", "fused"),
                                readout_pose=getattr(args, "readout_pose", "on") == "on",
                                estimate_focal=not args.no_focal_estimate,
                                tracker=tracker,
                                **{"neutral": neutral, **extra}, progress=None, info=info):
            if n_rows == 0 and neutral is None:
                _save_state(out / "track_state.npz", info, settings)
            if driver is None:
                writer.write(chunk.frames, chunk.times, chunk.face_found, chunk.pose,
                             chunk.weights)
            else:  # the tracking face's row first: on resume the avatar's never runs ahead
                begun.face_writer.write(chunk.frames, chunk.times, chunk.face_found,
                                        chunk.pose, chunk.weights)
                writer.write(chunk.frames, chunk.times, chunk.face_found,
                             driver.pose(chunk.pose), driver(chunk.weights))
            if conf is None:
                from torchface.export.confidence import ConfidenceCSVWriter
                from torchface.video.tracking.tracker import EYE_CORNERS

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
        if begun.face_writer is not None:
            begun.face_writer.close()
        if not ok and n_rows == 0 and not begun.resuming:
            # a run that tracked nothing leaves nothing behind
            remove_outputs(out, OUTPUTS)
        if conf is not None:
            conf.close()
    return info, acc


def _readout_option(args):
    """``--readout`` (``auto``, ``off`` or a read-out file) with ``--readout-shapes``."""
    from torchface.cli import CommandError
    from torchface.video.fitting.readout import SHIPPED_FILE, Readout

    value = getattr(args, "readout", "auto")
    shapes = getattr(args, "readout_shapes", None)
    if not shapes or value == "off":
        return value if value in ("auto", "off") else str(value)
    try:
        model = Readout.load(SHIPPED_FILE if value == "auto" else value)
        return model.with_channels(shapes)
    except (OSError, ValueError) as exc:
        raise CommandError(f"--readout-shapes: {exc}") from None


def _save_state(state_path, info, settings) -> None:
    """``track_state.npz``: the calibration (neutral, camera) and settings, for --resume."""
    import numpy as np

    from torchface.cli._safety import atomic_path

    sol = info["solver"]
    with atomic_path(state_path) as tmp:
        ref = info.get("readout_reference")
        extra = {} if ref is None else ref.arrays()
        if info.get("rotation_offset") is not None:
            extra["rotation_offset"] = info["rotation_offset"].cpu().numpy()
        np.savez(tmp, neutral=sol.lifter.neutral.cpu().numpy(), **extra,
                 camera=sol.camera.cpu().numpy(), scheme=np.str_(info["scheme"]),
                 fps=np.float64(info["fps"]),
                 image_size=np.asarray(info["image_size"], np.int64),
                 **{k: np.asarray(v) for k, v in settings.items()})


def _finish(args, rig, src, out, writer, info, acc, driver=None) -> dict:
    """The checks and warnings after the loop, the exports, the summary line."""
    import sys

    import numpy as np

    from torchface.cli import CommandError
    from torchface.cli._safety import remove_outputs
    from torchface.cli.track_exports import export_names, export_streamed, export_whole

    csv_path = out / "weights.csv"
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

    # the avatar's weights.csv drives the glb and curves; the tracking face's gives Live Link
    avatar = rig if driver is None else driver.avatar
    face = (rig, csv_path if driver is None else out / FACE_CSV)
    if args.no_preview:
        n_found, wrote_ll = export_streamed(out, avatar, csv_path, T, fps, yfov, face=face)
    else:
        n_found, wrote_ll = export_whole(out, avatar, csv_path, T, fps, yfov, sol, info, acc,
                                         getattr(args, "_preview_frames", None), face=face)
    if n_found == 0:
        print(f"torchface track: warning: no face found in any of the {T} frames",
              file=sys.stderr)
    if args.names is not None:
        export_names(out, *face, args.names)
    extra = ", live_link.csv" if wrote_ll else ""
    print(f"tracked {T} frames ({n_found} with a face) -> {out}/weights.csv{extra}, "
          f"animation.glb, curves.png" + ("" if args.no_preview else ", preview.mp4"))
    return {"frames": T, "faces": n_found, "out": out}
