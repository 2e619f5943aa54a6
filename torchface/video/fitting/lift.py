r"""From image landmarks to a rough 3D sketch of the rig's landmark vertices.

Per frame (docs/method.md, "Frame-by-frame reproduction"): 2D (or 2D + z) landmarks
-> head pose -> the positions of the landmark vertices in the rig's own frame, measured from
**the person's own neutral face** -> a sketch for eq (9).

The camera, its conventions (image size ``(W, H)``, ``v`` down, an OpenGL-style camera frame
looking down ``-z``, poses ``(rx, ry, rz, tx, ty, tz)`` with ``X_cam = R X_rig + t``) and the
projection are :mod:`torchface.geometry.camera`'s; :func:`camera_matrix`, :func:`project`,
:func:`transform_points` and the rotation helpers are importable from here too.

The math is in pure, batched tensor functions (:func:`solve_pose`, :func:`back_project`,
:func:`estimate_neutral`); :class:`Lifter` keeps what one rig and one camera need (the
landmark vertices' neutral and deltas, per-landmark rigidity weights, the person's neutral
once estimated).
"""

from __future__ import annotations

import torch
from torch import Tensor

# the camera is torchface.geometry.camera's; its names stay importable from here (the same
# objects: one camera_matrix, one project)
from torchface.geometry.camera import (  # noqa: F401
    axis_angle_to_matrix,
    camera_matrix,
    matrix_to_axis_angle,
    normalize_pixels,
    project,
    quaternion_from_axis_angle,
    transform_points,
)

__all__ = [
    "solve_pose",
    "back_project",
    "rigidity_weights",
    "estimate_neutral",
    "Lifter",
]


# --------------------------------------------------------------------------------------------
# pose
# --------------------------------------------------------------------------------------------
def _weak_perspective_pose(X: Tensor, x: Tensor, w: Tensor) -> Tensor:
    """Closed-form scaled-orthographic pose: a starting point for Gauss-Newton.

    ``X (B, K, 3)`` model points, ``x (B, K, 2)`` normalised image points, ``w (B, K)`` weights.
    """
    wsum = w.sum(-1, keepdim=True).clamp_min(1e-12)
    Xc = (w[..., None] * X).sum(-2) / wsum
    xc = (w[..., None] * x).sum(-2) / wsum
    dX = X - Xc[..., None, :]
    dx = x - xc[..., None, :]
    wdX = w[..., None] * dX
    A = wdX.transpose(-1, -2) @ dX  # (B, 3, 3)
    Bm = (w[..., None] * dx).transpose(-1, -2) @ dX  # (B, 2, 3)
    eye = torch.eye(3, dtype=X.dtype, device=X.device)
    M = torch.linalg.solve(A + 1e-9 * eye, Bm.transpose(-1, -2)).transpose(-1, -2)  # (B, 2, 3)
    m1, m2 = M[..., 0, :], M[..., 1, :]
    s = 0.5 * (m1.norm(dim=-1) + m2.norm(dim=-1)).clamp_min(1e-12)
    r3 = torch.linalg.cross(m1, m2)
    Rraw = torch.stack([m1, m2, r3 / s[..., None]], -2) / s[..., None, None]
    U, _, Vh = torch.linalg.svd(Rraw)
    det = torch.linalg.det(U @ Vh)
    D = torch.diag_embed(torch.stack([torch.ones_like(det), torch.ones_like(det), det], -1))
    R = U @ D @ Vh
    depth = 1.0 / s
    RXc = (R @ Xc[..., None]).squeeze(-1)
    t = torch.stack([xc[..., 0] * depth - RXc[..., 0], xc[..., 1] * depth - RXc[..., 1],
                     -depth - RXc[..., 2]], -1)
    return torch.cat([matrix_to_axis_angle(R), t], -1)


