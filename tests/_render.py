"""A rendered ICT head clip of known expression and pose, for tests that run the real
landmark network on it."""

from __future__ import annotations

import numpy as np
import torch


def ict_head_clip(path, head_path, weights, rotations):
    """Render the ICT head (skin, dark brows, lips, eyes with irises) to an MP4 at 640x480,
    f = 900 px: frame ``t`` with the shapes of ``weights`` (name -> ``(T,)``) and head
    rotation ``rotations[t]`` (``(T, 3, 3)``, about the middle of the face, which sits on the
    optical axis). The true pose of frame ``t`` is ``(axis-angle of rotations[t], t_t)``."""
    import cv2

    from torchface import load_rig
    from torchface.geometry.camera import PinholeCamera
    from torchface.render.raster import render_mesh

    rig = load_rig(head_path)
    d = np.load(head_path)
    n = d["neutral"].astype(np.float64)
    V = len(n)
    faces = d["faces"].astype(np.int64)
    keep = ~((faces >= 24591) & (faces <= 25350)).any(1)  # the kit's see-through meshes
    col = np.tile([0.72, 0.55, 0.45], (V, 1))
    lm = d["landmarks_ibug68"]
    face = np.arange(9409)

    def near(points, radius):
        dist = np.linalg.norm(n[face][:, None] - points[None], axis=-1).min(1)
        return face[dist < radius]

    col[near(n[lm[48:68]], 0.4)] = (0.60, 0.32, 0.32)
    brows = n[lm[17:27]] + np.array([0, 0.2, 0])
    col[near(np.concatenate([a + np.linspace(0, 1, 5)[:, None] * (b - a) for a, b in
                             zip(brows[:-1], brows[1:], strict=True)]), 0.5)] = (0.25, 0.18, 0.14)
    col[11248:13294] = (0.25, 0.1, 0.1)
    col[17039:21451] = (0.85, 0.83, 0.78)
    for a, b in ((21451, 23021), (23021, 24591)):
        ball = np.arange(a, b)
        u = n[ball] - (n[ball].min(0) + n[ball].max(0)) / 2
        cos = u[:, 2] / np.linalg.norm(u, axis=1)
        col[ball] = (0.85, 0.82, 0.8)
        col[ball[cos > np.cos(np.radians(27))]] = (0.3, 0.2, 0.12)
        col[ball[cos > np.cos(np.radians(12))]] = 0.03
    col[25351:] = 0.08
    colours = torch.as_tensor(col, dtype=torch.float32)
    names = list(rig.names)
    W = torch.zeros(len(rotations), rig.num_shapes)
    for name, curve in weights.items():
        W[:, names.index(name)] = torch.as_tensor(np.asarray(curve, np.float32))
    centre = rig.neutral[:9409].mean(0)
    focal, dist = 900.0, 900.0 * 16.0 / (0.32 * 640)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 30.0, (640, 480))
    for t in range(len(rotations)):
        verts = rig.neutral + torch.einsum("n,nvc->vc", W[t], rig.deltas)
        R = torch.as_tensor(rotations[t], dtype=torch.float32)
        cam = PinholeCamera(focal=focal, rotation=R,
                            translation=-R @ centre + torch.tensor([0.0, 0.0, -dist]))
        img = render_mesh(verts, torch.as_tensor(faces[keep]), image_size=(640, 480),
                          camera=cam, color=colours, background=(0.45, 0.5, 0.55),
                          light_dir=(0.2, 0.4, 1.0), ambient=0.35, diffuse=0.65,
                          specular=0.05)
        writer.write(np.ascontiguousarray(img.numpy()[..., ::-1]))
    writer.release()


def rotation(axis, angle):
    """``(3, 3)`` float64: ``angle`` radians about ``axis``."""
    from kornia.geometry.conversions import axis_angle_to_rotation_matrix

    v = torch.as_tensor(axis, dtype=torch.float64)
    return axis_angle_to_rotation_matrix((v / v.norm() * angle)[None])[0]
