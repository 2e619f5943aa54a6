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

The package is four rooms, one per stage, each building only on those before it:
:mod:`~torchface.video.landmarks` (sources -> landmark frames), :mod:`~torchface.video.fitting`
(landmark frames -> pose and weights), :mod:`~torchface.video.tracking` (a whole sequence) and
:mod:`~torchface.video.live` (a camera in real time).

Names load lazily, so ``import torchface.video`` does not import OpenCV.
"""

from __future__ import annotations

from torchface.lazy import lazy_exports

_EXPORTS = {
    "BlazeFace": "torchface.video.landmarks.detector",
    "FaceDetection": "torchface.video.landmarks.detector",
    "FaceMesh": "torchface.video.landmarks.detector",
    "FaceMeshModel": "torchface.video.landmarks.detector",
    "FaceTracker": "torchface.video.landmarks.detector",
    "Roi": "torchface.video.landmarks.detector",
    "detect_landmarks": "torchface.video.landmarks.detect",
    "iter_landmarks": "torchface.video.landmarks.detect",
    "HaarFaceDetector": "torchface.video.landmarks.haar",
    "FrameSource": "torchface.video.landmarks.sources",
    "open_frames": "torchface.video.landmarks.sources",
    "LandmarkTrack": "torchface.video.landmarks.files",
    "is_landmark_file": "torchface.video.landmarks.files",
    "read_landmarks": "torchface.video.landmarks.files",
    "write_landmarks": "torchface.video.landmarks.files",
    "IBUG68_GROUPS": "torchface.video.landmarks.schemes",
    "MEDIAPIPE_TO_IBUG68": "torchface.video.landmarks.schemes",
    "SCHEMES": "torchface.video.landmarks.schemes",
    "mediapipe_correspondence": "torchface.video.landmarks.schemes",
    "mediapipe_to_ibug68": "torchface.video.landmarks.schemes",
    "scheme_vertices": "torchface.video.landmarks.schemes",
    "ModelNotInstalledError": "torchface.video.landmarks.models",
    "default_models_dir": "torchface.video.landmarks.models",
    "install_models": "torchface.video.landmarks.models",
    "installed_source": "torchface.video.landmarks.models",
    "model_path": "torchface.video.landmarks.models",
    "models_installed": "torchface.video.landmarks.models",
}

__all__, __getattr__, __dir__ = lazy_exports("torchface.video", _EXPORTS)