def solve_pose(
    model_points: Tensor,
    image_points: Tensor,
    camera: Tensor,
    *,
    weights: Tensor | None = None,
    init: Tensor | None = None,
    iterations: int = 8,
) -> Tensor:
    r"""Batched perspective-n-point: the head pose that best projects ``model_points``.

    Minimises ``sum_k w_k ||proj(R X_k + t) - x_k||^2`` (normalised image coordinates) with
    Levenberg-Marquardt on a left-multiplicative rotation update, every frame of the batch at
    once; started from a closed-form scaled-orthographic pose (or ``init``). A batched tensor
    version of ``cv2.solvePnP(..., SOLVEPNP_ITERATIVE)`` (docs/tracking.md, "Measurements and
    history").

    Args:
        model_points: ``(K, 3)`` or ``(B, K, 3)`` rig-frame points.
        image_points: ``(B, K, 2)`` pixels (or ``(K, 2)`` for one frame).
        camera: ``(3, 3)`` intrinsics.
        weights: ``(K,)`` or ``(B, K)`` non-negative point weights (default 1).
        init: ``(B, 6)`` starting poses (default: the closed form).
        iterations: LM iterations.

    Returns:
        ``(B, 6)`` (or ``(6,)``) poses ``(rx, ry, rz, tx, ty, tz)``, dtype/device of
        ``image_points``.

    Raises:
        ValueError: mismatched shapes or fewer than 4 points.
    """
    squeeze = image_points.ndim == 2
    if squeeze:
        image_points = image_points[None]
    if image_points.ndim != 3 or image_points.shape[-1] != 2:
        raise ValueError(f"image_points must be (B, K, 2), got {tuple(image_points.shape)}")
    B, K, _ = image_points.shape
    if K < 4:
        raise ValueError(f"pose needs at least 4 points, got {K}")
    dtype, device = image_points.dtype, image_points.device
    X = model_points.to(dtype=dtype, device=device)
    if X.ndim == 2 and X.shape == (K, 3):
        X = X.expand(B, K, 3)
    if X.shape != (B, K, 3):
        raise ValueError(f"model_points must be (K, 3) or (B, K, 3) with K = {K}, B = {B}, "
                         f"got {tuple(model_points.shape)}")
    w = torch.ones(B, K, dtype=dtype, device=device) if weights is None else (
        weights.to(dtype=dtype, device=device).expand(B, K))
    cam = camera.to(dtype=dtype, device=device)
    x = normalize_pixels(image_points, cam)
    if init is None:
        pose = _weak_perspective_pose(X, x, w)
    else:
        pose = init.to(device=device, dtype=dtype).clone()
    R = axis_angle_to_matrix(pose[:, :3])
    t = pose[:, 3:]
    lam = torch.full((B, 1, 1), 1e-3, dtype=dtype, device=device)
    eye6 = torch.eye(6, dtype=dtype, device=device)
    sw = w.sqrt()

    def residual(R, t):
        P = torch.baddbmm(t[:, None], X, R.transpose(-1, -2))
        d = (-P[..., 2]).clamp_min(1e-9)
        return P, d, (P[..., :2] / d[..., None] - x) * sw[..., None]

    P, d, r = residual(R, t)
    cost = (r * r).sum((-1, -2))
    for _ in range(iterations):
        RX = P - t[:, None]
        ax, ay, az = RX.unbind(-1)
        # the Jacobian's entries as (B, K) fields, written out (tiny batched matmuls and
        # cross products are slow on CPU): proj = (Px, Py) / (-Pz); dP/d(delta) = -[R X]_x for
        # R <- exp(delta) R, so d(proj)/d(delta) = (R X) x j for each row j of d(proj)/dP
        inv = sw / d
        cx = P[..., 0] * inv / d
        cy = P[..., 1] * inv / d
        zero = torch.zeros_like(inv)
        Jx = torch.stack([ay * cx, az * inv - ax * cx, -ay * inv, inv, zero, cx], -2)
        Jy = torch.stack([ay * cy - az * inv, -ax * cy, ax * inv, zero, inv, cy], -2)
        J = torch.cat([Jx, Jy], -1)  # (B, 6, 2K)
        H = J @ J.transpose(-1, -2)
        g = J @ torch.cat([r[..., 0], r[..., 1]], -1)[..., None]
        Hd = H + lam * torch.diag_embed(torch.diagonal(H, dim1=-2, dim2=-1)) + 1e-12 * eye6
        step = -torch.linalg.solve(Hd, g).squeeze(-1)
        R_new = axis_angle_to_matrix(step[:, :3]) @ R
        t_new = t + step[:, 3:]
        P_new, d_new, r_new = residual(R_new, t_new)
        cost_new = (r_new * r_new).sum((-1, -2))
        better = cost_new <= cost
        b3 = better[:, None, None]
        R = torch.where(b3, R_new, R)
        t = torch.where(better[:, None], t_new, t)
        P = torch.where(b3, P_new, P)
        d = torch.where(better[:, None], d_new, d)
        r = torch.where(b3, r_new, r)
        cost = torch.where(better, cost_new, cost)
        lam = torch.where(b3, lam * 0.3, lam * 10).clamp(1e-7, 1e7)
    out = torch.cat([matrix_to_axis_angle(R), t], -1)
    return out[0] if squeeze else out


