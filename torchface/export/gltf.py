"""An animated avatar as glTF 2.0 binary (``.glb``).

What :func:`write_animation_glb` writes:

* one mesh: the rig's neutral (``POSITION``, ``NORMAL``, triangle indices) with every shape as a
  morph target (``POSITION`` deltas), the shape names in ``mesh.extras.targetNames`` (the
  convention Blender, three.js and Babylon read);
* one node carrying the mesh, the head pose as its ``rotation`` / ``translation`` and the
  default weights;
* one animation: a ``weights`` channel (one key per frame, ``LINEAR``) and, with a pose,
  ``rotation`` and ``translation`` channels on the same node;
* a perspective camera at the origin looking down ``-z`` with the tracking camera's vertical
  field of view, so the animation plays back as the video saw it.

glTF's unit is the metre: a rig in ``cm`` or ``mm`` (``rig.units``) is scaled on the way out;
other units are written as they are. The pose convention is
:mod:`torchface.geometry.camera`'s (``y`` up, the camera looking down ``-z``), which is glTF's
own.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["write_animation_glb", "UNIT_SCALE"]

#: rig unit -> metres
UNIT_SCALE = {"m": 1.0, "cm": 0.01, "mm": 0.001}


def _vertex_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    n = np.zeros_like(v)
    if f.size:
        fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
        for k in range(3):
            np.add.at(n, f[:, k], fn)
    length = np.linalg.norm(n, axis=1, keepdims=True)
    n = np.where(length > 0, n / np.maximum(length, 1e-30), np.array([0.0, 0.0, 1.0]))
    return n.astype(np.float32)


def write_animation_glb(
    path,
    rig,
    weights,
    *,
    fps: float,
    pose=None,
    times=None,
    yfov: float | None = None,
    name: str = "face",
) -> Path:
    """Write the rig and a weights (and head pose) animation as one ``.glb``.

    Args:
        path: output ``.glb`` file.
        rig: a :class:`~torchface.core.rig.BlendshapeRig` (its ``faces`` become the triangles).
        weights: ``(T, N)`` per-frame weights (array or tensor).
        fps: frames per second (key times are ``frame / fps`` unless ``times`` is given).
        pose: ``(T, 6)`` head poses ``(rx, ry, rz, tx, ty, tz)`` (axis-angle radians, rig
            units), or ``None`` for no head motion.
        times: ``(T,)`` key times in seconds (strictly increasing).
        yfov: vertical field of view of the camera, radians (default 40 degrees).
        name: the mesh/node name.

    Returns:
        The path written.

    Raises:
        ValueError: shapes that do not match the rig, no frames, non-finite values.
    """
    from torchface.export.gltf_stream import write_animation_glb_stream

    W = np.asarray(weights.detach().cpu() if hasattr(weights, "detach") else weights,
                   dtype=np.float32)
    if W.ndim != 2 or W.shape[1] != rig.num_shapes:
        raise ValueError(f"weights must be (T, {rig.num_shapes}), got {W.shape}")
    T = W.shape[0]
    if T == 0:
        raise ValueError("no frames to animate")
    t_keys = (np.arange(T, dtype=np.float32) / float(fps) if times is None
              else np.asarray(times, dtype=np.float32).reshape(T))
    P = None if pose is None else np.asarray(
        pose.detach().cpu() if hasattr(pose, "detach") else pose, dtype=np.float64)
    # the whole track is one block of the streamed writer: one glb layout, written once
    return write_animation_glb_stream(path, rig, lambda: [(t_keys, W, P)], fps=fps,
                                      with_pose=P is not None, yfov=yfov, name=name)
