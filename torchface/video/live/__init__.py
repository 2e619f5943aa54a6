"""Live: what enters is a camera, a stream or a file played in real time; what leaves is one
:class:`~torchface.video.live.tracker.LiveFrame` per frame, causal (only earlier frames
decide it). :mod:`.source` reads the frames, :mod:`.tracker` tracks them.
"""