# --------------------------------------------------------------------------------------------
# lifting
# --------------------------------------------------------------------------------------------
def back_project(
    image_points: Tensor,
    pose: Tensor,
    camera: Tensor,
    depth_points: Tensor,
    z: Tensor | None = None,
) -> Tensor:
    r"""Lift image points to the rig frame, at the depth of a 3D model of the face.

    Each point goes along its camera ray to a depth taken from the model:

    * 2D schemes (``z`` is ``None``): the camera-frame depth of the corresponding model point
      ``R X_k + t`` (the rig's depth);
    * 2D + z schemes (the face-mesh's ``z``, in pixel-like units, smaller = nearer the camera):
      ``d_k = d_mean + (z_k - mean(z)) * d_mean / f``, the model's own relative depth scaled
      to the face's mean distance ``d_mean`` (so any offset of ``z`` cancels);

    then back through the pose: ``X = R^T (P - t)``.

    Args:
        image_points: ``(B, K, 2)`` pixels.
        pose: ``(B, 6)``.
        camera: ``(3, 3)``.
        depth_points: ``(K, 3)`` or ``(B, K, 3)`` rig-frame model points giving the depth.
        z: ``(B, K)`` model depths in pixel units (NaN: none for that point, which then
            takes the model's depth), or ``None``.

    Returns:
        ``(B, K, 3)`` rig-frame positions (rig units) of the landmarks.
    """
    cam = camera.to(image_points)
    x = normalize_pixels(image_points, cam)
    P_model = transform_points(depth_points.to(image_points), pose)
    d_model = -P_model[..., 2]
    if z is None:
        d = d_model
    else:
        # a NaN z (a point without one, or a missing point) takes the model's depth and
        # takes no part in the mean
        z = z.to(image_points)
        has = torch.isfinite(z)
        d_mean = d_model.mean(-1, keepdim=True)
        z0 = torch.where(has, z, torch.zeros_like(z))
        z_mean = z0.sum(-1, keepdim=True) / has.sum(-1, keepdim=True).clamp_min(1)
        d = torch.where(has, d_mean + (z0 - z_mean) * d_mean / cam[0, 0], d_model)
    P = torch.cat([x * d[..., None], -d[..., None]], -1)
    R = axis_angle_to_matrix(pose[..., :3])
    return (P - pose[..., None, 3:]) @ R  # R^T applied to row vectors


def rigidity_weights(deltas: Tensor, floor: float = 0.05) -> Tensor:
    r"""Per-landmark weights for head pose: high where the rig's shapes barely move a point.

    ``w_k = 1 / (1 + (m_k / median(m))^2)`` (then ``max(w_k, floor)``), with ``m_k`` the root
    mean square displacement of point ``k`` over all shapes. Points that expressions move a lot
    (lips, brows, eyelids, jaw) count less in the pose fit, so the pose does not absorb
    expression (docs/method.md, "What is hard": brow motion trades against head pitch).
    Derived from the rig itself, so it works for any rig and landmark scheme.

    Args:
        deltas: ``(N, K, 3)`` blendshape deltas at the landmark vertices.
        floor: the smallest weight (every point keeps some say).

    Returns:
        ``(K,)`` weights in ``(0, 1]``.
    """
    m = deltas.pow(2).sum(-1).mean(0).sqrt()
    med = m.median().clamp_min(1e-12)
    return (1.0 / (1.0 + (m / med) ** 2)).clamp_min(floor)


def estimate_neutral(
    sketches: Tensor,
    activation: Tensor,
    valid: Tensor | None = None,
    quantile: float = 0.25,
) -> Tensor:
    r"""The person's own neutral landmarks: a robust average of the least expressive frames.

    The frames whose fitted expression (``activation``, e.g. the sum of the weights fitted
    against the rig's neutral) lies in the lowest ``quantile`` are taken, and their lifted
    landmarks averaged with a per-coordinate median. What all frames share (the person's
    identity: a wider mouth, higher brows, a detector's static bias) ends up in the neutral and
    is not read as expression; what changes is. It assumes the face is at rest in at least a
    few frames of the sequence (otherwise give a frame with ``neutral_frame``).

    Args:
        sketches: ``(T, K, 3)`` lifted landmarks in the rig frame.
        activation: ``(T,)`` how expressive each frame looks (lower = more neutral).
        valid: ``(T,)`` bool, frames with a face (default all).
        quantile: fraction of the valid frames used (at least one frame).

    Returns:
        ``(K, 3)`` neutral landmark positions, rig units.

    Raises:
        ValueError: no valid frame.
    """
    if valid is None:
        valid = torch.ones(sketches.shape[0], dtype=torch.bool, device=sketches.device)
    idx = valid.nonzero().flatten()
    if idx.numel() == 0:
        raise ValueError("no frame with a face to estimate the neutral from")
    k = max(1, int(round(quantile * idx.numel())))
    order = torch.argsort(activation[idx], stable=True)[:k]
    return sketches[idx[order]].median(0).values


