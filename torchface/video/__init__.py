"""Face landmarks from images and video, landmark files, and their rig correspondence.

* :func:`open_frames`: a video file, one image, a folder of images -> ``(index, time_s,
  image_bgr)`` frames with ``.fps``, ``.size`` and ``len()``.
* :class:`FaceTracker`: MediaPipe's face detector and 468-point face mesh on OpenCV's DNN
  module alone (models from ``torchface models install``); :class:`HaarFaceDetector`, a
  face-box fallback.
* :func:`detect_landmarks`: a whole source -> :class:`LandmarkTrack`.
* :func:`read_landmarks` / :func:`write_landmarks`: ``.npz`` and OpenFace 2.0 CSV.
* :func:`scheme_vertices`: which rig vertex each landmark of a scheme drives;
  :func:`mediapipe_to_ibug68`.

Names load lazily, so ``import torchface.video`` does not import OpenCV.
"""

from __future__ import annotations

from torchface.lazy import lazy_exports

_EXPORTS = {
    "BlazeFace": "torchface.video.detector",
    "FaceDetection": "torchface.video.detector",
    "FaceMesh": "torchface.video.detector",
    "FaceMeshModel": "torchface.video.detector",
    "FaceTracker": "torchface.video.detector",
    "Roi": "torchface.video.detector",
    "detect_landmarks": "torchface.video.detect",
    "iter_landmarks": "torchface.video.detect",
    "HaarFaceDetector": "torchface.video.haar",
    "FrameSource": "torchface.video.sources",
    "open_frames": "torchface.video.sources",
    "LandmarkTrack": "torchface.video.landmark_files",
    "is_landmark_file": "torchface.video.landmark_files",
    "read_landmarks": "torchface.video.landmark_files",
    "write_landmarks": "torchface.video.landmark_files",
    "IBUG68_GROUPS": "torchface.video.schemes",
    "MEDIAPIPE_TO_IBUG68": "torchface.video.schemes",
    "SCHEMES": "torchface.video.schemes",
    "mediapipe_correspondence": "torchface.video.schemes",
    "mediapipe_to_ibug68": "torchface.video.schemes",
    "scheme_vertices": "torchface.video.schemes",
    "ModelNotInstalledError": "torchface.video.models",
    "default_models_dir": "torchface.video.models",
    "install_models": "torchface.video.models",
    "installed_source": "torchface.video.models",
    "model_path": "torchface.video.models",
    "models_installed": "torchface.video.models",
}

__all__, __getattr__, __dir__ = lazy_exports("torchface.video", _EXPORTS)
