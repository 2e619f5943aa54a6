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
other units are written as they are. The pose convention is :mod:`torchface.video.lift`'s (``y`` up,
the camera looking down ``-z``), which is glTF's own.
"""

from __future__ import annotations

import math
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
    import pygltflib as g
    import torch

    from torchface.video.lift import quaternion_from_axis_angle

    W = np.asarray(weights.detach().cpu() if hasattr(weights, "detach") else weights,
                   dtype=np.float32)
    if W.ndim != 2 or W.shape[1] != rig.num_shapes:
        raise ValueError(f"weights must be (T, {rig.num_shapes}), got {W.shape}")
    T = W.shape[0]
    if T == 0:
        raise ValueError("no frames to animate")
    if not np.isfinite(W).all():
        raise ValueError("weights have NaN or Inf")
    scale = UNIT_SCALE.get(str(rig.units).lower(), 1.0)
    neutral = rig.neutral.detach().cpu().double().numpy()
    deltas = rig.deltas.detach().cpu().double().numpy()
    faces = rig.faces.detach().cpu().numpy().astype(np.uint32)
    pos = (neutral * scale).astype(np.float32)
    nrm = _vertex_normals(neutral, faces.astype(np.int64))
    t_keys = (np.arange(T, dtype=np.float32) / float(fps) if times is None
              else np.asarray(times, dtype=np.float32).reshape(T))
    if T > 1 and np.any(np.diff(t_keys) <= 0):
        raise ValueError("key times must increase strictly")

    blob = bytearray()
    views: list = []
    accessors: list = []

    def add(data: np.ndarray, ctype: int, atype: str, target=None, minmax=False) -> int:
        while len(blob) % 4:
            blob.append(0)
        raw = np.ascontiguousarray(data).tobytes()
        views.append(g.BufferView(buffer=0, byteOffset=len(blob), byteLength=len(raw),
                                  target=target))
        blob.extend(raw)
        count = data.shape[0]
        acc = g.Accessor(bufferView=len(views) - 1, componentType=ctype, count=count, type=atype)
        if minmax:
            flat = data.reshape(count, -1)
            acc.min = flat.min(0).astype(float).tolist()
            acc.max = flat.max(0).astype(float).tolist()
        accessors.append(acc)
        return len(accessors) - 1

    a_pos = add(pos, g.FLOAT, g.VEC3, g.ARRAY_BUFFER, minmax=True)
    a_nrm = add(nrm, g.FLOAT, g.VEC3, g.ARRAY_BUFFER)
    a_idx = add(faces.reshape(-1), g.UNSIGNED_INT, g.SCALAR, g.ELEMENT_ARRAY_BUFFER) \
        if faces.size else None
    targets = []
    for i in range(rig.num_shapes):
        a = add((deltas[i] * scale).astype(np.float32), g.FLOAT, g.VEC3, g.ARRAY_BUFFER,
                minmax=True)
        targets.append({"POSITION": a})
    prim = g.Primitive(attributes=g.Attributes(POSITION=a_pos, NORMAL=a_nrm), indices=a_idx,
                       targets=targets, mode=g.TRIANGLES if faces.size else g.POINTS)
    mesh = g.Mesh(name=name, primitives=[prim], weights=[0.0] * rig.num_shapes,
                  extras={"targetNames": list(rig.names)})

    node = g.Node(name=name, mesh=0)
    a_time = add(t_keys, g.FLOAT, g.SCALAR, minmax=True)
    a_w = add(W.reshape(-1), g.FLOAT, g.SCALAR)
    samplers = [g.AnimationSampler(input=a_time, output=a_w, interpolation=g.ANIM_LINEAR)]
    channels = [g.AnimationChannel(sampler=0, target=g.AnimationChannelTarget(node=0,
                                                                              path=g.WEIGHTS))]
    if pose is not None:
        P = np.asarray(pose.detach().cpu() if hasattr(pose, "detach") else pose, dtype=np.float64)
        if P.shape != (T, 6):
            raise ValueError(f"pose must be ({T}, 6), got {P.shape}")
        if not np.isfinite(P).all():
            raise ValueError("pose has NaN or Inf")
        quat = quaternion_from_axis_angle(torch.from_numpy(P[:, :3])).numpy()
        # consecutive quaternions on the same hemisphere, so LINEAR (slerp) takes the short way
        for i in range(1, T):
            if np.dot(quat[i], quat[i - 1]) < 0:
                quat[i] = -quat[i]
        trans = (P[:, 3:] * scale).astype(np.float32)
        a_r = add(quat.astype(np.float32), g.FLOAT, g.VEC4)
        a_t = add(trans, g.FLOAT, g.VEC3)
        samplers += [g.AnimationSampler(input=a_time, output=a_r, interpolation=g.ANIM_LINEAR),
                     g.AnimationSampler(input=a_time, output=a_t, interpolation=g.ANIM_LINEAR)]
        channels += [
            g.AnimationChannel(sampler=1, target=g.AnimationChannelTarget(node=0,
                                                                          path=g.ROTATION)),
            g.AnimationChannel(sampler=2, target=g.AnimationChannelTarget(node=0,
                                                                          path=g.TRANSLATION)),
        ]
        node.rotation = quat[0].astype(float).tolist()
        node.translation = trans[0].astype(float).tolist()
    node.weights = W[0].astype(float).tolist()
    anim = g.Animation(name="tracking", samplers=samplers, channels=channels)
    camera = g.Camera(type="perspective", perspective=g.Perspective(
        yfov=float(yfov if yfov is not None else math.radians(40.0)), znear=0.01, zfar=100.0,
        aspectRatio=None))
    cam_node = g.Node(name="camera", camera=0)

    gltf = g.GLTF2(
        asset=g.Asset(version="2.0", generator="torchface"),
        scene=0,
        scenes=[g.Scene(nodes=[0, 1])],
        nodes=[node, cam_node],
        meshes=[mesh],
        cameras=[camera],
        animations=[anim],
        accessors=accessors,
        bufferViews=views,
        buffers=[g.Buffer(byteLength=len(blob))],
    )
    gltf.set_binary_blob(bytes(blob))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    gltf.save_binary(str(path))
    return path