class Lifter:
    r"""Head pose and lifting for one rig, one landmark correspondence and one camera.

    Args:
        rig: a :class:`~torchface.core.rig.BlendshapeRig`.
        vertex_ids: ``(K,)`` rig vertices of the landmarks used.
        camera: ``(3, 3)`` intrinsics.
        pose_iterations: LM iterations per pose solve.

    Attributes:
        neutral: ``(K, 3)`` the person's neutral landmarks (rig frame, rig units); the rig's
            own neutral landmarks until :meth:`set_neutral` is called.
        rig_neutral: ``(K, 3)`` the rig's neutral at the landmarks.
        deltas: ``(N, K, 3)`` the rig's deltas at the landmarks.
        rigidity: ``(K,)`` pose weights (:func:`rigidity_weights`).
    """

    def __init__(self, rig, vertex_ids, camera: Tensor, *, pose_iterations: int = 4) -> None:
        ids = torch.as_tensor(vertex_ids, dtype=torch.long, device=rig.device)
        self.vertex_ids = ids
        self.rig_neutral = rig.neutral[ids]
        self.deltas = rig.deltas[:, ids]
        self.neutral = self.rig_neutral.clone()
        self.camera = camera.to(self.rig_neutral)
        self.rigidity = rigidity_weights(self.deltas)
        self.pose_iterations = pose_iterations

    def set_neutral(self, neutral: Tensor) -> None:
        """Use ``(K, 3)`` as the person's neutral from now on."""
        if neutral.shape != self.rig_neutral.shape:
            raise ValueError(f"neutral must be {tuple(self.rig_neutral.shape)}, "
                             f"got {tuple(neutral.shape)}")
        self.neutral = neutral.to(self.rig_neutral)

    def shape(self, weights: Tensor | None) -> Tensor:
        """The person's landmarks with expression ``weights (B, N)``: ``(B, K, 3)``."""
        if weights is None:
            return self.neutral[None]
        return self.neutral + torch.einsum("bn,nkc->bkc", weights.to(self.deltas), self.deltas)

    def pose(self, image_points: Tensor, weights: Tensor | None = None,
             init: Tensor | None = None) -> Tensor:
        """``(B, K, 2)`` pixels -> ``(B, 6)`` poses of the person's face with ``weights``.

        Started from ``init`` (the pose of the previous alternation) the pose is already
        close, and a third of the Levenberg-Marquardt iterations suffice.
        """
        X = self.shape(weights).expand(image_points.shape[0], -1, -1)
        iters = self.pose_iterations if init is None else max(2, self.pose_iterations // 2)
        return solve_pose(X, image_points, self.camera, weights=self.rigidity, init=init,
                          iterations=iters)

    def sketch(self, image_points: Tensor, pose: Tensor, weights: Tensor | None = None,
               z: Tensor | None = None) -> Tensor:
        r"""The rig-space sketch of the landmark vertices, ``(B, K, 3)``.

        The landmarks are lifted (:func:`back_project`, depth from the person's face with
        ``weights``), their deviation from the person's neutral is measured and added to the
        rig's neutral: ``sketch = S0_rig + (lifted - neutral_person)``. Mapping the deviation
        by plain addition assumes the person's and the rig's faces have similar size; the pose
        solve already scales the person to the rig (the depth absorbs the scale), so this holds
        to first order.
        """
        X = self.shape(weights).expand(image_points.shape[0], -1, -1)
        lifted = back_project(image_points, pose, self.camera, X, z)
        return self.rig_neutral + (lifted - self.neutral)

    def lift(self, image_points: Tensor, pose: Tensor, weights: Tensor | None = None,
             z: Tensor | None = None) -> Tensor:
        """The lifted landmarks themselves (rig frame, person's face), ``(B, K, 3)``."""
        X = self.shape(weights).expand(image_points.shape[0], -1, -1)
        return back_project(image_points, pose, self.camera, X, z)
