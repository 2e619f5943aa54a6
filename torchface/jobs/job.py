"""One clip tracked into an output folder: :class:`TrackJob` and :func:`run_track_job`.

``torchface track`` builds a :class:`TrackJob` from its flags, ``torchface batch`` one per
clip; both run it here, so a batch gives the same files as single runs.
"""

from __future__ import annotations

import contextlib
import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

from torchface.jobs import JobError
from torchface.video.tracking.options import TrackOptions

__all__ = ["TrackJob", "run_track_job", "load_rigs", "open_source"]


@dataclass
class TrackJob:
    """What one ``torchface track`` run does, besides how it tracks (``options``).

    Attributes:
        source: a video, an image, a folder of images or a landmark file; out: the folder.
        options: the :class:`~torchface.video.tracking.options.TrackOptions`.
        rig: the avatar driven (a rig spec; ``"ict"``: the tracking face itself); drive: how
            (``auto``, ``names``, ``facs``, ``transfer``, ``direct``); units, mesh,
            max_rig_mb: how its files are read (:func:`torchface.io.rigs.load_rig`).
        neutral: an earlier run's ``track_state.npz`` whose neutral to use.
        image_size: ``(W, H)`` of a landmark file that does not record it.
        preview: write ``preview.mp4``; names: also ``weights_arkit.csv`` / ``_facs.csv``.
        resume: continue the run in ``out``; model: the landmark network (``auto``, ``478``,
            ``468``); faces: ``largest`` or a face id.
        command_line: what the lock file says holds the folder; preview_frames: frames of
            the preview (``None``: all).
    """

    source: str
    out: str
    options: TrackOptions = field(default_factory=TrackOptions)
    rig: str = "ict"
    drive: str = "auto"
    units: str | None = None
    mesh: str | None = None
    max_rig_mb: float | None = None
    neutral: str | None = None
    image_size: tuple | None = None
    preview: bool = True
    names: str | None = None
    resume: bool = False
    model: str = "auto"
    faces: str = "largest"
    command_line: str = "torchface track"
    preview_frames: int | None = None

    @classmethod
    def from_mapping(cls, values) -> TrackJob:
        """A job from flat values (a parsed command line's ``vars``, a batch task): the
        :class:`TrackOptions` fields go to ``options``, ``no_preview`` to ``preview``, the
        job's own fields are taken by name, anything else is ignored."""
        values = dict(values)
        opts = {f.name: values[f.name] for f in dataclasses.fields(TrackOptions)
                if f.name in values}
        own = {f.name: values[f.name] for f in dataclasses.fields(cls)
               if f.name in values and f.name != "options"}
        if "no_preview" in values:
            own["preview"] = not values["no_preview"]
        for private in ("command_line", "preview_frames"):
            if f"_{private}" in values:
                own[private] = values[f"_{private}"]
        try:
            options = TrackOptions(**opts)
        except ValueError as exc:
            raise JobError(str(exc)) from None
        return cls(options=options, **own)


def load_rigs(job: TrackJob):
    """``(tracking rig, driver or None)`` of the job's avatar
    (:func:`torchface.retarget.drive.tracking_rigs`), with the driver's one-line summary on
    stderr."""
    import sys

    from torchface.retarget.drive import tracking_rigs

    rig, driver = tracking_rigs(job.rig, drive=job.drive, units=job.units, mesh=job.mesh,
                                max_mb=job.max_rig_mb)
    if driver is not None:
        print(f"torchface track: driving {job.rig} by {driver.report.summary()}",
              file=sys.stderr)
    return rig, driver


def open_source(job: TrackJob, source: Path):
    """A landmark file as a stream (memory independent of its length), else the path."""
    from torchface.video.landmarks.files import is_landmark_file

    k = job.options.neutral_frame
    if source.is_file() and is_landmark_file(source):
        from torchface.video.landmarks.file_stream import open_landmark_stream

        stream = open_landmark_stream(source, image_size=job.image_size)
        if k is not None and k >= len(stream):
            raise JobError(f"--neutral-frame {k}: {source} has {len(stream)} frames "
                           f"(0..{len(stream) - 1})")
        if k is not None and not stream.valid[k]:
            raise JobError(f"--neutral-frame {k}: {source} has no face in frame {k}")
        return stream
    if job.image_size is not None:
        raise JobError("--image-size is for landmark files (a video's or image's frames "
                       "have their own size)")
    return str(source)


def run_track_job(job: TrackJob, *, rig=None, driver=None, tracker=None) -> dict:
    """Everything ``torchface track`` does for one clip.

    ``rig`` (a loaded :class:`~torchface.core.rig.BlendshapeRig`, the rig tracked),
    ``driver`` (its :class:`~torchface.retarget.drive.AvatarDriver`, or ``None``) and
    ``tracker`` (a :class:`~torchface.video.FaceTracker`, reset by the caller) let a worker
    reuse what it loaded for earlier clips; by default they are made from the job
    (:func:`load_rigs`).

    Returns:
        dict with ``frames`` (rows in ``weights.csv``), ``faces`` (rows with a face) and
        ``out`` (the output folder).

    Raises:
        JobError, ValueError, FileNotFoundError: a user error (one line).
    """
    from torchface.jobs.outputs import OutputLock, check_output_files, prepare_out
    from torchface.jobs.run import OUTPUTS, run_locked

    source = Path(job.source)
    if not source.exists():
        raise JobError(f"{source}: no such file or folder")
    out = Path(job.out)
    if out.exists() and not out.is_dir():
        raise JobError(f"--out {out} is a file, not a folder")
    if rig is None:
        rig, driver = load_rigs(job)
    src = open_source(job, source)
    created = not out.exists()
    prepare_out(out)
    lock = OutputLock(out, job.command_line)
    try:
        lock.acquire()
    except BaseException:
        if created:
            _rmdir_quietly(out)
        raise
    try:
        check_output_files(out, OUTPUTS)
        return run_locked(job, rig, source, src, out, tracker, lock.took_over, driver=driver)
    finally:
        lock.release()
        if created:
            _rmdir_quietly(out)  # only when the run left nothing in it (rmdir of an empty one)


def _rmdir_quietly(path) -> None:
    with contextlib.suppress(OSError):
        path.rmdir()
