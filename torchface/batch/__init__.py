"""Many clips at once: ``torchface batch`` on a process pool or on Ray.

* :func:`~torchface.batch.clips.collect_clips`: videos, folders, landmark files and manifests
  -> :class:`~torchface.batch.clips.Clip` (source, per-clip options, a stable id).
* :func:`~torchface.batch.runner.run_batch`: skip the clips that ended, resume the interrupted
  ones, run the rest on ``"local"`` (a spawn process pool) or ``"ray"``, write ``summary.csv``.

Ray is optional (``pip install "torchface[ray]"``) and imported only by the Ray engine.
"""

from torchface.batch.clips import Clip, clip_id, collect_clips, read_manifest
from torchface.batch.runner import run_batch, run_clip, run_local, run_ray

__all__ = ["Clip", "clip_id", "collect_clips", "read_manifest", "run_batch", "run_clip",
           "run_local", "run_ray"]
