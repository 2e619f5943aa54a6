r"""Head pose and blendshape weights for batches of frames of one sequence.

Two fits of the same model, the person's landmarks ``X(w) = N_p + D w`` (``N_p`` the person's
neutral at the landmark vertices, ``D`` the rig's deltas there) seen through a pinhole camera:

* ``fit="joint"`` (default): the reprojection error is minimised over head pose and weights
  together by Gauss-Newton: each iteration linearises the image residual (scaled by each
  point's depth, so it is in rig units and ``lambda`` keeps its meaning) in the pose and the
  weights, eliminates the pose step (the Schur complement of its 6 x 6 normal equations),
  solves the **exact box-QP of eq (9)** on what remains, and takes the pose step that goes
  with those weights. One objective for both, every point counted alike; it stops when no
  frame's weights move by more than ``tol`` (or after ``max_iter``). All frames of a batch at
  once, each warm-started from ``init`` where given.
* ``fit="blocks"``: the same residual, minimised block by block: a rigidity-weighted
  Levenberg-Marquardt step of the pose on the current face, then the weights' box-QP with
  the pose held (the previous default; slower, and its rigidity weights give the pose its
  own objective, so brows and pitch settle elsewhere).
* ``fit="alternate"``: the earlier fixed alternation: pose on the current face, lift the
  landmarks to 3D at the face's depth (:class:`~torchface.video.lift.Lifter`), eq (9) on that
  3D sketch, ``iterations`` times.

Against the L1 penalty's shrinkage, ``refit=True`` (default) chooses each frame's support
with a penalty three times ``lambda`` (fewer false activations) and re-solves the weights on
that support without the penalty (no shrinkage); ``refit=False`` is the paper's plain eq (9).

The person's neutral is refined by triangulation (:meth:`SequenceSolver.triangulate_neutral`)
after the robust estimate, so each landmark's depth is the one that explains how it moves as
the head turns, not the network's reported ``z``. With ``neutral_model="identity"`` each
estimate of it is kept within the span of the rig's identity modes
(:meth:`SequenceSolver.identity_neutral`).

Points whose image position is NaN are missing: they take no part in that frame's pose or fit.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from torchface.video.lift import (
    Lifter,
    axis_angle_to_matrix,
    camera_matrix,
    estimate_neutral,
    matrix_to_axis_angle,
    project,
    solve_pose,
)
from torchface.video.schemes import SCHEMES

__all__ = ["SequenceSolver", "correspondence"]

FITS = ("joint", "blocks", "alternate")
BASES = ("rig", "detector", "gain")
NEUTRAL_MODELS = ("free", "identity")


def correspondence(rig, scheme: str):
    """``(point_ids, vertex_ids)`` LongTensors of a scheme on a rig
    (:func:`torchface.video.scheme_vertices`)."""
    from torchface.video.schemes import scheme_vertices

    if scheme not in SCHEMES:
        raise ValueError(f"unknown landmark scheme {scheme!r}; expected one of {sorted(SCHEMES)}")
    pts, verts = scheme_vertices(rig, scheme)
    return (torch.as_tensor(np.asarray(pts.cpu()), dtype=torch.long),
            torch.as_tensor(np.asarray(verts.cpu()), dtype=torch.long))


class SequenceSolver:
    r"""Pose and eq (9) for batches of frames of one sequence (see the module docstring).

    Args:
        rig: the :class:`~torchface.core.rig.BlendshapeRig`.
        scheme: ``"ibug68"``, ``"mediapipe468"`` or ``"mediapipe478"``.
        image_size: ``(W, H)``.
        focal: focal length in pixels (default ``max(W, H)``), or ``camera``.
        camera: ``(3, 3)`` intrinsics (overrides ``focal``).
        lam, gamma, lower, upper, solver: eq (9) (:func:`~torchface.core.fit.fit_weights`).
        iterations: pose/expression alternations per frame (``fit="alternate"``).
        fit: ``"joint"``, ``"blocks"`` or ``"alternate"``.
        refit: choose the support at ``3 lam``, re-fit the weights on it without the penalty
            (``False``: plain eq 9).
        triangulate: rounds of :meth:`triangulate_neutral` after the neutral's estimate
            (joint fit; 0: off).
        max_iter, tol: the joint fit's iteration cap and weight-change tolerance.
        basis: ``"rig"`` (the rig's deltas at the landmarks) or ``"detector"`` (the same
            shapes as the landmark network reports them,
            :func:`~torchface.video.detector_basis.detector_deltas`; MediaPipe schemes only)
            or ``"gain"`` (the rig's deltas, each shape scaled by how far the network reports
            it moving, :func:`~torchface.video.detector_basis.shape_gains`).
        neutral_model: how the person's neutral may differ from the rig's: ``"free"`` (every
            landmark on its own) or ``"identity"`` (only within the span of the rig's
            identity modes, ``rig.identity_modes``, ridge-regularised: see
            :meth:`identity_neutral`).
        identity_ridge: the ridge of ``neutral_model="identity"``, relative to the modes'
            mean squared size at the landmarks.

    Raises:
        ValueError: an unknown scheme, fit or neutral model, a rig without the scheme's
            landmarks, ``neutral_model="identity"`` on a rig without identity modes.
    """

    def __init__(self, rig, scheme: str, image_size, *, focal=None, camera=None, lam=None,
                 gamma=0.0, lower=0.0, upper=1.0, solver="exact", iterations: int = 3,
                 fit: str = "joint", refit: bool = True, max_iter: int = 12,
                 tol: float = 2e-3, basis: str = "gain", models_dir=None,
                 triangulate: int = 2, neutral_model: str = "free",
                 identity_ridge: float = 0.1, identity_offset: bool = True,
                 identity_residual: float = 0.0) -> None:
        from torchface.core.fit import default_lambda

        if fit not in FITS:
            raise ValueError(f"unknown fit {fit!r}; expected one of {FITS}")
        if basis not in BASES:
            raise ValueError(f"unknown basis {basis!r}; expected one of {BASES}")
        if neutral_model not in NEUTRAL_MODELS:
            raise ValueError(f"unknown neutral model {neutral_model!r}; expected one of "
                             f"{NEUTRAL_MODELS}")
        if neutral_model == "identity" and getattr(rig, "identity_modes", None) is None:
            raise ValueError("neutral_model='identity' needs a rig with identity modes "
                             "(rig.identity_modes; e.g. ict_face.npz's)")
        self.rig = rig
        self.scheme = scheme
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.point_ids, self.vertex_ids = correspondence(rig, scheme)
        if self.point_ids.numel() < 6:
            raise ValueError(f"only {self.point_ids.numel()} {scheme} landmarks have a rig "
                             "vertex; at least 6 are needed")
        if camera is not None:
            self.camera = torch.as_tensor(np.asarray(camera), dtype=rig.dtype).reshape(3, 3)
        else:
            self.camera = camera_matrix(self.image_size, focal, dtype=rig.dtype)
        self.lifter = Lifter(rig, self.vertex_ids.to(rig.device), self.camera)
        self.neutral_model = neutral_model
        self.identity_ridge = float(identity_ridge)
        self.identity_residual = float(identity_residual)
        self.identity_coefficients = None
        if neutral_model == "identity":
            self._modes = rig.identity_modes[:, self.vertex_ids.to(rig.device)].to(rig.dtype)
            # the modes start from where the network reports the rig's own neutral
            self._id_base = self.lifter.rig_neutral.clone()
            if scheme.startswith("mediapipe") and identity_offset:
                from torchface.video.detector_basis import detector_neutral_offset

                try:
                    self._id_base = self._id_base + detector_neutral_offset(
                        rig, scheme, self.point_ids, self.vertex_ids,
                        models_dir=models_dir).to(self._id_base)
                except (FileNotFoundError, ValueError, RuntimeError) as exc:
                    import warnings

                    warnings.warn(f"the network's offset on the rig is unavailable ({exc}); "
                                  "the identity modes start from the rig's neutral",
                                  stacklevel=2)
        K = self.point_ids.numel()
        self.lam = default_lambda(K) if lam is None else float(lam)
        self.gamma = float(gamma)
        self.lower, self.upper = lower, upper
        self.solver = solver
        self.iterations = max(1, int(iterations))
        self.fit_mode = fit
        self.refit = bool(refit)
        # refit: support = weights over refit_min at refit_select x lambda, then refitted at
        # refit_scale x lambda (tried on the known-truth clips: 1e-3 / 1 / 0.1 loses to the
        # plain fit, 0.1 / 3 / 0 wins; docs/tracking.md)
        self.refit_min, self.refit_select, self.refit_scale = 0.1, 3.0, 0.0
        # the lifted neutral's depth is the network's z for MediaPipe schemes (refined by
        # triangulation), the rig's own for 2D schemes (kept: triangulating it costs MAE on
        # the tests' 2D track, 0.034 -> 0.052)
        self.triangulate = int(triangulate) if scheme.startswith("mediapipe") else 0
        self.joint_step = fit == "joint"
        self.max_iter = int(max_iter)
        self.tol = float(tol)
        self.uses_z = scheme.startswith("mediapipe")
        D = self.lifter.deltas
        self._s2 = float(D.double().pow(2).sum() / (K * D.shape[0]))
        self.basis = basis if scheme.startswith("mediapipe") else "rig"
        if self.basis != "rig":
            from torchface.video.detector_basis import detector_deltas, shape_gains

            try:
                Dd = detector_deltas(rig, scheme, self.point_ids, self.vertex_ids,
                                     models_dir=models_dir).to(D)
            except (FileNotFoundError, ValueError, RuntimeError) as exc:
                import warnings

                warnings.warn(f"basis {basis!r} unavailable ({exc}); using the rig's deltas",
                              stacklevel=3)
                Dd, self.basis = D, "rig"
            self.lifter.deltas = Dd if self.basis == "detector" else (
                D * shape_gains(D, Dd)[:, None, None])
        width = float(rig.neutral[:, 0].max() - rig.neutral[:, 0].min())
        # a frontal face filling 40 % of the frame: the pose shown before any face was seen
        self.rest_pose = torch.tensor(
            [0, 0, 0, 0, 0, -float(self.camera[0, 0]) * width / (0.4 * self.image_size[0])],
            dtype=rig.dtype)

    def set_camera(self, camera: Tensor) -> None:
        """Use ``(3, 3)`` intrinsics from now on."""
        self.camera = torch.as_tensor(camera, dtype=self.rig.dtype).reshape(3, 3)
        self.lifter.camera = self.camera.to(self.lifter.rig_neutral)

    # ---------------------------------------------------------------------------- pieces
    def split(self, points: Tensor):
        """``(B, P, D)`` scheme points -> ``uv (B, K, 2)``, ``z (B, K) | None``,
        ``mask (B, K)`` bool (finite points), with NaN points zeroed."""
        pts = points[:, self.point_ids].to(self.rig.dtype)
        mask = torch.isfinite(pts[..., :2]).all(-1)
        pts = torch.nan_to_num(pts)
        uv = pts[..., :2]
        z = pts[..., 2] if (self.uses_z and pts.shape[-1] > 2) else None
        return uv, z, mask

    def _fit3d(self, sketch: Tensor, init=None, lam=None, upper=None) -> Tensor:
        from torchface.core.fit import fit_weights

        # LBFGS needs autograd even where the caller runs under no_grad
        with torch.enable_grad() if self.solver == "lbfgs" else torch.no_grad():
            w = fit_weights(self.rig, sketch.detach(), lam=self.lam if lam is None else lam,
                            gamma=self.gamma, lower=self.lower,
                            upper=self.upper if upper is None else upper,
                            vertex_ids=self.vertex_ids, solver=self.solver, init=init)
        return w.detach()

    def _pose(self, uv, mask, weights=None, init=None, iterations=None):
        L = self.lifter
        X = L.shape(weights).expand(uv.shape[0], -1, -1)
        w = L.rigidity[None] * mask.to(uv.dtype)
        if iterations is None:
            iterations = L.pose_iterations if init is None else 2
        return solve_pose(X, uv, self.camera, weights=w, init=init, iterations=iterations)

    def _deltas_t(self, like: Tensor) -> Tensor:
        """The basis as ``(K, 3, N)`` (cached per basis tensor)."""
        D = self.lifter.deltas
        if getattr(self, "_dt_src", None) is not D or self._dt.dtype != like.dtype:
            self._dt_src, self._dt = D, D.permute(1, 2, 0).contiguous().to(like)
        return self._dt

    def _weight_qp(self, uv, mask, pose, w0, lam, upper, joint=False):
        """The box-QP of the weights on the image residual linearised at ``(pose, w0)``.

        ``joint=True``: one Gauss-Newton step of pose and weights together: the residual is
        linearised in the pose as well, the pose step eliminated (its normal equations solved
        for any weights: the Schur complement), the box-QP solved on what remains, and the
        pose step recovered from the weights; returns ``(weights, pose)``."""
        from torchface.core.solvers import solve_box_qp

        L = self.lifter
        cam = self.camera.to(uv)
        f = cam[0, 0]
        x = (uv[..., 0] - cam[0, 2]) / f
        y = -(uv[..., 1] - cam[1, 2]) / f
        R = axis_angle_to_matrix(pose[:, :3])
        X = L.shape(w0)
        P = X @ R.transpose(-1, -2) + pose[:, None, 3:]
        d = (-P[..., 2]).clamp_min(1e-9)
        px, py = P[..., 0] / d, P[..., 1] / d
        m = mask.to(uv.dtype)
        # d proj / d P, times the depth (the residual in rig units at the point's depth), as
        # a row per point applied to that point's deltas: J_x = (R_0 + px R_2) D_k, ...
        Dt = self._deltas_t(uv)  # (K, 3, N)
        cx = (R[:, None, 0] + px[..., None] * R[:, None, 2]) * m[..., None]
        cy = (R[:, None, 1] + py[..., None] * R[:, None, 2]) * m[..., None]
        Jx = torch.einsum("bkj,kjn->bkn", cx, Dt)
        Jy = torch.einsum("bkj,kjn->bkn", cy, Dt)
        ex, ey = (px - x) * d * m, (py - y) * d * m
        H = Jx.transpose(-1, -2) @ Jx + Jy.transpose(-1, -2) @ Jy  # (B, N, N)
        g = (Jx.transpose(-1, -2) @ ex[..., None] + Jy.transpose(-1, -2) @ ey[..., None])
        if joint:
            # d(residual)/d(rotation update, translation), residual in rig units
            a = P - pose[:, None, 3:]
            ax, ay, az = a.unbind(-1)
            one, zero = torch.ones_like(px), torch.zeros_like(px)
            Jpx = torch.stack([px * ay, az - px * ax, -ay, one, zero, px], -1) * m[..., None]
            Jpy = torch.stack([py * ay - az, -py * ax, ax, zero, one, py], -1) * m[..., None]
            Hpp = Jpx.transpose(-1, -2) @ Jpx + Jpy.transpose(-1, -2) @ Jpy
            Hpp = Hpp + 1e-6 * torch.diag_embed(Hpp.diagonal(dim1=-2, dim2=-1).clamp_min(1e-12))
            C = Jpx.transpose(-1, -2) @ Jx + Jpy.transpose(-1, -2) @ Jy  # (B, 6, N)
            gp = Jpx.transpose(-1, -2) @ ex[..., None] + Jpy.transpose(-1, -2) @ ey[..., None]
            Gp = torch.linalg.solve(Hpp, torch.cat([C, gp], -1))  # (B, 6, N + 1)
            # the Schur complement: the weights' problem with the pose step optimal for them
            H = H - C.transpose(-1, -2) @ Gp[..., :-1]
            g = g - C.transpose(-1, -2) @ Gp[..., -1:]
        n = mask.sum(-1).clamp_min(1).to(uv.dtype)[:, None, None]
        # 1.5: two of three coordinates are seen; keeps lambda on the scale of a 3D sketch
        scale = 1.5 / (n * self._s2)
        Q = 2 * scale * H
        q = 2 * scale[..., 0] * (g[..., 0] - (H @ w0[..., None])[..., 0]) + lam
        if self.gamma:
            Q = Q + 2 * lam * self.gamma * torch.eye(Q.shape[-1], dtype=Q.dtype,
                                                     device=Q.device)
        w = solve_box_qp(Q, q, self.lower, upper, init=w0)
        if not joint:
            return w
        step = -(Gp[..., -1] + (Gp[..., :-1] @ (w - w0)[..., None]).squeeze(-1))
        R_new = axis_angle_to_matrix(step[:, :3]) @ R
        return w, torch.cat([matrix_to_axis_angle(R_new), pose[:, 3:] + step[:, 3:]], -1)

    def _solve_joint(self, uv, mask, init=None):
        B = uv.shape[0]
        N = self.rig.num_shapes
        dtype = uv.dtype
        if init is None:
            pose = self._pose(uv, mask)
            w = torch.zeros(B, N, dtype=dtype)
        else:
            pose, w = init
            pose = self._pose(uv, mask, w, init=pose)
        upper = self.upper
        # with the refit, the penalty only chooses the support: a stronger one
        lam = self.lam * (self.refit_select if self.refit else 1.0)
        for it in range(self.max_iter):
            if self.joint_step:
                w_new, pose = self._weight_qp(uv, mask, pose, w, lam, upper, joint=True)
            else:
                w_new = self._weight_qp(uv, mask, pose, w, lam, upper)
                pose = self._pose(uv, mask, w_new, init=pose, iterations=2)
            delta = float((w_new - w).abs().max()) if B else 0.0
            w = w_new
            if it and delta < self.tol:
                break
        if self.refit:
            # the penalty picked the support; its shrinkage of the weights is undone
            hi = self.upper if self.upper is not None else float("inf")
            support = torch.where(w > self.refit_min, torch.full_like(w, hi), torch.zeros_like(w))
            w = torch.minimum(w, support)
            for _ in range(2):
                if self.joint_step:
                    w, pose = self._weight_qp(uv, mask, pose, w, self.refit_scale * self.lam,
                                              support, joint=True)
                else:
                    w = self._weight_qp(uv, mask, pose, w, self.refit_scale * self.lam,
                                        support)
                    pose = self._pose(uv, mask, w, init=pose, iterations=2)
        return pose, w

    def _solve_alternate(self, uv, z, mask):
        L = self.lifter
        pose = self._pose(uv, mask)
        w = None
        for it in range(self.iterations):
            if it:
                pose = self._pose(uv, mask, w, init=pose)
            sketch = L.sketch(uv, pose, w, z)
            # a missing point sits on the current face: it pulls no weight anywhere
            if not bool(mask.all()):
                sketch = torch.where(mask[..., None], sketch,
                                     L.rig_neutral + L.shape(w) - L.neutral)
            w = self._fit3d(sketch, init=w)
        return pose, w

    # ---------------------------------------------------------------------------- public
    def solve(self, points: Tensor, init=None) -> dict:
        """Per-frame pose and weights of ``points (B, P, D)`` (frames with a face only).

        Args:
            points: scheme landmarks, pixels (NaN: a missing point).
            init: ``(pose (B, 6), weights (B, N))`` to start the joint fit from (e.g. the
                previous frame's, repeated), or ``None``.

        Returns:
            dict of ``pose (B, 6)``, ``weights (B, N)``, ``rms (B,)`` (eq 10 between the
            fitted landmark vertices and the landmarks lifted at the fitted pose, rig units)
            and ``residual (B,)`` (mean reprojection error of the points seen, pixels).
        """
        uv, z, mask = self.split(points)
        L = self.lifter
        with torch.no_grad():
            if self.fit_mode in ("joint", "blocks"):
                pose, w = self._solve_joint(uv, mask, init)
            else:
                pose, w = self._solve_alternate(uv, z, mask)
            sketch = L.sketch(uv, pose, w, z)
            fitted = L.rig_neutral + torch.einsum("bn,nkc->bkc", w.to(L.deltas), L.deltas)
            m = mask.to(uv.dtype)
            n = m.sum(-1).clamp_min(1)
            rms = (((fitted - sketch).pow(2).sum(-1) * m).sum(-1) / n).sqrt()
            proj = project(L.shape(w), pose, self.camera)
            residual = ((proj - uv).norm(dim=-1) * m).sum(-1) / n
        return {"pose": pose, "weights": w, "rms": rms, "residual": residual}

    def neutral_from(self, points: Tensor, rounds: int = 2, quantile: float = 0.25):
        """Estimate the person's neutral from frames ``points (T, P, D)`` (all with a face).

        Each round fits pose and weights, lifts the landmarks to 3D at the fitted face's
        depth, and sets the neutral to the per-coordinate median over the least expressive
        ``quantile`` of the frames. The first round fits against the rig's neutral, so what
        the person's face and the detector's static bias differ by is kept in the neutral (not
        read as expression); later rounds fit against that neutral and take what expression
        is still fitted *out* of the lifted landmarks (``lifted - D w``), so frames that are
        not quite at rest do not pull the neutral towards a grimace.

        Returns:
            ``(neutral (K, 3), frames (k,) indices used, activation float)``: the mean sum of
            the weights of the least expressive frames fitted against the rig's own neutral
            (first round); large when no frame of the clip looks neutral.
        """
        L = self.lifter
        uv, z, mask = self.split(points)
        L.set_neutral(L.rig_neutral)
        used, act = None, None
        for r in range(max(1, rounds)):
            sol = self.solve(points)
            lifted = L.lift(uv, sol["pose"], sol["weights"], z)
            if r:
                # against a neutral of the clip's own: what is still fitted is expression
                expr = torch.einsum("bn,nkc->bkc", sol["weights"].to(L.deltas), L.deltas)
                lifted = lifted - expr
            bare = torch.where(mask[..., None], lifted, torch.full_like(lifted, np.nan))
            activation = sol["weights"].sum(-1)
            k = max(1, int(round(quantile * bare.shape[0])))
            used = torch.argsort(activation, stable=True)[:k]
            act = float(activation[used].mean()) if act is None else act
            est = bare[used].nanmedian(0).values
            self._set_estimate(torch.where(torch.isfinite(est), est, L.neutral))
        return L.neutral, used, act

    def rigid_residual(self, points: Tensor, rounds: int = 2) -> float:
        """How well one rigid face explains frames ``points (T, P, D)``: the rigidity-weighted
        mean reprojection error (pixels) of the neutral lifted from the frames themselves
        (median over frames), posed per frame. Only the right camera lets one shape fit a
        head seen turning and nearing; expression weights are left out, so they cannot
        absorb the perspective. The solver's neutral is left at that estimate."""
        L = self.lifter
        uv, z, mask = self.split(points)
        L.set_neutral(L.rig_neutral)
        pose = self._pose(uv, mask)
        for _ in range(max(1, rounds)):
            lifted = L.lift(uv, pose, None, z)
            lifted = torch.where(mask[..., None], lifted, torch.full_like(lifted, np.nan))
            est = lifted.nanmedian(0).values
            L.set_neutral(torch.where(torch.isfinite(est), est, L.rig_neutral))
            pose = self._pose(uv, mask, init=pose, iterations=4)
        proj = project(L.shape(None), pose, self.camera)
        w = L.rigidity[None] * mask.to(uv.dtype)
        return float(((proj - uv).norm(dim=-1) * w).sum() / w.sum().clamp_min(1e-12))

    def calibrate(self, points: Tensor, valid: Tensor, neutral_frame: int | None = None,
                  first_index: int = 0, *, neutral_frames=None) -> Tensor:
        """Estimate the person's neutral landmarks and use them from now on.

        Args:
            points: ``(T, P, D)`` landmarks of the calibration frames.
            valid: ``(T,)`` bool.
            neutral_frame: absolute index of one neutral frame, or ``None``.
            first_index: absolute index of ``points[0]``.
            neutral_frames: ``(a, b)`` absolute frame range ``a <= i < b`` showing the neutral
                face (its robust estimate, :meth:`neutral_from`, over those frames only).

        Returns:
            ``(K, 3)`` the neutral (rig frame, rig units).

        Raises:
            ValueError: no face in the calibration frames, or none in ``neutral_frame(s)``.
        """
        L = self.lifter
        self.neutral_activation = float("nan")
        self.neutral_frames = None
        if neutral_frame is not None:
            k = int(neutral_frame) - first_index
            if not (0 <= k < points.shape[0]) or not bool(valid[k]):
                raise ValueError(f"neutral frame {neutral_frame} has no face")
            uv, z, mask = self.split(points[k:k + 1])
            L.set_neutral(L.rig_neutral)
            pose = self._pose(uv, mask)
            lifted = L.lift(uv, pose, None, z)[0]
            self._set_estimate(torch.where(mask[0, :, None], lifted, L.rig_neutral),
                               mask[0])
            return L.neutral
        sel = valid.clone()
        if neutral_frames is not None:
            a, b = (int(v) - first_index for v in neutral_frames)
            rng = torch.zeros_like(sel)
            rng[max(a, 0):max(b, 0)] = True
            sel &= rng
            if not bool(sel.any()):
                raise ValueError(f"no face in the neutral frames {neutral_frames[0]}:"
                                 f"{neutral_frames[1]}")
        idx = sel.nonzero().flatten()
        if idx.numel() == 0:
            raise ValueError("no face found in the calibration frames")
        if self.fit_mode == "alternate":
            uv, z, _ = self.split(points[idx])
            L.set_neutral(L.rig_neutral)
            for _ in range(2):
                sol = self.solve(points[idx])
                lifted = L.lift(uv, sol["pose"], sol["weights"], z)
                self._set_estimate(estimate_neutral(lifted, sol["weights"].sum(-1)))
            return L.neutral
        quantile = 0.5 if neutral_frames is not None else 0.25
        _, used, act = self.neutral_from(points[idx], quantile=quantile)
        self.neutral_frames = idx[used] + first_index
        self.neutral_activation = act
        if self.triangulate and idx.numel() >= 8:  # depth needs a few views of the head
            self.triangulate_neutral(points[idx], rounds=self.triangulate)
        return L.neutral

    def _set_estimate(self, est: Tensor, seen: Tensor | None = None) -> None:
        """Use the frames' neutral estimate ``est (K, 3)``, within the identity modes' span
        for ``neutral_model="identity"``."""
        if self.neutral_model == "identity":
            est = self.identity_neutral(est, seen)
        self.lifter.set_neutral(est)

    def identity_neutral(self, estimate: Tensor, seen: Tensor | None = None) -> Tensor:
        r"""The neutral within the span of the rig's identity modes nearest ``estimate``.

        ``N = N_rig + sum_c a_c M_c + t`` at the landmark vertices (``M`` the rig's identity
        modes, ``t`` a free translation: the pose fixes the face's place only up to what the
        estimate took along), with ``a, t = argmin sum_k ||N_k - estimate_k||^2 + mu ||a||^2``
        over the points ``seen`` (default all), ``mu = identity_ridge`` times the modes'
        mean squared size summed over those points (the prior ``a ~ N(0, 1)`` of a PCA model
        with a residual of about ``sqrt(identity_ridge)`` of a mode's size per coordinate).
        What the estimate holds outside the modes' span (a held smile, a detector's offset)
        is left out, so a clip without a rest does not read its expression as the person.
        Sets :attr:`identity_coefficients`; returns ``(K, 3)``.
        """
        L = self.lifter
        M = self._modes.to(estimate)  # (C, K, 3)
        C, K = M.shape[0], M.shape[1]
        m = (torch.ones(K, dtype=torch.bool) if seen is None else seen.bool().cpu())
        m = m & torch.isfinite(estimate).all(-1).cpu()
        base = self._id_base.to(estimate)
        r = (estimate - base)[m].reshape(-1)  # (3k,)
        A = M[:, m].reshape(C, -1).T  # (3k, C)
        # nuisance columns, unpenalised: what the pose and the camera absorb anyway
        # (translation, a small rotation, a scale, a depth scale: the lifted depth scales
        # with the focal length assumed)
        b0 = base[m] - base[m].mean(0)
        k = int(m.sum())
        eye = torch.eye(3, dtype=A.dtype)
        cols = [eye.repeat(k, 1)]  # translation
        for j in range(3):  # rotation: omega_j x b0
            cols.append(torch.linalg.cross(eye[j].expand_as(b0), b0).reshape(-1, 1))
        cols.append(b0.reshape(-1, 1))  # scale
        cols.append((b0 * eye[2]).reshape(-1, 1))  # depth scale
        G = torch.cat(cols, 1)
        A = torch.cat([A, G], 1)
        H = A.T @ A
        mu = self.identity_ridge * float(M[:, m].pow(2).sum() / C)
        H = H + torch.diag(torch.cat([torch.full((C,), mu, dtype=A.dtype),
                                      torch.full((G.shape[1],), 1e-9 * mu, dtype=A.dtype)]))
        x = torch.linalg.solve(H, A.T @ r)
        self.identity_coefficients = x[:C]
        fitted = torch.einsum("c,ckd->kd", x[:C], M)
        out = base + fitted
        # the nuisance part at every point (also those not seen)
        ball = base - base[m].mean(0)
        g = x[C:]
        nuis = g[:3] + torch.linalg.cross(g[3:6].expand_as(ball), ball) + g[6] * ball \
            + g[7] * ball * eye[2]
        out = out + nuis
        if self.identity_residual:
            # what the modes leave of the estimate, partly kept (a texture's own offsets from
            # the mesh, painted brows, are no identity the modes know)
            out = torch.where(m[:, None], out + self.identity_residual * (estimate - out), out)
        return out.to(L.rig_neutral)

    def triangulate_neutral(self, points: Tensor, rounds: int = 2, fraction: float = 0.5,
                            ridge: float = 1e-3) -> Tensor:
        r"""Refine the person's neutral by triangulation over frames ``points (T, P, D)``.

        The lifted neutral takes each point's depth from the network's ``z`` (or the rig);
        a point whose reported depth is off (an eye contour drawn on the eyeball rather than
        the lid) then moves in the image as the head turns in a way no pose explains, and
        the weights absorb it (``eyeLookIn`` following yaw). Here each round fits pose and
        weights, takes the least expressive ``fraction`` of the frames, and solves for each
        landmark's rig-frame position ``N_k`` that best reprojects, with the fitted pose and
        expression held (``proj(R (N_k + D_k w) + t) = x``, linear in ``N_k`` once
        multiplied out by the depth; each frame's rows divided by its depth so the error is
        the reprojection error; a small ``ridge`` towards the current neutral keeps points
        seen from one direction only in place). Sets and returns the ``(K, 3)`` neutral.
        """
        L = self.lifter
        uv, _, mask = self.split(points)
        cam = self.camera.to(uv)
        f = cam[0, 0]
        x = (uv[..., 0] - cam[0, 2]) / f
        y = -(uv[..., 1] - cam[1, 2]) / f
        for _ in range(max(1, int(rounds))):
            sol = self.solve(points)
            w, pose = sol["weights"], sol["pose"]
            k = max(min(8, w.shape[0]), int(round(fraction * w.shape[0])))
            sel = torch.argsort(w.sum(-1), stable=True)[:k]
            w, pose, xs, ys, m = w[sel], pose[sel], x[sel], y[sel], mask[sel].to(uv.dtype)
            R = axis_angle_to_matrix(pose[:, :3])
            expr = torch.einsum("tn,nkc->tkc", w.to(L.deltas), L.deltas)
            c = torch.einsum("tij,tkj->tki", R, expr) + pose[:, None, 3:]
            P = torch.einsum("tij,kj->tki", R, L.neutral) + c
            m = m / (-P[..., 2]).clamp_min(1e-9).pow(2)
            a1 = R[:, None, 0] + xs[..., None] * R[:, None, 2]
            a2 = R[:, None, 1] + ys[..., None] * R[:, None, 2]
            r1 = -(c[..., 0] + xs * c[..., 2])
            r2 = -(c[..., 1] + ys * c[..., 2])
            A = (torch.einsum("tk,tki,tkj->kij", m, a1, a1)
                 + torch.einsum("tk,tki,tkj->kij", m, a2, a2))
            b = torch.einsum("tk,tki,tk->ki", m, a1, r1) + torch.einsum("tk,tki,tk->ki", m, a2, r2)
            mu = ridge * A.diagonal(dim1=-2, dim2=-1).mean(-1).clamp_min(1e-12)
            A = A + mu[:, None, None] * torch.eye(3, dtype=A.dtype)
            N = torch.linalg.solve(A, (b + mu[:, None] * L.neutral)[..., None])[..., 0]
            self._set_estimate(torch.where(torch.isfinite(N), N, L.neutral))
        return L.neutral

    def project_fitted(self, pose: Tensor, weights: Tensor) -> Tensor:
        """``(B, K, 2)`` pixels of the fitted face's landmark vertices."""
        return project(self.lifter.shape(weights), pose, self.camera)
