"""Tracking jobs: one clip tracked into an output folder, as ``torchface track`` and every
worker of ``torchface batch`` run it.

What enters is a :class:`~torchface.jobs.job.TrackJob` (the source, the folder, the
:class:`~torchface.video.tracking.options.TrackOptions` and what to write); what leaves is the
folder: ``weights.csv`` and the other outputs, ``run.json`` and ``track_state.npz``.
:mod:`.job` opens the source and locks the folder, :mod:`.run` runs the tracking loop with
``--resume``, :mod:`.exports` builds what is made from ``weights.csv`` at the end,
:mod:`.outputs` holds the folder's lock, hashes and manifest. Above the library, below the
commands: nothing here imports :mod:`torchface.cli`.
"""


class JobError(Exception):
    """A user's error in a job (a bad source, option or folder): one line, no traceback."""
