"""Gaze from the rig's eye-look shapes: Live Link eye yaw/pitch and the preview's irises.

Rigs with ARKit-like eye shapes (``eyeLookIn_L``, ``eyeLookOut_L``, ``eyeLookUp_L``,
``eyeLookDown_L`` and ``_R``; ARKit's ``eyeLookInLeft`` spelling too) encode where each eye
looks as four weights in ``[0, 1]``. An eye's angle is their difference times the angle a full
weight stands for (:data:`EYE_LOOK_MAX_RAD`, 30 degrees: about what an ARKit eye-look shape at
1 shows; an approximation, a rig's own shapes may mean a little more or less):

* ``yaw`` (radians, positive towards the subject's own left, as the head yaw of
  :func:`torchface.export.csv.head_yaw_pitch_roll`): left eye ``out - in``, right eye
  ``in - out``;
* ``pitch`` (radians, positive looking down, as the head pitch): ``down - up``.

Example:
    >>> import numpy as np
    >>> names = ["eyeLookOut_L", "eyeLookIn_L", "eyeLookUp_L", "eyeLookDown_L"]
    >>> a = eye_angles(np.array([[1.0, 0.0, 0.0, 0.5]]), names)
    >>> np.round(np.degrees(a[0]), 1).tolist()   # (right eye, left eye) x (yaw, pitch)
    [[0.0, 0.0], [30.0, 15.0]]
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

__all__ = ["EYE_LOOK_MAX_RAD", "eye_look_weights", "eye_angles"]

#: the eye rotation a full eye-look weight stands for (radians)
EYE_LOOK_MAX_RAD = math.radians(30.0)

_DIRECTIONS = ("In", "Out", "Up", "Down")
_SIDES = ("Right", "Left")


def _canonical(name: str) -> str:
    n = str(name).strip()
    for suf, full in (("_L", "Left"), ("_R", "Right"), (".L", "Left"), (".R", "Right")):
        if n.endswith(suf):
            n = n[: -len(suf)] + full
            break
    return n[:1].lower() + n[1:]


def eye_look_weights(weights, names: Sequence[str]):
    """The eye-look weights of each eye.

    Args:
        weights: ``(T, N)`` (array or tensor); names: the ``N`` shape names.

    Returns:
        ``(T, 2, 4)`` float64: eye (subject's right, left) x (in, out, up, down), missing
        shapes 0; ``None`` when the rig has none of the eye-look shapes.

    Raises:
        ValueError: ``weights`` is not ``(T, N)`` with ``N = len(names)``.
    """
    w = weights.detach().cpu().numpy() if hasattr(weights, "detach") else np.asarray(weights)
    w = np.asarray(w, np.float64)
    if w.ndim != 2 or w.shape[1] != len(names):
        raise ValueError(f"weights must be (T, {len(names)}), got {w.shape}")
    index = {_canonical(n): i for i, n in enumerate(names)}
    out = np.zeros((w.shape[0], 2, 4))
    found = False
    for e, side in enumerate(_SIDES):
        for d, direction in enumerate(_DIRECTIONS):
            i = index.get(f"eyeLook{direction}{side}")
            if i is not None:
                out[:, e, d] = w[:, i]
                found = True
    return out if found else None


def eye_angles(weights, names: Sequence[str], max_angle: float = EYE_LOOK_MAX_RAD):
    """Eye yaw and pitch per frame from the eye-look shapes (see the module docstring).

    Args:
        weights: ``(T, N)``; names: the ``N`` shape names.
        max_angle: radians a full weight stands for.

    Returns:
        ``(T, 2, 2)`` radians: eye (subject's right, left) x (yaw, pitch); ``None`` when the
        rig has no eye-look shapes.
    """
    look = eye_look_weights(weights, names)
    if look is None:
        return None
    yaw = np.stack([look[:, 0, 0] - look[:, 0, 1], look[:, 1, 1] - look[:, 1, 0]], 1)
    pitch = look[..., 3] - look[..., 2]
    return max_angle * np.stack([yaw, pitch], -1)
