"""The animation ``.glb`` of :func:`torchface.export.gltf.write_animation_glb`, written while the
frames are read, so a track of any length costs the same memory.

A GLB file is a header, a JSON chunk and one binary chunk. Every byte length in the JSON follows
from the frame count and the rig alone, and the few values the JSON needs from the animation (the
first and last key time, the first frame's weights and pose) come from a first pass over the
frames; the second pass writes each block of frames straight into its place in the binary chunk.
The result is the file :func:`write_animation_glb` writes for the same arrays (the tests compare
them byte by byte).
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np

__all__ = ["write_animation_glb_stream"]


def _np(x, dtype):
    return np.asarray(x.detach().cpu() if hasattr(x, "detach") else x, dtype=dtype)


class _Buffer:
    """The binary chunk's layout: buffer views and accessors, 4-byte aligned; the rig's bytes
    are kept, the animation's only reserved (written in place by the second pass)."""

    def __init__(self, g):
        self.g, self.blob, self.views, self.accessors, self.offset = g, bytearray(), [], [], 0

    def _view(self, nbytes: int, target=None) -> int:
        self.offset += -self.offset % 4
        self.views.append(self.g.BufferView(buffer=0, byteOffset=self.offset, byteLength=nbytes,
                                            target=target))
        start = self.offset
        self.offset += nbytes
        return start

    def add(self, data: np.ndarray, ctype: int, atype: str, target=None, minmax=False) -> int:
        """Append ``data``; returns its accessor index."""
        raw = np.ascontiguousarray(data).tobytes()
        start = self._view(len(raw), target)
        self.blob.extend(b"\0" * (start - len(self.blob)))
        self.blob.extend(raw)
        count = data.shape[0]
        acc = self.g.Accessor(bufferView=len(self.views) - 1, componentType=ctype, count=count,
                              type=atype)
        if minmax:
            flat = data.reshape(count, -1)
            acc.min = flat.min(0).astype(float).tolist()
            acc.max = flat.max(0).astype(float).tolist()
        self.accessors.append(acc)
        return len(self.accessors) - 1

    def reserve(self, count: int, width: int, atype: str, minmax=None) -> tuple[int, int]:
        """Room for ``count`` float32 items of ``width``; returns (accessor, byte offset)."""
        start = self._view(count * width * 4)
        acc = self.g.Accessor(bufferView=len(self.views) - 1, componentType=self.g.FLOAT,
                              count=count, type=atype)
        if minmax is not None:
            acc.min, acc.max = minmax
        self.accessors.append(acc)
        return len(self.accessors) - 1, start


def _scan(blocks, N: int, with_pose: bool):
    """Pass 1: check every block; returns ``(T, t_first, t_last, first_w, first_p)``."""
    T, t_first, t_last, first_w, first_p = 0, None, None, None, None
    for times, weights, pose in blocks():
        t = _np(times, np.float32).reshape(-1)
        W = _np(weights, np.float32)
        if W.ndim != 2 or W.shape != (t.size, N):
            raise ValueError(f"weights must be ({t.size}, {N}), got {W.shape}")
        if not np.isfinite(W).all():
            raise ValueError("weights have NaN or Inf")
        if with_pose:
            P = _np(pose, np.float64)
            if P.shape != (t.size, 6):
                raise ValueError(f"pose must be ({t.size}, 6), got {P.shape}")
            if not np.isfinite(P).all():
                raise ValueError("pose has NaN or Inf")
        if t.size == 0:
            continue
        steps = np.diff(t) if t_last is None else np.diff(np.r_[np.float32(t_last), t])
        if np.any(steps <= 0):
            raise ValueError("key times must increase strictly")
        if first_w is None:
            t_first, first_w = t[0], W[0].copy()
            first_p = P[0].copy() if with_pose else None
        t_last = t[-1]
        T += t.size
    if T == 0:
        raise ValueError("no frames to animate")
    return T, t_first, t_last, first_w, first_p


