"""A face-box fallback on OpenCV's own Haar cascade (no model download needed).

The cascade ships inside ``opencv-python`` (``cv2.data.haarcascades``). It finds frontal faces
only, gives no landmarks and no rotation, and has more false positives than BlazeFace; the
:class:`~torchface.video.landmarks.detector.FaceTracker` uses it (``haar_fallback=True``) to propose
crops for the face mesh when BlazeFace finds nothing, and the face mesh's own score decides.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

__all__ = ["HaarFaceDetector"]


class HaarFaceDetector:
    """Frontal face boxes from OpenCV's Haar cascade.

    Args:
        cascade: file name in ``cv2.data.haarcascades`` or a path
            (default ``haarcascade_frontalface_default.xml``).
        scale_factor, min_neighbors: ``CascadeClassifier.detectMultiScale`` parameters.
        min_size: smallest face side in pixels, or ``None`` for 1/10 of the shorter image side.
        max_width: images wider than this are downscaled first (speed); boxes come back in
            the original pixels.

    Raises:
        FileNotFoundError: the cascade file is missing or unreadable.
    """

    def __init__(
        self,
        cascade: str = "haarcascade_frontalface_default.xml",
        *,
        scale_factor: float = 1.1,
        min_neighbors: int = 5,
        min_size: int | None = None,
        max_width: int = 640,
    ):
        path = Path(cascade)
        if not path.is_file():
            path = Path(cv2.data.haarcascades) / cascade
        self.classifier = cv2.CascadeClassifier(str(path))
        if self.classifier.empty():
            raise FileNotFoundError(f"cannot load the Haar cascade {path}")
        self.scale_factor = float(scale_factor)
        self.min_neighbors = int(min_neighbors)
        self.min_size = min_size
        self.max_width = int(max_width)

    def detect(self, image: np.ndarray) -> np.ndarray:
        """Face boxes in a BGR (or grey) image.

        Args:
            image: ``(H, W, 3)`` BGR or ``(H, W)`` grey uint8.

        Returns:
            ``(M, 4)`` float32 boxes ``(x, y, w, h)`` in pixels, largest first (``(0, 4)`` when
            none).

        Raises:
            ValueError: ``image`` is not a uint8 image.
        """
        if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.ndim not in (2, 3):
            raise ValueError("image must be an (H, W, 3) BGR or (H, W) grey uint8 array")
        grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
        k = min(1.0, self.max_width / grey.shape[1])
        if k < 1.0:
            grey = cv2.resize(grey, None, fx=k, fy=k, interpolation=cv2.INTER_AREA)
        grey = cv2.equalizeHist(grey)
        side = self.min_size * k if self.min_size else min(grey.shape) / 10
        boxes = self.classifier.detectMultiScale(
            grey, scaleFactor=self.scale_factor, minNeighbors=self.min_neighbors,
            minSize=(int(side), int(side)),
        )
        boxes = np.asarray(boxes, np.float32).reshape(-1, 4) / k
        return boxes[np.argsort(-boxes[:, 2] * boxes[:, 3])]

    __call__ = detect
