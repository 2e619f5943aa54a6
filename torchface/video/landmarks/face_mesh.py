"""MediaPipe's face-mesh networks on a rotated face crop, run by OpenCV's DNN module alone.

Two TFLite models (see :mod:`torchface.video.landmarks.models`), read with
``cv2.dnn.readNetFromTFLite`` (OpenCV 4.8+ and 5.x):

* **Face mesh** (:class:`FaceMeshModel`): a 192 x 192 RGB crop in ``[0, 1]`` -> 468 x
  ``(x, y, z)`` in crop pixels and a face-presence logit.
* **FaceLandmarker's landmark network** (:class:`FaceLandmarkerModel`, optional): a 256 x 256
  RGB crop in ``[0, 1]`` -> 478 x ``(x, y, z)`` (the 468 mesh points in the same order, then
  5 + 5 iris points) and a face-presence logit. Its eyelids close on a blink where the 468
  model's stay open (docs/tracking.md, "Measurements and history"), so it is the default
  where it is installed (:func:`landmark_model`).

The crop is a :class:`Roi`: a square, rotated so the eye line is level. Blobs go in as NCHW;
outputs are picked by size (or by name), because their order differs between OpenCV versions.
Landmarks come back in image pixels: ``x`` right, ``y`` down, ``z`` the model's relative depth
(smaller is nearer the camera) scaled by the same factor as ``x`` and ``y`` -- MediaPipe's
normalised ``z`` times the image width. The detector that finds the first crop and the tracker
that chains them are in :mod:`torchface.video.landmarks.detector`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from torchface.video.landmarks.models import model_path

__all__ = ["FaceLandmarkerModel", "FaceMeshModel", "Roi", "landmark_model"]


def _check_image(image: np.ndarray) -> np.ndarray:
    if not isinstance(image, np.ndarray) or image.ndim != 3 or image.shape[2] != 3:
        shape = getattr(image, "shape", type(image).__name__)
        raise ValueError(f"image must be a (H, W, 3) BGR uint8 array, got {shape}")
    if image.dtype != np.uint8:
        raise ValueError(f"image must be uint8 (BGR, as cv2 reads it), got {image.dtype}")
    return image


def _load_net(path) -> cv2.dnn.Net:
    net = cv2.dnn.readNetFromTFLite(str(path))
    return net


def _forward_by_size(net: cv2.dnn.Net, blob: np.ndarray, sizes: tuple) -> list:
    """Run ``net`` and return its outputs flattened, ordered as the element counts ``sizes``."""
    net.setInput(blob)
    outs = [np.asarray(o).reshape(-1) for o in net.forward(net.getUnconnectedOutLayersNames())]
    picked = []
    for n in sizes:
        match = [o for o in outs if o.size == n]
        if not match:
            raise RuntimeError(
                f"model output sizes {[o.size for o in outs]} do not include {n}: "
                "is this the right model file?"
            )
        picked.append(match[0])
    return picked


@dataclass
class Roi:
    """A square, rotated region of the image that the face mesh looks at.

    Attributes:
        center: ``(cx, cy)`` in pixels.
        size: side length in pixels.
        angle: rotation in radians (image coordinates, y down: positive turns x towards y).
    """

    center: tuple
    size: float
    angle: float

    def crop_to_image(self, crop_size: int) -> np.ndarray:
        """``(2, 3)`` affine map from crop pixels to image pixels."""
        c, s = math.cos(self.angle), math.sin(self.angle)
        k = self.size / crop_size
        rot = np.array([[c, -s], [s, c]]) * k
        t = np.asarray(self.center, np.float64) - rot @ np.array([crop_size / 2, crop_size / 2])
        return np.concatenate([rot, t[:, None]], 1)

    @staticmethod
    def from_points(
        points: np.ndarray, start: np.ndarray, end: np.ndarray, scale: float = 1.5
    ) -> Roi:
        """The ROI MediaPipe derives from a box or landmarks: the axis-aligned bounding box of
        ``points`` ``(P, 2)``, rotated so that ``start -> end`` is level, its long side times
        ``scale``, squared."""
        lo, hi = points.min(0), points.max(0)
        d = np.asarray(end, np.float64) - np.asarray(start, np.float64)
        angle = math.atan2(d[1], d[0])
        size = float(max(hi - lo)) * scale
        return Roi(center=tuple(((lo + hi) / 2).tolist()), size=size, angle=angle)


class FaceMeshModel:
    """MediaPipe's face-mesh model: 468 landmarks and a face score from a face crop.

    Args:
        models_dir: model cache folder.

    Raises:
        ModelNotInstalledError: the model is not installed (run ``torchface models install``).
    """

    input_size = 192
    num_landmarks = 468

    def __init__(self, models_dir=None):
        self.net = _load_net(model_path("mesh", models_dir))

    def crop(self, image: np.ndarray, roi: Roi) -> np.ndarray:
        """The ``(192, 192, 3)`` BGR crop of ``roi`` (border pixels replicated)."""
        n = self.input_size
        m = roi.crop_to_image(n)
        return cv2.warpAffine(image, m, (n, n), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                              borderMode=cv2.BORDER_REPLICATE)

    def _forward(self, blob: np.ndarray) -> tuple:
        """The network's ``(num_landmarks * 3,)`` raw points and ``(1,)`` presence logit."""
        raw, logit = _forward_by_size(self.net, blob, (self.num_landmarks * 3, 1))
        return raw, logit

    def run(self, image: np.ndarray, roi: Roi) -> tuple:
        """Landmarks of the face in ``roi``.

        Args:
            image: ``(H, W, 3)`` uint8 BGR.
            roi: the region to look at (see :meth:`Roi.from_points`).

        Returns:
            ``(landmarks (P, 3) float32 image pixels, score float in [0, 1])`` (P =
            :attr:`num_landmarks`); ``z`` is scaled like ``x`` and ``y`` (MediaPipe's
            normalised z times the image width).

        Raises:
            ValueError: ``image`` is not an ``(H, W, 3)`` uint8 array.
        """
        n = self.input_size
        crop = self.crop(_check_image(image), roi)
        blob = cv2.dnn.blobFromImage(crop, 1 / 255.0, (n, n), (0, 0, 0), swapRB=True)
        raw, logit = self._forward(blob)
        pts = raw.reshape(self.num_landmarks, 3).astype(np.float64)
        m = roi.crop_to_image(n)
        xy = pts[:, :2] @ m[:, :2].T + m[:, 2]
        z = pts[:, 2] * (roi.size / n)
        score = float(1 / (1 + math.exp(-float(np.clip(logit[0], -100, 100)))))
        return np.concatenate([xy, z[:, None]], 1).astype(np.float32), score

    __call__ = run


