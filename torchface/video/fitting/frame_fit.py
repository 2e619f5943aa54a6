r"""One frame's joint fit of head pose and weights, in NumPy, for live tracking.

:class:`~torchface.video.fitting.solver.SequenceSolver` fits batches of frames with torch; for one
frame its tensors are tiny (``K`` landmarks, ``N`` shapes) and the time goes to the per-call
overhead of torch's small operations, more than a live frame's budget. :class:`FrameFit` runs
the *same* fit (``fit="joint"`` or ``"blocks"``, with the solver's refit setting) for a single
frame started from the previous frame's result, on the solver's own data (the person's neutral,
the detector-gain deltas, the rigidity weights, the camera, lambda, gamma and the bounds), in
float64 NumPy with OpenCV's Rodrigues formula:

* ``fit="joint"`` (the default): rounds of one Gauss-Newton step of pose and weights together:
  the image residual (each point's scaled by its depth, so lambda keeps its meaning) is
  linearised in both, the pose step is eliminated through the Schur complement of its 6x6
  normal equations, the exact box-QP of eq (9) is solved on what remains, by block principal
  pivoting started from the previous weights' active set (:func:`box_qp`, the method of
  :func:`~torchface.core.solvers.solve_box_qp` for one problem), and the pose step follows;
* ``fit="blocks"``: the weights' box-QP at the current pose, then 2 Levenberg-Marquardt steps
  of the pose (:func:`~torchface.video.fitting.lift.solve_pose` for one frame);
* rounds until no weight moves by more than the solver's ``tol`` (at most ``max_iter``); with
  ``refit`` the penalty (3 x lambda) only picks the support, whose weights are then fitted
  again without it (2 more rounds), as the solver does.

It agrees with ``SequenceSolver.solve(points, init=...)`` within 2e-3 in the weights (float32
there; ``tests/video/test_live.py``) in much less time (docs/tracking.md, "Measurements and
history").
"""

from __future__ import annotations

import cv2
import numpy as np
import torch

__all__ = ["FrameFit", "FrameRotation", "box_qp"]


