"""MediaPipe FaceLandmarker's own blendshape head, run by ``cv2.dnn``: the reference to compare
torchface's weights with.

The head (``face_blendshapes.tflite``, installed with the 478-point network by ``torchface
models install``) reads the image ``x, y`` of 146 of the 478 landmarks and returns 52 scores in
``[0, 1]``: ``_neutral`` and the 51 ARKit-style shapes in MediaPipe's order
(:data:`BLENDSHAPE_NAMES`). It is a learned regressor with no camera, head pose or rig; its
"Left" is the subject's left, as the ICT FaceKit's ``_L``. :func:`to_rig` maps its scores onto
a rig's shape names (``browInnerUp`` and ``cheekPuff`` to both sides).

Example:
    >>> heads = MediaPipeBlendshapes()                                  # doctest: +SKIP
    >>> scores = heads(track.landmarks)        # (T, 478, 2|3) pixels -> (T, 52)  # doctest: +SKIP
"""

from __future__ import annotations

import numpy as np

from torchface.video.landmarks.models import model_path

__all__ = ["BLENDSHAPE_LANDMARKS", "BLENDSHAPE_NAMES", "MediaPipeBlendshapes", "to_rig"]

#: the 478-point landmarks the head reads, in its input order (MediaPipe's
#: ``face_blendshapes_graph.cc``)
BLENDSHAPE_LANDMARKS = (
    0, 1, 4, 5, 6, 7, 8, 10, 13, 14, 17, 21, 33, 37, 39, 40, 46, 52, 53, 54, 55, 58, 61, 63, 65,
    66, 67, 70, 78, 80, 81, 82, 84, 87, 88, 91, 93, 95, 103, 105, 107, 109, 127, 132, 133, 136,
    144, 145, 146, 148, 149, 150, 152, 153, 154, 155, 157, 158, 159, 160, 161, 162, 163, 168,
    172, 173, 176, 178, 181, 185, 191, 195, 197, 234, 246, 249, 251, 263, 267, 269, 270, 276,
    282, 283, 284, 285, 288, 291, 293, 295, 296, 297, 300, 308, 310, 311, 312, 314, 317, 318,
    321, 323, 324, 332, 334, 336, 338, 356, 361, 362, 365, 373, 374, 375, 377, 378, 379, 380,
    381, 382, 384, 385, 386, 387, 388, 389, 390, 397, 398, 400, 402, 405, 409, 415, 454, 466,
    468, 469, 470, 471, 472, 473, 474, 475, 476, 477)
#: the head's 52 outputs, in order
BLENDSHAPE_NAMES = (
    "_neutral", "browDownLeft", "browDownRight", "browInnerUp", "browOuterUpLeft",
    "browOuterUpRight", "cheekPuff", "cheekSquintLeft", "cheekSquintRight", "eyeBlinkLeft",
    "eyeBlinkRight", "eyeLookDownLeft", "eyeLookDownRight", "eyeLookInLeft", "eyeLookInRight",
    "eyeLookOutLeft", "eyeLookOutRight", "eyeLookUpLeft", "eyeLookUpRight", "eyeSquintLeft",
    "eyeSquintRight", "eyeWideLeft", "eyeWideRight", "jawForward", "jawLeft", "jawOpen",
    "jawRight", "mouthClose", "mouthDimpleLeft", "mouthDimpleRight", "mouthFrownLeft",
    "mouthFrownRight", "mouthFunnel", "mouthLeft", "mouthLowerDownLeft", "mouthLowerDownRight",
    "mouthPressLeft", "mouthPressRight", "mouthPucker", "mouthRight", "mouthRollLower",
    "mouthRollUpper", "mouthShrugLower", "mouthShrugUpper", "mouthSmileLeft", "mouthSmileRight",
    "mouthStretchLeft", "mouthStretchRight", "mouthUpperUpLeft", "mouthUpperUpRight",
    "noseSneerLeft", "noseSneerRight")


class MediaPipeBlendshapes:
    """MediaPipe's blendshape head on 478-point landmarks.

    Args:
        models_dir: model cache folder.

    Raises:
        ModelNotInstalledError: ``face_blendshapes.tflite`` is missing (run ``torchface models
            install``).
    """

    def __init__(self, models_dir=None) -> None:
        import cv2

        self.net = cv2.dnn.readNetFromTFLite(str(model_path("blendshapes", models_dir)))

    def __call__(self, landmarks) -> np.ndarray:
        """``(T, 52)`` float32 scores of ``landmarks (T, 478, 2|3)`` (or ``(478, 2|3)``: one
        frame, ``(52,)``), image pixels; a frame with a NaN among the 146 points it reads
        scores NaN.

        Raises:
            ValueError: not 478 points of 2 or 3 coordinates.
        """
        lm = np.asarray(landmarks, dtype=np.float32)
        one = lm.ndim == 2
        lm = lm[None] if one else lm
        if lm.ndim != 3 or lm.shape[1] != 478 or lm.shape[2] not in (2, 3):
            raise ValueError(f"landmarks must be (T, 478, 2|3) (the 478-point scheme), got "
                             f"{np.shape(landmarks)}")
        xy = lm[:, list(BLENDSHAPE_LANDMARKS), :2]
        out = np.full((lm.shape[0], len(BLENDSHAPE_NAMES)), np.nan, np.float32)
        for t in np.flatnonzero(np.isfinite(xy).all((1, 2))):
            self.net.setInput(np.ascontiguousarray(xy[t:t + 1]))
            out[t] = np.asarray(self.net.forward()).reshape(-1)
        return out[0] if one else out


def to_rig(scores, names) -> np.ndarray:
    """MediaPipe's scores ``(T, 52)`` as weights of a rig's shapes ``names`` (``(T, N)``):
    ``fooLeft`` -> ``foo_L`` (or ``fooLeft``), ``browInnerUp`` / ``cheekPuff`` to ``_L`` and ``_R``
    where the rig splits them; shapes the head has no score for are 0."""
    s = np.asarray(scores, dtype=np.float32)
    out = np.zeros(s.shape[:-1] + (len(names),), np.float32)
    index = {n: i for i, n in enumerate(names)}
    for j, name in enumerate(BLENDSHAPE_NAMES[1:], start=1):
        sided = name.replace("Left", "_L").replace("Right", "_R")
        if sided in index:
            targets = [sided]
        elif name in index:
            targets = [name]
        else:  # one score, two sides in the rig (browInnerUp, cheekPuff)
            targets = [n for n in (name + "_L", name + "_R") if n in index]
        for n in targets:
            out[..., index[n]] = s[..., j]
    return out
