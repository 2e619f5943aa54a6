r"""Head rotation from the network's own 3D points, fused with the fit's.

The joint fit finds the head pose that, with the rig's shapes, best reprojects the network's
2D points. Where the network moves its points in ways the rig's geometry does not predict (a
lowered brow, a wink, an open jaw), the fit's pose takes up part of that motion: its pitch
under-reads the true pitch, and its error tracks the expression.

The MediaPipe networks also report a relative depth per point. Aligning the rig's neutral
landmark vertices to those 3D points (orthogonal Procrustes, :func:`network_rotation`) gives a
second estimate with other errors: its changes follow the truth more closely, but its absolute
orientation carries the network's own idea of a frontal face. The network sees the face along
the ray from the camera, so the estimate is turned from that ray to the optical axis
(:func:`ray_rotation`). Expressions bias it too (it is the rig's *neutral* fitted to an
expressive face), but differently, so :func:`fuse_rotations` averages the two per frame
(chordal mean, equal weights), the network's shifted by one constant ``offset`` onto the fit's
over the calibration frames (:func:`rotation_offset`); :func:`fuse_pose` applies it to
``(T, 6)`` poses, keeping the fitted face's centre where the fit put it. The numbers behind
each choice: docs/tracking.md, "Head rotation: the fit's and the network's 3D points', fused".

For landmarks without the networks' errors (exact projections of a rig, markers) the fit's
rotation alone is the better one: ``track(..., rotation="fit")``. Live tracking uses the NumPy
twin :class:`~torchface.video.fitting.frame_fit.FrameRotation` (its offset the running mean so
far). All functions are batched, differentiable where SVD is, and follow their inputs' dtype
and device.
"""

from __future__ import annotations

import torch
from torch import Tensor

from torchface.geometry.camera import axis_angle_to_matrix, matrix_to_axis_angle

__all__ = ["FUSION_WEIGHT", "MIN_POINTS", "fuse_pose", "fuse_rotations", "network_rotation",
           "project_to_rotation", "ray_rotation", "rotation_offset"]

#: the network rotation's share in the fused one: the least error on the read-out's training
#: renders, not chosen on the benchmark (docs/tracking.md, sixth pass)
FUSION_WEIGHT = 0.5
#: frames with fewer points that have a finite depth keep the fit's rotation
MIN_POINTS = 32

# image (x right, y down, depth away from the camera) -> camera frame (x right, y up, z to
# the viewer), the frame of ``torchface.geometry.camera.transform_points``
_IMAGE_TO_CAMERA = (1.0, -1.0, -1.0)


def project_to_rotation(M: Tensor) -> Tensor:
    """The nearest rotation (Frobenius) to each ``(..., 3, 3)`` matrix: ``U diag(1, 1,
    det(U V^T)) V^T`` of its SVD. Dtype and device follow ``M``."""
    u, _, vh = torch.linalg.svd(M)
    d = torch.linalg.det(u @ vh)
    flip = torch.ones(M.shape[:-1], dtype=M.dtype, device=M.device)
    flip[..., -1] = torch.where(d < 0, -1.0, 1.0).to(M.dtype)
    return (u * flip[..., None, :]) @ vh


def network_rotation(points: Tensor, rig_points: Tensor, mask: Tensor | None = None) -> Tensor:
    """The rotation taking ``rig_points`` onto the network's 3D ``points`` (orthogonal
    Procrustes with scale; no reflection).

    Args:
        points: ``(B, K, 3)`` the network's points: ``x, y`` pixels (``y`` down) and its
            relative depth (away from the camera, in the network's units, roughly pixels).
        rig_points: ``(K, 3)`` or ``(B, K, 3)`` the same points on the rig (rig frame).
        mask: ``(B, K)`` bool, the points to use (default: those with all three finite).

    Returns:
        ``(B, 3, 3)`` rig frame -> camera frame rotations (as seen by the network, i.e. along
        the ray to the face: see :func:`ray_rotation`). A frame with fewer than
        :data:`MIN_POINTS` usable points gets the identity.
    """
    if points.ndim != 3 or points.shape[-1] != 3:
        raise ValueError(f"points must be (B, K, 3), got {tuple(points.shape)}")
    if rig_points.shape[-2:] != points.shape[-2:]:
        raise ValueError(f"rig_points must be (K, 3) or (B, K, 3) with K = {points.shape[1]}, "
                         f"got {tuple(rig_points.shape)}")
    ok = torch.isfinite(points).all(-1)
    if mask is not None:
        ok = ok & mask.to(torch.bool)
    w = ok.to(points.dtype)
    n = w.sum(-1)
    w = w / n.clamp_min(1)[:, None]
    Y = points.nan_to_num() * points.new_tensor(_IMAGE_TO_CAMERA)
    X = rig_points.to(points).expand_as(Y)
    Yc = Y - (w[..., None] * Y).sum(-2, keepdim=True)
    Xc = X - (w[..., None] * X).sum(-2, keepdim=True)
    M = (Yc * w[..., None]).transpose(-1, -2) @ Xc
    eye = torch.eye(3, dtype=points.dtype, device=points.device)
    few = n < MIN_POINTS
    M = torch.where(few[:, None, None], eye, M)
    return project_to_rotation(M)


