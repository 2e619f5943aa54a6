"""MediaPipe's face detector, and the tracker that chains it with the face-mesh networks.

TFLite models (see :mod:`torchface.video.landmarks.models`), read with ``cv2.dnn.readNetFromTFLite``
(OpenCV 4.8+ and 5.x):

* **BlazeFace short range** (:class:`BlazeFace`): a 128 x 128 RGB image in ``[-1, 1]``
  (letterboxed), 896 SSD anchors (stride 8: a 16 x 16 grid with 2 anchors a cell; stride 16:
  8 x 8 with 6 a cell), per anchor a box and 6 key points (right eye, left eye, nose tip, mouth,
  right ear, left ear) relative to the anchor, and a score logit; weighted non-maximum
  suppression merges the overlapping boxes.
* the landmark networks on a rotated face crop (:class:`FaceMeshModel`: 468 points,
  :class:`FaceLandmarkerModel`: 478 points; :class:`Roi`, :func:`landmark_model`), in
  :mod:`torchface.video.landmarks.face_mesh` and importable from here.

:class:`FaceTracker` chains them the way MediaPipe's face-mesh graph does: detect, crop a square
1.5 x the face box, rotated so the eye line is level; on the next frame crop around the previous
landmarks (eye corners 33 and 263 give the rotation) and run the detector again only when the
face score drops below ``min_tracking_score``. Blobs go in as NCHW; outputs are picked by size,
because their order differs between OpenCV versions (the helpers are shared with
:mod:`~torchface.video.landmarks.face_mesh`).

Landmarks are returned in image pixels: ``x`` right, ``y`` down, ``z`` the model's relative depth
(smaller is nearer the camera) scaled by the same factor as ``x`` and ``y`` -- MediaPipe's
normalised ``z`` times the image width.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from torchface.video.landmarks.face_mesh import (
    FaceLandmarkerModel,
    FaceMeshModel,
    Roi,
    _check_image,
    _forward_by_size,
    _load_net,
    landmark_model,
)
from torchface.video.landmarks.models import model_path

__all__ = [
    "BlazeFace",
    "FaceDetection",
    "FaceMesh",
    "FaceLandmarkerModel",
    "FaceMeshModel",
    "FaceTracker",
    "Roi",
    "landmark_model",
    "ssd_anchors",
    "weighted_nms",
]

#: landmarks of the two outer eye corners in the 468 scheme (subject's right, subject's left)
EYE_CORNERS = (33, 263)


# ----------------------------------------------------------------------------- detector


def ssd_anchors(
    input_size: int = 128, strides: tuple = (8, 16, 16, 16), offset: float = 0.5
) -> np.ndarray:
    """SSD anchor centres of BlazeFace (MediaPipe's ``SsdAnchorsCalculator``, fixed size).

    Consecutive layers with the same stride share one grid; each layer adds two anchors a cell
    (aspect ratio 1 and the interpolated scale), so strides ``(8, 16, 16, 16)`` give 2 anchors
    a cell on the 16 x 16 grid and 6 on the 8 x 8 grid: 512 + 384 = 896 anchors.

    Returns:
        ``(A, 2)`` float32 centres ``(x, y)`` in ``[0, 1]`` of the input image; every anchor
        has width and height 1.
    """
    centres = []
    i = 0
    while i < len(strides):
        stride, per_cell = strides[i], 0
        while i < len(strides) and strides[i] == stride:
            per_cell += 2
            i += 1
        cells = math.ceil(input_size / stride)
        ys, xs = np.meshgrid(np.arange(cells), np.arange(cells), indexing="ij")
        grid = np.stack([(xs + offset) / cells, (ys + offset) / cells], -1).reshape(-1, 1, 2)
        centres.append(np.repeat(grid, per_cell, axis=1).reshape(-1, 2))
    return np.concatenate(centres).astype(np.float32)


def _iou(box: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """IoU of one ``(4,)`` box ``(x0, y0, x1, y1)`` with ``(M, 4)`` boxes."""
    lo = np.maximum(box[:2], boxes[:, :2])
    hi = np.minimum(box[2:], boxes[:, 2:])
    inter = np.prod(np.clip(hi - lo, 0, None), axis=1)
    area = np.prod(box[2:] - box[:2])
    areas = np.prod(boxes[:, 2:] - boxes[:, :2], axis=1)
    return inter / np.maximum(area + areas - inter, 1e-12)


def weighted_nms(
    boxes: np.ndarray, keypoints: np.ndarray, scores: np.ndarray, iou_threshold: float = 0.3
) -> list:
    """MediaPipe's weighted non-maximum suppression.

    The best-scoring box absorbs every box overlapping it by more than ``iou_threshold``
    (IoU); the merged box and key points are the score-weighted mean of the group, the score
    is the best one's.

    Args:
        boxes: ``(M, 4)`` ``(x0, y0, x1, y1)``.
        keypoints: ``(M, P, 2)``.
        scores: ``(M,)``.

    Returns:
        list of ``(box (4,), keypoints (P, 2), score)``, best first.
    """
    order = np.argsort(-scores)
    boxes, keypoints, scores = boxes[order], keypoints[order], scores[order]
    out = []
    remaining = np.arange(len(scores))
    while remaining.size:
        first = remaining[0]
        group = remaining[_iou(boxes[first], boxes[remaining]) > iou_threshold]
        group = group if group.size else remaining[:1]
        w = scores[group][:, None]
        box = (boxes[group] * w).sum(0) / w.sum()
        kps = (keypoints[group] * w[:, :, None]).sum(0) / w.sum()
        out.append((box, kps, float(scores[first])))
        # still sorted by score: the arrays were sorted and setdiff1d returns sorted indices
        remaining = np.setdiff1d(remaining, group, assume_unique=True)
    return out


@dataclass
class FaceDetection:
    """One BlazeFace detection, in image pixels.

    Attributes:
        box: ``(4,)`` ``(x0, y0, x1, y1)``.
        keypoints: ``(6, 2)`` right eye, left eye, nose tip, mouth centre, right ear, left ear
            (the subject's right and left).
        score: detection confidence in ``[0, 1]``.
    """

    box: np.ndarray
    keypoints: np.ndarray
    score: float


class BlazeFace:
    """MediaPipe's short-range face detector (faces within about 2 m of the camera).

    Args:
        models_dir: model cache folder (default: see :func:`~torchface.video.model_path`).
        min_score: detections below this confidence are dropped (MediaPipe: 0.5).
        iou_threshold: IoU above which weighted NMS merges boxes (MediaPipe: 0.3).

    Raises:
        ModelNotInstalledError: the model is not installed (run ``torchface models install``).
    """

    input_size = 128

    def __init__(self, models_dir=None, *, min_score: float = 0.5, iou_threshold: float = 0.3):
        self.net = _load_net(model_path("detector", models_dir))
        self.anchors = ssd_anchors(self.input_size)
        self.min_score = float(min_score)
        self.iou_threshold = float(iou_threshold)

    def detect(self, image: np.ndarray) -> list:
        """Faces in a BGR image.

        Args:
            image: ``(H, W, 3)`` uint8 BGR.

        Returns:
            list of :class:`FaceDetection`, best score first (empty when no face).
        """
        image = _check_image(image)
        h, w = image.shape[:2]
        n = self.input_size
        # letterbox: keep the aspect ratio, pad with black (as MediaPipe's ImageToTensor)
        scale = n / max(w, h)
        pad_x, pad_y = (n - w * scale) / 2, (n - h * scale) / 2
        m = np.array([[scale, 0, pad_x], [0, scale, pad_y]], np.float64)
        inp = cv2.warpAffine(image, m, (n, n), flags=cv2.INTER_LINEAR,
                             borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0))
        blob = cv2.dnn.blobFromImage(inp, 1 / 127.5, (n, n), (127.5, 127.5, 127.5), swapRB=True)
        a = len(self.anchors)
        raw, logits = _forward_by_size(self.net, blob, (a * 16, a))
        raw = raw.reshape(a, 16)
        scores = 1 / (1 + np.exp(-np.clip(logits.astype(np.float64), -100, 100)))
        keep = scores >= self.min_score
        if not keep.any():
            return []
        raw, scores, anchors = raw[keep], scores[keep], self.anchors[keep]
        centre = anchors + raw[:, 0:2] / n
        half = raw[:, 2:4] / n / 2
        boxes = np.concatenate([centre - half, centre + half], 1)
        kps = anchors[:, None, :] + raw[:, 4:16].reshape(-1, 6, 2) / n
        out = []
        for box, kp, score in weighted_nms(boxes, kps, scores, self.iou_threshold):
            # undo the letterbox: input-normalised -> image pixels
            box = (box.reshape(2, 2) * n - (pad_x, pad_y)) / scale
            kp = (kp * n - (pad_x, pad_y)) / scale
            out.append(FaceDetection(box.reshape(4).astype(np.float32),
                                     kp.astype(np.float32), score))
        return out

    __call__ = detect


# ----------------------------------------------------------------------------- tracker


@dataclass
class FaceMesh:
    """The face found in one frame.

    Attributes:
        landmarks: ``(P, 3)`` float32 (P = 468 or 478, see :attr:`FaceTracker.num_landmarks`),
            image pixels (``z`` relative depth, same scale).
        score: face-mesh confidence in ``[0, 1]``.
        roi: the crop the landmarks came from.
        detected: ``True`` when the detector ran on this frame (``False``: tracked).
        box: ``(4,)`` ``(x0, y0, x1, y1)`` detector box when ``detected``, else ``None``.
    """

    landmarks: np.ndarray
    score: float
    roi: Roi
    detected: bool = False
    box: np.ndarray | None = field(default=None, repr=False)


class FaceTracker:
    """Face-mesh landmarks (478 or 468) frame after frame, as MediaPipe's face-mesh graph does.

    The detector runs on the first frame and whenever the face is lost; otherwise the crop
    follows the previous frame's landmarks (rotated by the eye-corner line 33 -> 263), which
    is faster and steadier than detecting every frame.

    Args:
        models_dir: model cache folder (default ``$TORCHFACE_HOME/models``, ...).
        min_detection_score: BlazeFace confidence to accept a face (MediaPipe: 0.5).
        min_tracking_score: face-mesh score below which the face is lost and the detector runs
            again (MediaPipe: 0.5).
        static: treat every call as a new image (always detect; for unrelated photos).
        haar_fallback: when BlazeFace finds nothing, try OpenCV's Haar cascade boxes as crops
            (faces too small or large for it), kept if the mesh scores above the tracking score.
        num_threads: OpenCV threads (default: leave OpenCV's setting).
        model: ``"auto"`` (478 points where installed, else 468), ``"478"`` or ``"468"``.

    Attributes:
        num_landmarks: 468 or 478; scheme: ``"mediapipe468"`` or ``"mediapipe478"``.

    Raises:
        ModelNotInstalledError: the models are not installed (run ``torchface models install``).

    Example: ``FaceTracker()(frame_bgr)``: a :class:`FaceMesh` (``(478, 3)`` landmarks) or ``None``.
    """

    def __init__(
        self,
        models_dir=None,
        *,
        min_detection_score: float = 0.5,
        min_tracking_score: float = 0.5,
        static: bool = False,
        haar_fallback: bool = False,
        num_threads: int | None = None,
        model: str = "auto",
    ):
        if num_threads is not None:
            cv2.setNumThreads(int(num_threads))
        self.detector = BlazeFace(models_dir, min_score=min_detection_score)
        self.mesh = landmark_model(models_dir, model)
        self.num_landmarks = self.mesh.num_landmarks
        self.scheme = f"mediapipe{self.num_landmarks}"
        # on a fresh detector box the 468 mesh is the more reliable judge of a face: it
        # confirms a new face and refines its crop first (docs/tracking.md, "Measurements
        # and history")
        self._confirm = (FaceMeshModel(models_dir)
                         if isinstance(self.mesh, FaceLandmarkerModel) else None)
        self.min_tracking_score = float(min_tracking_score)
        self.static = bool(static)
        self._haar = None
        if haar_fallback:
            from torchface.video.landmarks.haar import HaarFaceDetector

            self._haar = HaarFaceDetector()
        self._previous: np.ndarray | None = None

    def reset(self) -> None:
        """Forget the tracked face (the next frame runs the detector)."""
        self._previous = None

    def _from_roi(self, image, roi, detected, box=None) -> FaceMesh | None:
        if detected and self._confirm is not None:
            lm, score = self._confirm.run(image, roi)
            if score < self.min_tracking_score:
                return None
            roi = Roi.from_points(lm[:, :2], lm[EYE_CORNERS[0], :2], lm[EYE_CORNERS[1], :2])
        landmarks, score = self.mesh.run(image, roi)
        if score < self.min_tracking_score:
            return None
        return FaceMesh(landmarks, score, roi, detected, box)

    def _detect(self, image) -> FaceMesh | None:
        for det in self.detector.detect(image)[:1]:
            kp = det.keypoints
            roi = Roi.from_points(det.box.reshape(2, 2), kp[0], kp[1])
            face = self._from_roi(image, roi, True, det.box)
            if face is not None:
                return face
        if self._haar is not None:
            for x, y, w, h in self._haar.detect(image)[:3]:
                box = np.array([[x, y], [x + w, y + h]], np.float32)
                # Haar boxes are tighter than BlazeFace's and give no rotation
                roi = Roi.from_points(box, (0.0, 0.0), (1.0, 0.0), scale=1.3)
                face = self._from_roi(image, roi, True, box.reshape(4))
                if face is not None:
                    # one more pass from the mesh's own points gives the usual rotated crop
                    lm = face.landmarks
                    roi = Roi.from_points(lm[:, :2], lm[EYE_CORNERS[0], :2],
                                          lm[EYE_CORNERS[1], :2])
                    return self._from_roi(image, roi, True, box.reshape(4)) or face
        return None

    def process(self, image: np.ndarray) -> FaceMesh | None:
        """The face in one frame.

        Args:
            image: ``(H, W, 3)`` uint8 BGR frame.

        Returns:
            :class:`FaceMesh` (landmarks ``(468, 3)`` float32 pixels, score), or ``None`` when
            no face is found.

        Raises:
            ValueError: ``image`` is not an ``(H, W, 3)`` uint8 array.
        """
        image = _check_image(image)
        face = None
        if self._previous is not None and not self.static:
            lm = self._previous
            roi = Roi.from_points(lm[:, :2], lm[EYE_CORNERS[0], :2], lm[EYE_CORNERS[1], :2])
            face = self._from_roi(image, roi, False)
        if face is None:
            face = self._detect(image)
        self._previous = None if face is None else face.landmarks
        return face

    __call__ = process

