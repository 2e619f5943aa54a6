"""One ``torchface track`` run in its locked output folder.

The run's manifest (``run.json``) and ``--resume``, the tracking loop that writes
``weights.csv``, ``confidence.csv`` and ``track_state.npz`` as frames finish, and the summary;
what is built from ``weights.csv`` afterwards is :mod:`torchface.jobs.exports`.
"""

from __future__ import annotations

from typing import NamedTuple

from torchface.jobs import JobError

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


def _settings(job) -> dict:
    """The options that decide the numbers (``run.json``, ``track_state.npz``)."""
    return {**job.options.to_json(), "drive": str(job.drive)}


def _given_neutral(job, rig):
    """``--neutral FILE``: the neutral (with its read-out reference and rotation offset) of an
    earlier run's ``track_state.npz``, without its camera (another clip's), or ``None``."""
    from torchface.video.tracking.calibration import Calibration

    if not job.neutral:
        return None
    try:
        return Calibration.load(job.neutral, rig.dtype, camera=False)
    except (OSError, KeyError, ValueError) as exc:
        raise JobError(f"--neutral {job.neutral}: not a track_state.npz with a 'neutral' "
                       f"array ({exc})") from None


class _Begun(NamedTuple):
    """Where a run starts: its ``weights.csv`` writer, the first frame to track, the
    :class:`~torchface.video.tracking.calibration.Calibration` of the run it resumes (``None``
    for a fresh run), whether it resumes, and the ``face_weights.csv`` writer of a driven
    avatar (else ``None``)."""

    writer: object
    start: int
    calibration: object
    resuming: bool
    face_writer: object = None


def run_locked(job, rig, source, src, out, tracker=None, took_over=None, driver=None) -> dict:
    """Track ``src`` (a path or a landmark stream of ``source``) with ``rig`` into ``out``,
    which the caller has locked (``took_over``: the holder of a stale lock it took over);
    ``job`` is the :class:`~torchface.jobs.job.TrackJob`; ``driver``
    (:class:`~torchface.retarget.drive.AvatarDriver`): the avatar driven from ``rig``'s
    weights, whose weights go to ``weights.csv`` (``rig``'s to ``face_weights.csv``).

    Returns:
        dict with ``frames``, ``faces`` and ``out`` (see :func:`~torchface.jobs.job.run_track_job`).
    """
    import sys

    from torchface.jobs.outputs import describe_holder

    _check_readout_shapes(job)
    settings = _settings(job)
    begun = _begin(job, rig, source, src, out, settings, driver)
    if took_over:
        print(f"torchface track: note: took over the lock of a run that is gone "
              f"({describe_holder(took_over)})", file=sys.stderr)
    calibration = begun.calibration or _given_neutral(job, rig)
    info, acc = _track(job, rig, src, out, tracker, begun, settings, calibration, driver)
    return _finish(job, rig, src, out, begun.writer, info, acc, driver)


def _check_readout_shapes(job) -> None:
    """``--readout-shapes`` that match none of the read-out's shapes: one line, before any
    output is touched."""
    from torchface.video.fitting.readout import Readout, shipped_readout

    o = job.options
    if not o.readout_shapes or o.readout in (None, False, "off") or not isinstance(
            o.readout, str):
        return
    try:
        model = shipped_readout() if o.readout == "auto" else Readout.load(o.readout)
        if model is not None:
            model.with_channels(o.readout_shapes)
    except (OSError, ValueError) as exc:
        raise JobError(f"--readout-shapes: {exc}") from None


