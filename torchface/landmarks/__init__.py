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

Names load lazily, so ``import torchface.landmarks`` does not import OpenCV.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "BlazeFace": "torchface.landmarks.detector",
    "FaceDetection": "torchface.landmarks.detector",
    "FaceMesh": "torchface.landmarks.detector",
    "FaceMeshModel": "torchface.landmarks.detector",
    "FaceTracker": "torchface.landmarks.detector",
    "Roi": "torchface.landmarks.detector",
    "detect_landmarks": "torchface.landmarks.track",
    "iter_landmarks": "torchface.landmarks.track",
    "HaarFaceDetector": "torchface.landmarks.haar",
    "FrameSource": "torchface.landmarks.sources",
    "open_frames": "torchface.landmarks.sources",
    "LandmarkTrack": "torchface.landmarks.files",
    "is_landmark_file": "torchface.landmarks.files",
    "read_landmarks": "torchface.landmarks.files",
    "write_landmarks": "torchface.landmarks.files",
    "IBUG68_GROUPS": "torchface.landmarks.schemes",
    "MEDIAPIPE_TO_IBUG68": "torchface.landmarks.schemes",
    "SCHEMES": "torchface.landmarks.schemes",
    "mediapipe_correspondence": "torchface.landmarks.schemes",
    "mediapipe_to_ibug68": "torchface.landmarks.schemes",
    "scheme_vertices": "torchface.landmarks.schemes",
    "ModelNotInstalledError": "torchface.landmarks.models",
    "default_models_dir": "torchface.landmarks.models",
    "install_models": "torchface.landmarks.models",
    "installed_source": "torchface.landmarks.models",
    "model_path": "torchface.landmarks.models",
    "models_installed": "torchface.landmarks.models",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'torchface.landmarks' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__():
    return __all__