def _rig_mesh(g, buf: _Buffer, rig, scale: float, name: str):
    """The rig's neutral, normals, triangles and morph targets into ``buf``: a glTF mesh."""
    N = rig.num_shapes
    neutral = rig.neutral.detach().cpu().double().numpy()
    deltas = rig.deltas.detach().cpu().double().numpy()
    faces = rig.faces.detach().cpu().numpy().astype(np.uint32)
    from torchface.export.gltf import _vertex_normals

    pos = (neutral * scale).astype(np.float32)
    nrm = _vertex_normals(neutral, faces.astype(np.int64))
    a_pos = buf.add(pos, g.FLOAT, g.VEC3, g.ARRAY_BUFFER, minmax=True)
    a_nrm = buf.add(nrm, g.FLOAT, g.VEC3, g.ARRAY_BUFFER)
    a_idx = buf.add(faces.reshape(-1), g.UNSIGNED_INT, g.SCALAR, g.ELEMENT_ARRAY_BUFFER) \
        if faces.size else None
    targets = []
    for i in range(N):
        a = buf.add((deltas[i] * scale).astype(np.float32), g.FLOAT, g.VEC3, g.ARRAY_BUFFER,
                    minmax=True)
        targets.append({"POSITION": a})
    prim = g.Primitive(attributes=g.Attributes(POSITION=a_pos, NORMAL=a_nrm), indices=a_idx,
                       targets=targets, mode=g.TRIANGLES if faces.size else g.POINTS)
    return g.Mesh(name=name, primitives=[prim], weights=[0.0] * N,
                  extras={"targetNames": list(rig.names)})


def _same_hemisphere(quat: np.ndarray, last_q):
    """Flip consecutive quaternions onto one hemisphere, so LINEAR (slerp) goes the short way;
    ``last_q`` is the previous block's last one (or ``None``)."""
    for i in range(len(quat)):
        prev = quat[i - 1] if i else last_q
        if prev is not None and np.dot(quat[i], prev) < 0:
            quat[i] = -quat[i]
    return quat


def _write_frames(f, base: int, offsets: dict, blocks, T: int, N: int, scale: float) -> None:
    """Pass 2: each block's key times, weights (and pose) into its reserved place."""
    import torch

    from torchface.geometry.camera import quaternion_from_axis_angle

    row, last_q = 0, None
    for times, weights, pose in blocks():
        t = _np(times, np.float32).reshape(-1)
        n = t.size
        if n == 0:
            continue
        if row + n > T:
            raise ValueError("the frames changed between the two passes")
        f.seek(base + offsets["time"] + 4 * row)
        f.write(np.ascontiguousarray(t).tobytes())
        f.seek(base + offsets["weights"] + 4 * N * row)
        f.write(np.ascontiguousarray(_np(weights, np.float32)).tobytes())
        if "rotation" in offsets:
            P = _np(pose, np.float64)
            quat = quaternion_from_axis_angle(torch.from_numpy(P[:, :3])).numpy()
            last_q = _same_hemisphere(quat, last_q)[-1].copy()
            f.seek(base + offsets["rotation"] + 16 * row)
            f.write(np.ascontiguousarray(quat.astype(np.float32)).tobytes())
            f.seek(base + offsets["translation"] + 12 * row)
            f.write(np.ascontiguousarray((P[:, 3:] * scale).astype(np.float32)).tobytes())
        row += n
    if row != T:
        raise ValueError("the frames changed between the two passes")


