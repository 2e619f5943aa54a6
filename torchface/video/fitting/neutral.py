r"""The person's neutral face for :class:`~torchface.video.fitting.solver.SequenceSolver`.

Tracking measures expression from the person's own neutral landmarks, not the rig's. This
mixin holds how that neutral is estimated from a clip's frames: the robust estimate over the
least expressive frames (:meth:`NeutralEstimation.neutral_from`), one given neutral frame or
range (:meth:`NeutralEstimation.calibrate`), triangulation of each landmark from the head's
motion (:meth:`NeutralEstimation.triangulate_neutral`), the estimate kept within the rig's
identity modes (``neutral_model="identity"``, :meth:`NeutralEstimation.identity_neutral`),
and the rigid residual the focal-length search scores (:meth:`NeutralEstimation.rigid_residual`).
The methods use the solver's ``lifter``, ``split``, ``solve``, ``_pose``, ``camera`` and
settings.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from torchface.video.fitting.lift import axis_angle_to_matrix, estimate_neutral, project

__all__ = ["NeutralEstimation"]


class NeutralEstimation:
    """The neutral-face methods of :class:`~torchface.video.fitting.solver.SequenceSolver` (a mixin:
    it has no state of its own)."""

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
        tol = self.tol
        # the neutral's rounds need the weights only to rank frames and take expression out:
        # a looser stop (docs/tracking.md, "Measurements and history")
        self.tol = max(tol, self.calibration_tol)
        try:
            return self._calibrate_joint(points, idx, first_index, quantile)
        finally:
            self.tol = tol

    def _calibrate_joint(self, points, idx, first_index, quantile):
        """The joint fit's neutral from frames ``idx`` of ``points``: the robust estimate,
        then triangulation."""
        L = self.lifter
        cap = self.calibration_solve_frames
        if cap and idx.numel() > cap:
            # the neutral's estimate and triangulation fit every frame they use several times
            # over: at most ``cap`` of them, evenly spread, carry the same information
            idx = idx[torch.linspace(0, idx.numel() - 1, cap).round().long()]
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
