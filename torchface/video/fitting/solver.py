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
  landmarks to 3D at the face's depth (:class:`~torchface.video.fitting.lift.Lifter`), eq (9) on
  that 3D sketch, ``iterations`` times.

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

from torchface.video.fitting.lift import (
    Lifter,
    axis_angle_to_matrix,
    camera_matrix,
    matrix_to_axis_angle,
    project,
    solve_pose,
)
from torchface.video.fitting.neutral import NeutralEstimation
from torchface.video.landmarks.schemes import SCHEMES

__all__ = ["SequenceSolver", "correspondence"]

FITS = ("joint", "blocks", "alternate")
BASES = ("rig", "detector", "gain")
NEUTRAL_MODELS = ("free", "identity")
HESSIANS = ("gram", "exact")


def correspondence(rig, scheme: str):
    """``(point_ids, vertex_ids)`` LongTensors of a scheme on a rig
    (:func:`torchface.video.scheme_vertices`)."""
    from torchface.video.landmarks.schemes import scheme_vertices

    if scheme not in SCHEMES:
        raise ValueError(f"unknown landmark scheme {scheme!r}; expected one of {sorted(SCHEMES)}")
    pts, verts = scheme_vertices(rig, scheme)
    return (torch.as_tensor(np.asarray(pts.cpu()), dtype=torch.long),
            torch.as_tensor(np.asarray(verts.cpu()), dtype=torch.long))