def _begin(job, rig, source, src, out, settings, driver=None) -> _Begun:
    """A fresh run: its outputs cleared, ``run.json`` written, a new ``weights.csv``; with
    ``--resume``: the same run checked against ``run.json``, the rebuilt outputs cleared and
    ``weights.csv`` continued, with the neutral and camera of ``track_state.npz``."""
    import json
    import sys

    from torchface.export.csv import WeightsCSVWriter
    from torchface.jobs.outputs import (
        MANIFEST_NAME,
        manifest_mismatch,
        read_manifest,
        remove_outputs,
        rig_fingerprint,
        source_fingerprint,
        write_text_atomic,
    )

    csv_path, state_path = out / "weights.csv", out / "track_state.npz"
    options = {**settings, "image_size": None if getattr(src, "image_size", None) is None
               else list(src.image_size)}
    manifest = {
        "version": 1, "command": "track",
        "source": source_fingerprint(source),
        "rig": {"spec": str(job.rig),
                "sha256": rig_fingerprint(rig if driver is None else driver.avatar)},
        "options": options,
        "drive": _drive_record(job, rig, driver),
    }
    names = rig.names if driver is None else driver.names

    start, calibration = 0, None
    resuming = bool(job.resume and csv_path.exists())
    if resuming:
        old = read_manifest(out)
        if old is None:
            raise JobError(f"cannot resume {out}: it has no {MANIFEST_NAME} (what "
                               "identifies the run it holds); run again without --resume")
        why = manifest_mismatch(old, manifest)
        if why:
            raise JobError(f"cannot resume {out}: {why}; run again without --resume or "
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
            calibration = _resumed_calibration(state_path, rig, out, writer, face_writer)
    else:
        if job.resume:
            print(f"torchface track: nothing to resume in {out}; starting afresh", file=sys.stderr)
        remove_outputs(out, OUTPUTS)
        write_text_atomic(out / MANIFEST_NAME, json.dumps(manifest, indent=1) + "\n")
        writer = WeightsCSVWriter(csv_path, names)
        face_writer = None if driver is None else WeightsCSVWriter(out / FACE_CSV, rig.names)
    return _Begun(writer, start, calibration, resuming, face_writer)


def _resumed_calibration(state_path, rig, out, *writers):
    """The resumed run's :class:`~torchface.video.tracking.calibration.Calibration` (camera
    included); a damaged file closes the writers and is one line."""
    from torchface.video.tracking.calibration import Calibration

    try:
        return Calibration.load(state_path, rig.dtype)
    except Exception as exc:  # noqa: BLE001 - any damage is the same one line
        for w in writers:
            if w is not None:
                w.close()
        raise JobError(f"cannot resume {out}: {state_path.name} is damaged "
                       f"({type(exc).__name__}: {exc}); run again without --resume") from None


def _drive_record(job, rig, driver) -> dict:
    """How the avatar is driven, for ``run.json``: the mode and what matched."""
    from torchface.jobs.outputs import rig_fingerprint

    if driver is None:
        mode = "direct" if job.drive == "direct" else "none"
        return {"mode": mode, "tracking_face": rig_fingerprint(rig)}
    return {**driver.report.to_dict(), "tracking_face": rig_fingerprint(rig)}


def _track(job, rig, src, out, tracker, begun: _Begun, settings, calibration, driver=None):
    """The tracking loop: rows of ``weights.csv`` and ``confidence.csv`` as chunks finish,
    ``track_state.npz`` after the first chunk of a fresh run. Returns the tracker's ``info``
    and, unless ``--no-preview``, every frame's landmarks (``acc``) for the preview."""
    from torchface.jobs.outputs import remove_outputs
    from torchface.video.tracking.tracker import track_iter

    writer, start, resumed = begun.writer, begun.start, begun.calibration is not None
    keep_landmarks = job.preview
    acc = {"frames": [], "landmarks": [], "fitted": []}
    info: dict = {}
    n_rows = 0
    ok = False
    conf = None  # confidence.csv
    if tracker is not None and not hasattr(tracker, "scores"):
        from torchface.export.confidence import ScoreRecorder

        tracker = ScoreRecorder(tracker)
    try:
        for chunk in track_iter(src, rig, job.options, start=start, calibration=calibration,
                                tracker=tracker, progress=None, info=info):
            if n_rows == 0 and not resumed:
                info["calibration"].save(out / "track_state.npz", scheme=info["scheme"],
                                         fps=info["fps"], image_size=info["image_size"],
                                         options=settings)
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
                                           resume=bool(job.resume and start > 0))
                # the tracker saw every frame in order from the first one the stream read
                first_read = 0 if not resumed else max(0, start - info["margin"])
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


def _finish(job, rig, src, out, writer, info, acc, driver=None) -> dict:
    """The checks and warnings after the loop, the exports, the summary line."""
    import sys

    import numpy as np

    from torchface.jobs.exports import export_names, export_streamed, export_whole
    from torchface.jobs.outputs import remove_outputs

    csv_path = out / "weights.csv"
    if not info:
        raise JobError("nothing was tracked")
    T = writer.next_frame
    if T == 0:
        remove_outputs(out, OUTPUTS)
        raise JobError(f"{job.source}: no frames were tracked")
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
    if not job.preview:
        n_found, wrote_ll = export_streamed(out, avatar, csv_path, T, fps, yfov, face=face)
    else:
        n_found, wrote_ll = export_whole(out, avatar, csv_path, T, fps, yfov, sol, info, acc,
                                         job.preview_frames, face=face)
    if n_found == 0:
        print(f"torchface track: warning: no face found in any of the {T} frames",
              file=sys.stderr)
    if job.names is not None:
        export_names(out, *face, job.names)
    extra = ", live_link.csv" if wrote_ll else ""
    print(f"tracked {T} frames ({n_found} with a face) -> {out}/weights.csv{extra}, "
          f"animation.glb, curves.png" + (", preview.mp4" if job.preview else ""))
    return {"frames": T, "faces": n_found, "out": out}