def _mm(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a @ b`` through torch, for the products large enough that NumPy's BLAS splits them
    over threads: torch runs on the threads it is given (one, while a live frame is tracked),
    where a split ``(42, 936) @ (936, 42)`` waits for busy cores (docs/tracking.md,
    "Measurements and history"). The smaller products stay in NumPy, single-threaded anyway."""
    return (torch.from_numpy(np.ascontiguousarray(a)) @ torch.from_numpy(
        np.ascontiguousarray(b))).numpy()


def _rotation(rvec: np.ndarray) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(rvec, np.float64).reshape(3, 1))[0]


def _rvec(R: np.ndarray) -> np.ndarray:
    return cv2.Rodrigues(R)[0].reshape(3)


def box_qp(Q: np.ndarray, q: np.ndarray, lower: np.ndarray, upper: np.ndarray,
           start: np.ndarray, max_iter: int = 100, tol: float = 1e-10) -> np.ndarray:
    r"""``argmin 0.5 w^T Q w + q^T w`` subject to ``lower <= w <= upper``, exactly.

    Block principal pivoting (Judice & Pires 1994) for one problem: a variable is free or at
    one of its bounds; the free ones are solved for exactly, then every variable breaking a
    KKT condition switches side at once while the count of such variables falls (else only
    the last one, which makes the method finite). The first partition is ``start``'s: its
    variables at a bound stay there unless the gradient pushes them inward.

    Args:
        Q: ``(N, N)`` symmetric positive (semi-)definite.
        q: ``(N,)``.
        lower, upper: ``(N,)`` bounds (``-inf`` / ``inf`` for none).
        start: ``(N,)`` a point whose active set starts the pivoting (e.g. the last frame's).
        max_iter: pivoting rounds at most; tol: relative tolerance of the gradient test.

    Returns:
        ``(N,)`` float64 minimiser, clipped to the box.
    """
    w = np.clip(start, lower, upper)
    g = Q @ w + q
    at_lo = np.isfinite(lower) & (w <= lower) & (g >= 0)
    at_hi = np.isfinite(upper) & (w >= upper) & ~at_lo & (g <= 0)
    gtol = tol * max(1.0, float(np.abs(q).max(initial=0.0)))
    wtol = 1e-12 * np.clip(np.nan_to_num(np.abs(upper - lower), posinf=0.0), 1.0, None)
    best, budget = w.size + 1, 3
    for _ in range(max_iter):
        free = ~(at_lo | at_hi)
        w = np.where(at_lo, lower, np.where(at_hi, upper, 0.0))
        if free.any():
            Qf = Q[np.ix_(free, free)]
            rhs = -(q[free] + Q[free] @ w)
            try:
                w[free] = np.linalg.solve(Qf, rhs)
            except np.linalg.LinAlgError:
                w[free] = np.linalg.lstsq(Qf, rhs, rcond=None)[0]
        g = Q @ w + q
        below = free & (w < lower - wtol)
        above = free & (w > upper + wtol)
        bad = below | above | (at_lo & (g < -gtol)) | (at_hi & (g > gtol))
        nbad = int(bad.sum())
        if nbad == 0:
            break
        if nbad < best:
            best, budget = nbad, 3
        else:
            budget -= 1
        if budget < 0:  # backup rule: switch only the last offender
            last = np.flatnonzero(bad)[-1]
            bad = np.zeros_like(bad)
            bad[last] = True
        at_lo = np.where(bad, below, at_lo)
        at_hi = np.where(bad, above, at_hi)
    return np.clip(w, lower, upper)


class FrameFit:
    """The joint pose-and-weights fit of one frame on a solver's data (module docstring).

    Args:
        solver: a :class:`~torchface.video.fitting.solver.SequenceSolver` (``fit="joint"`` or
            ``"blocks"``, its ``refit`` as set); its
            current neutral is read at construction and by :meth:`sync`.

    Raises:
        ValueError: a solver with ``fit="alternate"`` (not this fit).
    """

    def __init__(self, solver) -> None:
        if solver.fit_mode not in ("joint", "blocks"):
            raise ValueError(f"FrameFit reproduces fit='joint' or 'blocks', not "
                             f"{solver.fit_mode!r}")
        self.solver = solver
        L = solver.lifter
        self.deltas = L.deltas.double().cpu().numpy()  # (N, K, 3), detector gains applied
        self.rigidity = L.rigidity.double().cpu().numpy()  # (K,)
        N = self.deltas.shape[0]
        self.lower = np.broadcast_to(np.asarray(-np.inf if solver.lower is None
                                                else solver.lower, np.float64), (N,)).copy()
        self.upper = np.broadcast_to(np.asarray(np.inf if solver.upper is None
                                                else solver.upper, np.float64), (N,)).copy()
        self._flat = self.deltas.reshape(N, -1).T.copy()  # (3K, N)
        self._by_coord = np.ascontiguousarray(self.deltas.transpose(2, 1, 0))  # (3, K, N)
        # the solver's scale of eq (9) on the image residual (mean squared delta of the rig)
        self._s2 = float(solver._s2)
        self.sync()

    def sync(self) -> None:
        """Re-read the solver's neutral and camera (after ``calibrate`` or ``set_camera``)."""
        self.neutral = self.solver.lifter.neutral.double().cpu().numpy()  # (K, 3)
        cam = self.solver.camera.double().cpu().numpy()
        self.f, self.cx, self.cy = float(cam[0, 0]), float(cam[0, 2]), float(cam[1, 2])

    def shape(self, w: np.ndarray) -> np.ndarray:
        """``(K, 3)`` the person's landmarks with weights ``w (N,)``."""
        return self.neutral + _mm(self._flat, w).reshape(-1, 3)

    def normalise(self, uv: np.ndarray) -> np.ndarray:
        """``(K, 2)`` pixels -> normalised camera coordinates (``y`` up)."""
        return np.stack([(uv[:, 0] - self.cx) / self.f, -(uv[:, 1] - self.cy) / self.f], 1)

    def project(self, X: np.ndarray, pose: np.ndarray) -> np.ndarray:
        """``(K, 3)`` rig-frame points through pose ``(6,)`` -> ``(K, 2)`` pixels."""
        P = X @ _rotation(pose[:3]).T + pose[3:]
        d = np.maximum(-P[:, 2], 1e-9)
        return np.stack([self.cx + self.f * P[:, 0] / d, self.cy - self.f * P[:, 1] / d], 1)

    def _pose(self, X, x, sw, R, t, iterations):
        """LM steps of the pose ``(R, t)`` of points ``X`` onto normalised ``x``."""
        def residual(R, t):
            P = X @ R.T + t
            d = np.maximum(-P[:, 2], 1e-9)
            return P, d, (P[:, :2] / d[:, None] - x) * sw[:, None]

        P, d, r = residual(R, t)
        cost = float((r * r).sum())
        lam = 1e-3
        zero = np.zeros_like(d)
        for _ in range(iterations):
            ax, ay, az = (P - t).T
            inv = sw / d
            cx, cy = P[:, 0] * inv / d, P[:, 1] * inv / d
            J = np.concatenate([
                np.stack([ay * cx, az * inv - ax * cx, -ay * inv, inv, zero, cx]),
                np.stack([ay * cy - az * inv, -ax * cy, ax * inv, zero, inv, cy])], 1)
            H = J @ J.T
            g = J @ np.concatenate([r[:, 0], r[:, 1]])
            step = -np.linalg.solve(H + lam * np.diag(np.diag(H)) + 1e-12 * np.eye(6), g)
            R_new, t_new = _rotation(step[:3]) @ R, t + step[3:]
            P_new, d_new, r_new = residual(R_new, t_new)
            cost_new = float((r_new * r_new).sum())
            if cost_new <= cost:
                R, t, P, d, r, cost = R_new, t_new, P_new, d_new, r_new, cost_new
                lam = max(lam * 0.3, 1e-7)
            else:
                lam = min(lam * 10, 1e7)
        return R, t

    def _weights(self, x, mask, R, t, w0, lam, upper, joint=False):
        """The box-QP of eq (9) linearised at ``(R, t, w0)``; ``joint=True``: one
        Gauss-Newton step of pose and weights together (the pose step eliminated through the
        Schur complement of its 6x6 normal equations), returning ``(w, R, t)``."""
        sol = self.solver
        P = self.shape(w0) @ R.T + t
        d = np.maximum(-P[:, 2], 1e-9)
        px, py = P[:, 0] / d, P[:, 1] / d
        N = w0.size
        m = mask.astype(np.float64)
        # d(projection) / d(weight) times the depth: (R_0 + px R_2) . delta_nk for x, likewise
        # for y, i.e. the rotated deltas' x (y) plus px (py) times their z
        ax = (R[0] + px[:, None] * R[2]) * m[:, None]  # (K, 3)
        ay = (R[1] + py[:, None] * R[2]) * m[:, None]
        Dk = self._by_coord  # (3, K, N)
        Jx = ax[:, :1] * Dk[0] + ax[:, 1:2] * Dk[1] + ax[:, 2:] * Dk[2]
        Jy = ay[:, :1] * Dk[0] + ay[:, 1:2] * Dk[1] + ay[:, 2:] * Dk[2]
        A = np.concatenate([Jx, Jy])  # (2K, N)
        e = np.concatenate([(px - x[:, 0]) * d * m, (py - x[:, 1]) * d * m])
        H, g = _mm(A.T, A), _mm(A.T, e[:, None])[:, 0]
        if joint:
            # d(residual)/d(rotation update, translation), residual in rig units
            bx, by, bz = (P - t).T
            one, zero = np.ones_like(px), np.zeros_like(px)
            Jp = np.concatenate([
                np.stack([px * by, bz - px * bx, -by, one, zero, px], 1) * m[:, None],
                np.stack([py * by - bz, -py * bx, bx, zero, one, py], 1) * m[:, None]])
            Hpp = Jp.T @ Jp
            Hpp = Hpp + 1e-6 * np.diag(np.maximum(np.diag(Hpp), 1e-12))
            C = _mm(Jp.T, A)  # (6, N)
            Gp = np.linalg.solve(Hpp, np.concatenate([C, (Jp.T @ e)[:, None]], 1))
            # the Schur complement: the weights' problem with the pose step optimal for them
            H = H - C.T @ Gp[:, :-1]
            g = g - C.T @ Gp[:, -1]
        scale = 1.5 / (max(float(m.sum()), 1.0) * self._s2)
        # the residual linearised at w0 is A (w - w0) + e
        Q = 2 * scale * H
        q = 2 * scale * (g - H @ w0) + lam
        if sol.gamma:
            Q = Q + 2 * lam * sol.gamma * np.eye(N)
        w = box_qp(Q, q, self.lower, upper, w0)
        if not joint:
            return w
        step = -(Gp[:, -1] + Gp[:, :-1] @ (w - w0))
        return w, _rotation(step[:3]) @ R, t + step[3:]

    def _step(self, x, mask, sw, R, t, w, lam, upper):
        """One round of the solver's fit: the joint Gauss-Newton step, or (``fit="blocks"``)
        the weights' box-QP then two LM steps of the pose."""
        if self.solver.joint_step:
            return self._weights(x, mask, R, t, w, lam, upper, joint=True)
        w = self._weights(x, mask, R, t, w, lam, upper)
        return (w, *self._pose(self.shape(w), x, sw, R, t, 2))

    def solve(self, uv: np.ndarray, pose: np.ndarray, weights: np.ndarray):
        """Pose and weights of one frame, from the previous frame's.

        Args:
            uv: ``(K, 2)`` pixels of the solver's landmark points (``solver.split``'s order;
                NaN: a missing point).
            pose: ``(6,)`` start (axis-angle rad, translation rig units).
            weights: ``(N,)`` start.

        Returns:
            ``(pose (6,), weights (N,), residual_px)`` float64; the residual is the mean
            distance of the fitted landmarks from the seen ones, pixels.
        """
        sol = self.solver
        uv = np.asarray(uv, np.float64)
        mask = np.isfinite(uv).all(1)
        uv = np.nan_to_num(uv)
        x = self.normalise(uv)
        sw = np.sqrt(self.rigidity * mask)
        R, t = _rotation(pose[:3]), np.asarray(pose[3:], np.float64).copy()
        w = np.clip(np.asarray(weights, np.float64), self.lower, self.upper)
        R, t = self._pose(self.shape(w), x, sw, R, t, 2)
        # with the refit, the penalty only chooses the support: a stronger one
        lam = sol.lam * (sol.refit_select if sol.refit else 1.0)
        for it in range(sol.max_iter):
            w_new, R, t = self._step(x, mask, sw, R, t, w, lam, self.upper)
            delta = float(np.abs(w_new - w).max(initial=0.0))
            w = w_new
            if it and delta < sol.tol:
                break
        if sol.refit:
            # the penalty picked the support; its shrinkage of the weights is undone
            support = np.where(w > sol.refit_min, self.upper, 0.0)
            w = np.minimum(w, support)
            for _ in range(2):
                w, R, t = self._step(x, mask, sw, R, t, w, sol.refit_scale * sol.lam, support)
        pose = np.concatenate([_rvec(R), t])
        return pose, w, self.residual(uv, mask, pose, w)

    def residual(self, uv: np.ndarray, mask: np.ndarray, pose: np.ndarray,
                 weights: np.ndarray) -> float:
        """Mean pixel distance of the landmarks fitted with ``(pose, weights)`` from ``uv``
        ``(K, 2)`` over the points of ``mask (K,)``; NaN when none is seen."""
        if not mask.any():
            return float("nan")
        err = np.linalg.norm(self.project(self.shape(weights), pose) - uv, axis=1)
        return float(err[mask].mean())


def _nearest_rotation(M: np.ndarray) -> np.ndarray:
    u, _, vh = np.linalg.svd(M)
    if np.linalg.det(u @ vh) < 0:
        u[:, -1] = -u[:, -1]
    return u @ vh


class FrameRotation:
    r"""The fused head rotation of :mod:`torchface.video.fitting.orientation` for one frame at a
    time, causally, in NumPy (for live tracking: torch's per-call cost on 3x3 matrices is many
    times this; docs/tracking.md, "Measurements and history").

    Each frame's network rotation (the rig's neutral aligned to the network's 3D points, turned
    from the ray to the head's origin to the optical axis) is compared with the fit's; the
    offset between the two is the running chordal mean over every frame so far (offline it is
    taken over the calibration frames, which a live run does not have ahead of time), and the
    fused rotation the chordal mean of the fit's and the offset network's, with share
    ``weight`` for the latter. The same numbers as :func:`~torchface.video.fitting.orientation.
    fuse_pose` with that offset (tests/video/test_orientation.py).

    Args:
        rig_points: ``(K, 3)`` the rig's neutral at the landmark vertices (rig frame).
        weight: the network rotation's share (default
            :data:`~torchface.video.fitting.orientation.FUSION_WEIGHT`).

    Attributes:
        frames: frames that have entered the offset so far.
    """

    def __init__(self, rig_points, weight: float | None = None) -> None:
        from torchface.video.fitting.orientation import _IMAGE_TO_CAMERA, FUSION_WEIGHT, MIN_POINTS

        self.X = np.asarray(rig_points, np.float64)
        self._to_camera = np.asarray(_IMAGE_TO_CAMERA)
        self.weight = FUSION_WEIGHT if weight is None else float(weight)
        self.min_points = MIN_POINTS
        self._sum = np.zeros((3, 3))
        self.frames = 0

    def network(self, points: np.ndarray, t: np.ndarray) -> np.ndarray | None:
        """``(3, 3)`` the network's rotation for ``points (K, 3)`` (pixels, ``y`` down, depth
        away; NaN: missing) of a head at translation ``t (3,)``; ``None`` with too few."""
        ok = np.isfinite(points).all(1)
        if int(ok.sum()) < self.min_points:
            return None
        Y = points[ok] * self._to_camera
        X = self.X[ok]
        M = (Y - Y.mean(0)).T @ (X - X.mean(0))
        ray = t / max(float(np.linalg.norm(t)), 1e-12)
        axis = np.array([ray[1], -ray[0], 0.0])
        s = float(np.linalg.norm(axis))
        rvec = axis / max(s, 1e-12) * np.arctan2(s, -ray[2])
        return _rotation(rvec) @ _nearest_rotation(M)

    def __call__(self, points: np.ndarray, pose: np.ndarray, centre: np.ndarray,
                 fuse: bool = True) -> np.ndarray:
        """``(6,)`` the pose with the fused rotation (``fuse=False``: only counted into the
        offset; the pose as it is). ``points (K, 3)``, ``pose (6,)`` the fit's, ``centre
        (3,)`` the rig-frame point that keeps its camera position."""
        R, t = _rotation(pose[:3]), np.asarray(pose[3:], np.float64)
        net = self.network(np.asarray(points, np.float64), t)
        if net is None:
            return pose
        self._sum += R @ net.T
        self.frames += 1
        if not fuse:
            return pose
        C = _nearest_rotation(self._sum / self.frames)
        Rf = _nearest_rotation((1.0 - self.weight) * R + self.weight * (C @ net))
        c = np.asarray(centre, np.float64)
        return np.concatenate([_rvec(Rf), t + (R - Rf) @ c])