def ray_rotation(centre: Tensor) -> Tensor:
    """``(B, 3, 3)`` the rotation turning the optical axis (``-z``) onto the ray to each
    camera-frame point ``centre (B, 3)`` (rig units; the face is at ``z < 0``).

    :func:`fuse_pose` takes the ray to the rig frame's origin (the pose's translation; for the
    ICT rig the middle of the head), which did better than the ray to the face's landmark
    centroid (docs/tracking.md, "Head rotation: the fit's and the network's 3D points', fused")."""
    ray = centre / centre.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    axis = torch.stack([ray[:, 1], -ray[:, 0], torch.zeros_like(ray[:, 0])], -1)  # -z x ray
    s = axis.norm(dim=-1)
    angle = torch.atan2(s, -ray[:, 2])
    aa = axis / s.clamp_min(1e-12)[:, None] * angle[:, None]
    return axis_angle_to_matrix(aa)


def rotation_offset(fit: Tensor, network: Tensor) -> Tensor:
    """``(3, 3)`` the constant rotation ``C`` with ``C @ network ~ fit`` on average (chordal
    mean of ``fit network^T`` over the frames): ``fit``, ``network`` ``(T, 3, 3)``."""
    if fit.shape != network.shape or fit.ndim != 3 or fit.shape[0] == 0:
        raise ValueError(f"fit and network must be the same (T, 3, 3), T >= 1; got "
                         f"{tuple(fit.shape)} and {tuple(network.shape)}")
    return project_to_rotation((fit @ network.transpose(-1, -2)).mean(0))


def fuse_rotations(fit: Tensor, network: Tensor, offset: Tensor,
                   weight: float = FUSION_WEIGHT) -> Tensor:
    """``(T, 3, 3)`` the chordal mean of ``fit`` and ``offset @ network`` (``(T, 3, 3)``;
    ``offset (3, 3)``), the latter with share ``weight`` in ``[0, 1]``."""
    if not 0.0 <= weight <= 1.0:
        raise ValueError(f"weight must be in [0, 1], got {weight}")
    return project_to_rotation((1.0 - weight) * fit + weight * (offset.to(fit) @ network))


def fuse_pose(pose: Tensor, points: Tensor, rig_points: Tensor, centre: Tensor, offset: Tensor,
              weight: float = FUSION_WEIGHT) -> Tensor:
    """Poses with the fused rotation (module docstring).

    Args:
        pose: ``(T, 6)`` the fit's head poses (axis-angle radians, translation in rig units).
        points: ``(T, K, 3)`` the network's points at the rig's landmark vertices (pixels and
            its relative depth; NaN: missing).
        rig_points: ``(K, 3)`` the rig's neutral at those vertices (rig frame).
        centre: ``(T, 3)`` a rig-frame point that keeps its camera-frame position (e.g. the
            fitted face's landmark centroid), so the face does not move in the image.
        offset: ``(3, 3)`` from :func:`rotation_offset` (the same run's calibration frames).
        weight: the network rotation's share.

    Returns:
        ``(T, 6)`` poses; frames with fewer than :data:`MIN_POINTS` points with a depth keep
        their pose.
    """
    R = axis_angle_to_matrix(pose[:, :3])
    t = pose[:, 3:]
    c = R @ centre[..., None]  # the centre, rotated into the camera frame
    net = ray_rotation(t) @ network_rotation(points, rig_points)
    Rf = fuse_rotations(R, net, offset, weight)
    t_new = t + (c - Rf @ centre[..., None])[..., 0]
    out = torch.cat([matrix_to_axis_angle(Rf), t_new], -1)
    enough = torch.isfinite(points).all(-1).sum(-1) >= MIN_POINTS
    return torch.where(enough[:, None], out, pose)