class SequenceSolver(NeutralEstimation):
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
            :func:`~torchface.video.fitting.detector_basis.detector_deltas`; MediaPipe schemes only)
            or ``"gain"`` (the rig's deltas, each shape scaled by how far the network reports
            it moving, :func:`~torchface.video.fitting.detector_basis.shape_gains`).
        neutral_model: how the person's neutral may differ from the rig's: ``"free"`` (every
            landmark on its own) or ``"identity"`` (only within the span of the rig's
            identity modes, ``rig.identity_modes``, ridge-regularised: see
            :meth:`identity_neutral`).
        identity_ridge: the ridge of ``neutral_model="identity"``, relative to the modes'
            mean squared size at the landmarks.
        identity_offset: with ``neutral_model="identity"`` on a MediaPipe scheme, start the
            modes from where the network reports the rig's own neutral
            (:func:`~torchface.video.fitting.detector_basis.detector_neutral_offset`) rather than
            from the rig's neutral.
        hessian: the weights' Gauss-Newton block, ``"gram"`` (from the basis' precomputed
            Gram matrices; default) or ``"exact"`` (summed over the points): see
            :meth:`_weight_gram`.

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
                 hessian: str = "gram") -> None:
        from torchface.core.fit import default_lambda

        for what, value, allowed in (("fit", fit, FITS), ("hessian", hessian, HESSIANS),
                                     ("basis", basis, BASES),
                                     ("neutral model", neutral_model, NEUTRAL_MODELS)):
            if value not in allowed:
                raise ValueError(f"unknown {what} {value!r}; expected one of {allowed}")
        if neutral_model == "identity" and getattr(rig, "identity_modes", None) is None:
            raise ValueError("neutral_model='identity' needs a rig with identity modes "
                             "(rig.identity_modes; e.g. ict_face.npz's)")
        self.hessian = hessian
        #: Levenberg-Marquardt damping of the weights' block (relative to its diagonal): it does
        #: not move the fit's fixed point, and keeps the box-QP well conditioned where the
        #: pose and a shape explain the same motion (and the Gram expansion's small error)
        self.damping = 1e-2
        #: how far the Gram expansion's point matrices may miss positive semi-definiteness
        #: before their depth term is raised (:meth:`_weight_gram`): above the real clip's and
        #: the known-truth tracks' 0.003-0.02, below the wide-angle cases that cycled (0.055+)
        self.gram_gap = 5e-2
        self.rig, self.scheme = rig, scheme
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
        self.neutral_model, self.identity_ridge = neutral_model, float(identity_ridge)
        self.identity_coefficients = None
        if neutral_model == "identity":
            self._init_identity(identity_offset, models_dir)
        K = self.point_ids.numel()
        self.lam = default_lambda(K) if lam is None else float(lam)
        self.gamma, self.lower, self.upper, self.solver = float(gamma), lower, upper, solver
        self.iterations, self.fit_mode, self.refit = max(1, int(iterations)), fit, bool(refit)
        # refit: support = weights over refit_min at refit_select x lambda, then refitted at
        # refit_scale x lambda (tried on the known-truth clips: 1e-3 / 1 / 0.1 loses to the
        # plain fit, 0.1 / 3 / 0 wins; docs/tracking.md)
        self.refit_min, self.refit_select, self.refit_scale = 0.1, 3.0, 0.0
        # the lifted neutral's depth is the network's z for MediaPipe schemes (refined by
        # triangulation), the rig's own for 2D schemes (kept: triangulating it costs MAE on
        # the tests' 2D track, 0.034 -> 0.052)
        self.triangulate = int(triangulate) if scheme.startswith("mediapipe") else 0
        #: frames of the calibration window the joint fit's neutral estimate solves (evenly
        #: spread; 0: all)
        self.calibration_solve_frames = 120
        #: the joint fit's stopping tolerance while the neutral is estimated
        self.calibration_tol = 1e-2
        self.max_iter, self.tol = int(max_iter), float(tol)
        self.uses_z = scheme.startswith("mediapipe")
        D = self.lifter.deltas
        self._s2 = float(D.double().pow(2).sum() / (K * D.shape[0]))
        self.basis = basis if scheme.startswith("mediapipe") else "rig"
        if self.basis != "rig":
            self._init_basis(models_dir)
        width = float(rig.neutral[:, 0].max() - rig.neutral[:, 0].min())
        # a frontal face filling 40 % of the frame: the pose shown before any face was seen
        self.rest_pose = torch.tensor(
            [0, 0, 0, 0, 0, -float(self.camera[0, 0]) * width / (0.4 * self.image_size[0])],
            dtype=rig.dtype)

    def _init_identity(self, offset: bool, models_dir) -> None:
        """``neutral_model="identity"``: the modes at the landmarks, and where they start."""
        rig, scheme = self.rig, self.scheme
        self._modes = rig.identity_modes[:, self.vertex_ids.to(rig.device)].to(rig.dtype)
        # the modes start from where the network reports the rig's own neutral
        self._id_base = self.lifter.rig_neutral.clone()
        if scheme.startswith("mediapipe") and offset:
            from torchface.video.fitting.detector_basis import detector_neutral_offset

            try:
                self._id_base = self._id_base + detector_neutral_offset(
                    rig, scheme, self.point_ids, self.vertex_ids,
                    models_dir=models_dir).to(self._id_base)
            except (FileNotFoundError, ValueError, RuntimeError) as exc:
                import warnings

                warnings.warn(f"the network's offset on the rig is unavailable ({exc}); "
                              "the identity modes start from the rig's neutral", stacklevel=3)

    def _init_basis(self, models_dir) -> None:
        """``basis="detector" | "gain"``: the lifter's deltas as the network reports them
        (the rig's, with a warning, where the network is not available)."""
        from torchface.video.fitting.detector_basis import detector_deltas, shape_gains

        D = self.lifter.deltas
        try:
            Dd = detector_deltas(self.rig, self.scheme, self.point_ids, self.vertex_ids,
                                 models_dir=models_dir).to(D)
        except (FileNotFoundError, ValueError, RuntimeError) as exc:
            import warnings

            warnings.warn(f"basis {self.basis!r} unavailable ({exc}); using the rig's deltas",
                          stacklevel=4)
            Dd, self.basis = D, "rig"
        self.lifter.deltas = Dd if self.basis == "detector" else (
            D * shape_gains(D, Dd)[:, None, None])

    def set_camera(self, camera: Tensor) -> None:
        """Use ``(3, 3)`` intrinsics from now on."""
        self.camera = torch.as_tensor(camera, dtype=self.rig.dtype).reshape(3, 3)
        self.lifter.camera = self.camera.to(self.lifter.rig_neutral)

    @property
    def joint_step(self) -> bool:
        """Whether an iteration steps pose and weights together (``fit="joint"``) rather
        than in turn (``"blocks"``)."""
        return self.fit_mode == "joint"

    # ---------------------------------------------------------------------------- pieces
    def split(self, points: Tensor):
        """``(B, P, D)`` scheme points -> ``uv (B, K, 2)``, ``z (B, K) | None``,
        ``mask (B, K)`` bool (finite points), with NaN points' ``uv`` zeroed; ``z`` is NaN
        where a point has none (or is missing), ``None`` where no point has one."""
        pts = points[:, self.point_ids].to(self.rig.dtype)
        mask = torch.isfinite(pts[..., :2]).all(-1)
        uv = torch.nan_to_num(pts[..., :2])
        z = None
        if self.uses_z and pts.shape[-1] > 2:
            # a NaN z (2D landmarks of a 3D scheme) is no depth: that point takes the rig's
            z = torch.where(mask, pts[..., 2], torch.full_like(pts[..., 2], float("nan")))
            if not bool(torch.isfinite(z).any()):
                z = None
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
        """The basis as ``(K, 3, N)`` (cached per basis tensor, with what
        :meth:`_weight_gram` precomputes from it)."""
        D = self.lifter.deltas
        if getattr(self, "_dt_src", None) is not D or self._dt.dtype != like.dtype:
            Dt = D.permute(1, 2, 0).contiguous().to(like)
            # phi: 1 and the rig's landmark positions (centred, scaled): the functions of the
            # point a perspective ray's slope is fitted by; G[l, i, j] = sum_k phi_l(k)
            # D_k[i]^T D_k[j], the basis' Gram matrices weighted by them
            X = self.lifter.rig_neutral.to(like)
            X = (X - X.mean(0)) / X.std(0).clamp_min(1e-9)
            phi = torch.cat([torch.ones_like(X[:, :1]), X], 1)  # (K, 4)
            threads = torch.get_num_threads()
            try:  # one thread: the same sums (and fits) whatever the caller's thread count
                torch.set_num_threads(1)
                self._phi_pinv = torch.linalg.pinv(phi.double()).to(like)  # (4, K)
                self._phi = phi.to(like)  # (K, 4)
                self._gram = torch.einsum("kl,kin,kjm->lijnm", phi.double(), Dt.double(),
                                          Dt.double()).reshape(36, -1).to(like)  # (36, N^2)
            finally:
                torch.set_num_threads(threads)
            self._dt_src, self._dt = D, Dt
        return self._dt

    def _weight_gram(self, R: Tensor, px: Tensor, py: Tensor, cx: Tensor, cy: Tensor,
                     m: Tensor, cols: Tensor | None = None) -> Tensor:
        r"""``(B, N, N)`` (with ``cols`` only those shapes: ``(B, S, S)``): the weights' block
        of the Gauss-Newton matrix, ``H = sum_k D_k^T (c_xk c_xk^T + c_yk c_yk^T) D_k`` with
        the rows ``c_xk = R_0 + p_xk R_2``, ``c_yk = R_1 + p_yk R_2`` (``p`` the point's ray
        slope; ``cx, cy (B, K, 3)`` those rows, masked by ``m``).

        ``hessian="exact"`` sums over the points (``2 B K N^2``). ``"gram"`` (default) expands
        the rows' products, ``M_0 + p_x M_1 + p_y M_2 + (p_x^2 + p_y^2) M_3`` (``M`` 3 x 3
        from ``R``), fits each slope term over the points by ``1, X, Y, Z`` of the rig's
        landmark positions (least squares; what it leaves is second order in the face's depth
        over its distance) and sums the basis' precomputed weighted Gram matrices: ``36 B
        N^2``, 25x less on 478 points. Frames with missing points are summed exactly. The
        gradient is always exact, so the fit's fixed point is the same."""
        Dt = self._dt if cols is None else self._dt[..., cols]

        def exact(cx, cy):
            Jx = torch.einsum("bkj,kjn->bkn", cx, Dt)
            Jy = torch.einsum("bkj,kjn->bkn", cy, Dt)
            return Jx.transpose(-1, -2) @ Jx + Jy.transpose(-1, -2) @ Jy

        B, N, n = R.shape[0], Dt.shape[-1], self._dt.shape[-1]
        if self.hessian == "exact" or N == 0:  # (no shapes: nothing to expand)
            return exact(cx, cy)
        gram = self._gram if cols is None else (
            self._gram.view(36, n, n)[:, cols][:, :, cols].reshape(36, N * N))
        r0, r1, r2 = R[:, 0], R[:, 1], R[:, 2]

        def outer(u, v):
            return u[:, :, None] * v[:, None, :]

        M = torch.stack([outer(r0, r0) + outer(r1, r1), outer(r0, r2) + outer(r2, r0),
                         outer(r1, r2) + outer(r2, r1), outer(r2, r2)], 1)  # (B, 4, 3, 3)
        slopes = torch.stack([px, py, px * px + py * py], 1)  # (B, 3, K)
        fitted = torch.bmm(slopes, self._phi_pinv.T.expand(B, -1, -1))  # (B, 3, 4 functions)
        const = torch.zeros_like(fitted[:, :1])
        const[..., 0] = 1.0  # M_0's weight is 1 at every point: exactly the function 1
        a = torch.cat([const, fitted], 1)  # (B, 4 terms, 4 functions)
        # a point's fitted matrix [[1, 0, px], [0, 1, py], [px, py, s]] (rotated frame) is PSD
        # only where s >= px^2 + py^2: where that fails by over gram_gap (a face near a wide-
        # angle camera; else the QP's matrix is indefinite) the depth term is raised to hold
        f = torch.bmm(fitted, self._phi.T.expand(B, -1, -1))  # (B, 3, K) at the points
        gap = (f[:, 2] - f[:, 0] * f[:, 0] - f[:, 1] * f[:, 1]).amin(-1)
        a[:, 3, 0] += torch.where(gap < -self.gram_gap, -gap, torch.zeros_like(gap))
        c = torch.einsum("btl,btij->blij", a, M).reshape(B, 1, 36)
        # batched, so that each frame's sum runs in one thread (thread-count independent)
        H = torch.bmm(c, gram.to(c).expand(B, -1, -1)).reshape(B, N, N)
        partial = ~(m > 0).all(-1)
        if bool(partial.any()):
            H[partial] = exact(cx[partial], cy[partial])
        return H

    def _gn_step(self, uv, mask, R, t, w0, lam, upper, joint=False, cols=None):
        """The box-QP of the weights on the image residual linearised at the pose ``(R, t)``
        and weights ``w0``: ``(weights, R, t)``. ``joint=True``: one Gauss-Newton step of
        pose and weights together (the pose step eliminated by the Schur complement of its
        normal equations, the box-QP solved on what remains, the pose step recovered from the
        weights). ``cols``: only those shapes (the refit's supports) are solved for; the
        others are zero in ``w0`` and stay so (none: the pose's step alone)."""
        from torchface.core.solvers import solve_box_qp

        cam = self.camera.to(uv)
        x, y = (uv[..., 0] - cam[0, 2]) / cam[0, 0], -(uv[..., 1] - cam[1, 2]) / cam[0, 0]
        P = self.lifter.shape(w0) @ R.transpose(-1, -2) + t[:, None]
        d = (-P[..., 2]).clamp_min(1e-9)
        px, py, m = P[..., 0] / d, P[..., 1] / d, mask.to(uv.dtype)
        ex, ey = (px - x) * d * m, (py - y) * d * m  # in rig units at the point's depth
        # d proj / d P, times the depth, as a row per point applied to that point's deltas:
        # J_x = (R_0 + px R_2) D_k, ...
        self._deltas_t(uv)
        Dt = self._dt if cols is None else self._dt[..., cols]  # (K, 3, S)
        w0s = w0 if cols is None else w0[:, cols]
        cx = (R[:, None, 0] + px[..., None] * R[:, None, 2]) * m[..., None]
        cy = (R[:, None, 1] + py[..., None] * R[:, None, 2]) * m[..., None]
        H = self._weight_gram(R, px, py, cx, cy, m, cols)
        diag = H.diagonal(dim1=-2, dim2=-1)
        diag.add_(self.damping * diag)
        B, K, N = uv.shape[0], Dt.shape[0], Dt.shape[-1]
        # J^T e, (1, 3K) @ (3K, N) per frame, and (joint) the coupling C = J_p^T J =
        # sum_k (J_px^T c_x + J_py^T c_y)_k D_k, (6, 3K) @ (3K, N): one batched product (each
        # frame's sums in one thread: the same numbers whatever the thread count)
        rows = (cx * ex[..., None] + cy * ey[..., None]).reshape(B, 1, K * 3)
        if joint:
            # d(residual)/d(rotation update, translation), and its damped normal equations
            ax, ay, az = (P - t[:, None]).unbind(-1)
            one, zero = torch.ones_like(px), torch.zeros_like(px)
            Jpx = torch.stack([px * ay, az - px * ax, -ay, one, zero, px], -1) * m[..., None]
            Jpy = torch.stack([py * ay - az, -py * ax, ax, zero, one, py], -1) * m[..., None]
            Hpp = Jpx.transpose(-1, -2) @ Jpx + Jpy.transpose(-1, -2) @ Jpy
            Hpp = Hpp + 1e-6 * torch.diag_embed(Hpp.diagonal(dim1=-2, dim2=-1).clamp_min(1e-12))
            gp = Jpx.transpose(-1, -2) @ ex[..., None] + Jpy.transpose(-1, -2) @ ey[..., None]
            A = Jpx[..., :, None] * cx[..., None, :] + Jpy[..., :, None] * cy[..., None, :]
            rows = torch.cat([rows, A.permute(0, 2, 1, 3).reshape(B, 6, K * 3)], 1)
        prod = torch.bmm(rows, Dt.reshape(K * 3, N).expand(B, -1, -1))  # (B, 1 | 7, N)
        g = prod[:, :1].transpose(-1, -2)  # (B, N, 1)
        if joint:
            C = prod[:, 1:]  # (B, 6, N)
            Gp = torch.linalg.solve(Hpp, torch.cat([C, gp], -1))  # (B, 6, N + 1)
            # the Schur complement: the weights' problem with the pose step optimal for them
            H = H - C.transpose(-1, -2) @ Gp[..., :-1]
            g = g - C.transpose(-1, -2) @ Gp[..., -1:]
        # 1.5: two of three coordinates are seen; keeps lambda on the scale of a 3D sketch
        scale = 1.5 / (mask.sum(-1).clamp_min(1).to(uv.dtype)[:, None, None] * self._s2)
        Q = 2 * scale * H
        q = 2 * scale[..., 0] * (g[..., 0] - (w0s[:, None, :] @ H)[:, 0]) + lam
        if self.gamma:
            Q = Q + 2 * lam * self.gamma * torch.eye(N, dtype=Q.dtype, device=Q.device)
        if cols is not None and torch.is_tensor(upper):
            upper = upper[:, cols]
        ws = solve_box_qp(Q, q, self.lower, upper, init=w0s)
        w = ws if cols is None else torch.zeros_like(w0).index_copy_(1, cols, ws)
        if not joint:
            return w, R, t
        step = -(Gp[..., -1] + (Gp[..., :-1] @ (ws - w0s)[..., None]).squeeze(-1))
        return w, axis_angle_to_matrix(step[:, :3]) @ R, t + step[:, 3:]

    def _step(self, uv, mask, R, t, w0, lam, upper, cols=None):
        """One iteration of the joint fit (or of the block fit: the weights' QP, then the
        pose on them): ``(weights, R, t)``."""
        if self.joint_step:
            return self._gn_step(uv, mask, R, t, w0, lam, upper, True, cols)
        w = self._gn_step(uv, mask, R, t, w0, lam, upper, False, cols)[0]
        pose = self._pose(uv, mask, w, init=torch.cat([matrix_to_axis_angle(R), t], -1),
                          iterations=2)
        return w, axis_angle_to_matrix(pose[:, :3]), pose[:, 3:]

    def _solve_joint(self, uv, mask, init=None):
        if init is None:
            pose, w = self._pose(uv, mask), uv.new_zeros(uv.shape[0], self.rig.num_shapes)
        else:
            pose = self._pose(uv, mask, init[1], init=init[0])
            w = init[1]
        # with the refit, the penalty only chooses the support: a stronger one
        lam = self.lam * (self.refit_select if self.refit else 1.0)
        # the pose as rotation matrix and translation while it is stepped (one conversion to
        # axis-angle at the end); frames still moving: each iteration steps only those (a
        # frame whose weights moved less than tol after its second step is done)
        R, t, w = axis_angle_to_matrix(pose[:, :3]), pose[:, 3:].clone(), w.clone()
        live = torch.arange(uv.shape[0])
        for it in range(self.max_iter):
            if live.numel() == 0:
                break
            w0 = w[live]
            w[live], R[live], t[live] = self._step(uv[live], mask[live], R[live], t[live], w0,
                                                   lam, self.upper)
            if it:
                live = live[(w[live] - w0).abs().amax(-1) >= self.tol]
        if self.refit:
            # the penalty picked the support; its shrinkage of the weights is undone
            hi = self.upper if self.upper is not None else float("inf")
            support = torch.where(w > self.refit_min, torch.full_like(w, hi), torch.zeros_like(w))
            w = torch.minimum(w, support)
            # only the shapes in some frame's support are solved for (the others are zero;
            # none: the steps are the pose's alone)
            cols = (support > 0).any(0).nonzero().flatten()
            for _ in range(2):
                w, R, t = self._step(uv, mask, R, t, w, self.refit_scale * self.lam, support,
                                     cols)
        return torch.cat([matrix_to_axis_angle(R), t], -1), w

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

    def project_fitted(self, pose: Tensor, weights: Tensor) -> Tensor:
        """``(B, K, 2)`` pixels of the fitted face's landmark vertices."""
        return project(self.lifter.shape(weights), pose, self.camera)