class FaceLandmarkerModel(FaceMeshModel):
    """MediaPipe FaceLandmarker's landmark network: 478 landmarks and a face score.

    Same crop and output conventions as :class:`FaceMeshModel`, a 256 x 256 input.

    Args:
        models_dir: model cache folder.

    Raises:
        ModelNotInstalledError: not installed (run ``torchface models install``).
    """

    input_size = 256
    num_landmarks = 478

    def __init__(self, models_dir=None):
        self.net = _load_net(model_path("landmarker", models_dir))
        names = list(self.net.getUnconnectedOutLayersNames())
        # two outputs are scalars (face presence, a second flag): pick them by name
        self._names = names
        self._presence = names.index("Identity_1") if "Identity_1" in names else None

    def _forward(self, blob: np.ndarray) -> tuple:
        self.net.setInput(blob)
        outs = [np.asarray(o).reshape(-1) for o in self.net.forward(self._names)]
        raw = next((o for o in outs if o.size == self.num_landmarks * 3), None)
        if raw is None or self._presence is None:
            raise RuntimeError(f"landmark network outputs {[o.size for o in outs]}: is this "
                               "face_landmarks_detector.tflite?")
        return raw, outs[self._presence]


def landmark_model(models_dir=None, model: str = "auto") -> FaceMeshModel:
    """The landmark network to track with.

    Args:
        models_dir: model cache folder.
        model: ``"478"`` (:class:`FaceLandmarkerModel`), ``"468"`` (:class:`FaceMeshModel`)
            or ``"auto"``: the 478 one where installed, else the 468 one.

    Raises:
        ValueError: an unknown ``model``.
        ModelNotInstalledError: the model asked for is not installed.
    """
    from torchface.video.landmarks.models import landmarker_installed

    model = str(model)
    if model not in ("auto", "478", "468"):
        raise ValueError(f"unknown landmark model {model!r}; expected 'auto', '478' or '468'")
    if model == "478" or (model == "auto" and landmarker_installed(models_dir)):
        return FaceLandmarkerModel(models_dir)
    return FaceMeshModel(models_dir)
