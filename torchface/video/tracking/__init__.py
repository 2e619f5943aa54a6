"""Tracking: what enters is a source and a rig; what leaves is a sequence of
:class:`~torchface.video.tracking.results.TrackChunk` s (streamed) or one
:class:`~torchface.video.tracking.results.TrackResult`.

:mod:`.tracker` runs a landmark stream through calibration, the per-batch fit and the
smoother (``track``, ``track_iter``, ``SequenceTracker``); :mod:`.results` holds what it
returns, :mod:`.progress` its progress bar, :mod:`.faces` the choice of face when a frame has
several.
"""