def write_animation_glb_stream(
    path,
    rig,
    blocks: Callable[[], Iterable[tuple]],
    *,
    fps: float,
    with_pose: bool = True,
    yfov: float | None = None,
    name: str = "face",
) -> Path:
    """Write the rig and a weights (and head pose) animation as one ``.glb``, block by block.

    Args:
        path: output ``.glb`` file.
        rig: a :class:`~torchface.core.rig.BlendshapeRig`.
        blocks: called twice; each call returns an iterable of ``(times (B,), weights (B, N),
            pose (B, 6) | None)`` blocks of consecutive frames (seconds; weights; axis-angle
            radians and rig units), the same frames both times.
        fps: frames per second (recorded nowhere else than in the key times).
        with_pose: animate the head pose (``pose`` must then be given in every block).
        yfov: vertical field of view of the camera, radians (default 40 degrees).
        name: the mesh/node name.

    Returns:
        The path written.

    Raises:
        ValueError: shapes that do not match the rig, no frames, non-finite values, key times
            that do not increase, blocks that differ between the two passes.
    """
    import pygltflib as g
    import torch

    from torchface.export.gltf import UNIT_SCALE
    from torchface.geometry.camera import quaternion_from_axis_angle

    N = rig.num_shapes
    T, t_first, t_last, first_w, first_p = _scan(blocks, N, with_pose)
    scale = UNIT_SCALE.get(str(rig.units).lower(), 1.0)
    buf = _Buffer(g)
    mesh = _rig_mesh(g, buf, rig, scale, name)

    node = g.Node(name=name, mesh=0)
    a_time, o_time = buf.reserve(T, 1, g.SCALAR, ([float(t_first)], [float(t_last)]))
    a_w, o_w = buf.reserve(T * N, 1, g.SCALAR)
    offsets = {"time": o_time, "weights": o_w}
    samplers = [g.AnimationSampler(input=a_time, output=a_w, interpolation=g.ANIM_LINEAR)]
    channels = [g.AnimationChannel(sampler=0, target=g.AnimationChannelTarget(node=0,
                                                                              path=g.WEIGHTS))]
    if with_pose:
        a_r, o_r = buf.reserve(T, 4, g.VEC4)
        a_t, o_t = buf.reserve(T, 3, g.VEC3)
        offsets.update(rotation=o_r, translation=o_t)
        samplers += [g.AnimationSampler(input=a_time, output=a_r, interpolation=g.ANIM_LINEAR),
                     g.AnimationSampler(input=a_time, output=a_t, interpolation=g.ANIM_LINEAR)]
        channels += [
            g.AnimationChannel(sampler=1, target=g.AnimationChannelTarget(node=0,
                                                                          path=g.ROTATION)),
            g.AnimationChannel(sampler=2, target=g.AnimationChannelTarget(node=0,
                                                                          path=g.TRANSLATION)),
        ]
        q0 = quaternion_from_axis_angle(torch.from_numpy(first_p[None, :3])).numpy()[0]
        node.rotation = q0.astype(float).tolist()
        node.translation = (first_p[3:] * scale).astype(np.float32).astype(float).tolist()
    node.weights = first_w.astype(float).tolist()
    camera = g.Camera(type="perspective", perspective=g.Perspective(
        yfov=float(yfov if yfov is not None else math.radians(40.0)), znear=0.01, zfar=100.0,
        aspectRatio=None))
    gltf = g.GLTF2(
        asset=g.Asset(version="2.0", generator="torchface"),
        scene=0,
        scenes=[g.Scene(nodes=[0, 1])],
        nodes=[node, g.Node(name="camera", camera=0)],
        meshes=[mesh],
        cameras=[camera],
        animations=[g.Animation(name="tracking", samplers=samplers, channels=channels)],
        accessors=buf.accessors,
        bufferViews=buf.views,
        buffers=[g.Buffer(byteLength=buf.offset)],
    )
    json_blob = gltf.gltf_to_json(separators=(",", ":"), indent=None).encode("utf-8")
    json_blob += b" " * (-(12 + len(json_blob)) % 4)
    total = 12 + 8 + len(json_blob) + 8 + buf.offset

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        f.write(b"glTF" + struct.pack("<II", 2, total))
        f.write(struct.pack("<I", len(json_blob)) + b"JSON" + json_blob)
        f.write(struct.pack("<I", buf.offset) + b"BIN\0")
        base = f.tell()
        f.write(buf.blob)
        f.truncate(base + buf.offset)
        _write_frames(f, base, offsets, blocks, T, N, scale)
    return path
