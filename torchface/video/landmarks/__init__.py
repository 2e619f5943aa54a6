"""Landmarks: what enters is a source (a video, images, a landmark file, an in-memory track);
what leaves is one :class:`~torchface.video.landmarks.streams.LandmarkStream` of
``(frame, time_s, points (P, 2|3) or None)`` in a named scheme (``ibug68``, ``mediapipe468``,
``mediapipe478``), with the scheme's rig correspondence (:mod:`.schemes`).

Frames come from :mod:`.sources`; faces from the detector and landmark networks on OpenCV's
DNN module (:mod:`.detector`, :mod:`.face_mesh`, :mod:`.haar`; models installed by
:mod:`.models`); files from :mod:`.files` (whole) and :mod:`.file_stream` (frame by frame).
Nothing here fits a rig.
"""
