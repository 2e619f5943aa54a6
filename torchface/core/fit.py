"""Fitting blendshape weights to a sketch: the system of eq (9), its exact solve, and
Algorithm 1's gamma sweep.

:class:`RegressionSystem` is the rig on the vertices fitted with its Gram matrix ``D^T D``
(built once per rig and vertex set, :func:`system`) and the box QP of eq (9) it defines;
:func:`fit_weights` solves it for one sketch or a batch (frames of a video, say) with the
exact box-QP solver (block principal pivoting, :func:`torchface.core.solvers.solve_box_qp`) or
with ``torch.optim.LBFGS`` on :class:`~torchface.core.regression.ExpressionRegression` and
clamping. :func:`sweep_gamma` is the loop of Algorithm 1 on the vertices fitted; the
full-mesh e_rms that picks gamma when fitting a simplified mesh is
:func:`torchface.core.algorithm.optimize_expression`.

Every number is checked at the door: NaN or Inf ``lam``, ``gamma``, ``gammas`` or bounds are
one ``ValueError``; a batch of no sketches gives an empty ``(0, N)`` answer.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field

import torch
from torch import Tensor

from torchface.core.regression import (
    ExpressionRegression,
    mean_square_displacement,
    select_sketch,
)
from torchface.core.results import ResultMixin
from torchface.core.rig import BlendshapeRig
from torchface.core.solvers import minimize_box_lbfgs, solve_box_qp
from torchface.geometry.mesh import as_vertex_ids

__all__ = [
    "RegressionSystem",
    "SweepResult",
    "default_lambda",
    "fit_weights",
    "sweep_gamma",
    "system",
]

#: ``lambda`` that recovers the active shapes best on 68 landmarks (``benchmarks/known_au.py``)
LAMBDA_AT_68 = 0.02


def default_lambda(num_vertices: int) -> float:
    """The default ``lambda`` of eq (9) for a fit on ``num_vertices`` vertices.

    ``0.02 * sqrt(68 / n)``: 0.02 on the 68 iBUG landmarks, about 0.0017 on the 9,409-vertex ICT
    face. The data term of eq (9) is a mean over ``n`` vertices, so the noise it carries falls
    like ``1/sqrt(n)``, and so does the penalty needed to keep noise out of the support; one
    constant cannot serve both (``benchmarks/known_au.py``; docs/tracking.md, "Measurements and
    history").

    Example:
        >>> default_lambda(68)
        0.02
    """
    if num_vertices <= 0:
        raise ValueError("num_vertices must be positive")
    return LAMBDA_AT_68 * math.sqrt(68.0 / num_vertices)


@dataclass
class RegressionSystem:
    """The rig on the ``n`` vertices a regression uses, with its Gram matrix.

    Attributes:
        vertex_ids: ``(n,)`` vertex indices, or ``None`` for every vertex.
        neutral: ``(n, 3)`` neutral positions ``S0`` on those vertices.
        basis: ``(N, 3n)`` deltas, one flattened row per shape (``D^T``).
        gram: ``(N, N)`` ``D^T D``, float64 whatever the rig's dtype (see :meth:`quadratic`).
        s2: ``s^2 = ||D||_F^2 / (n N)`` (rig units squared).
    """

    vertex_ids: Tensor | None
    neutral: Tensor
    basis: Tensor
    gram: Tensor
    s2: Tensor
    _basis64: Tensor | None = field(default=None, repr=False)

    @property
    def num_vertices(self) -> int:
        """``n``, the vertices used."""
        return self.neutral.shape[0]

    @property
    def num_shapes(self) -> int:
        """``N``, the blendshapes."""
        return self.basis.shape[0]

    def deviation(self, sketch: Tensor) -> Tensor:
        """``D~ = S~ - S0`` flattened: ``(..., n, 3)`` -> ``(..., 3n)``."""
        return (sketch - self.neutral.to(sketch.dtype)).flatten(-2)

    @property
    def basis64(self) -> Tensor:
        """``basis`` in float64 (made once, on first use)."""
        if self._basis64 is None:
            self._basis64 = self.basis.double()
        return self._basis64

    def projections(self, sketch: Tensor) -> tuple[Tensor, Tensor]:
        """``D^T D~`` ``(..., N)`` and ``||D~||^2`` ``(...)`` of a sketch ``(..., n, 3)``, float64.

        The two sketch-dependent pieces of eq (9) in Gram form; differentiable w.r.t. ``sketch``.
        """
        dev = self.deviation(sketch.double())
        return dev @ self.basis64.T, dev.square().sum(-1)

    def quadratic(
        self, sketch: Tensor, lam: float, gamma, *, projections: tuple | None = None
    ) -> tuple[Tensor, Tensor]:
        """``Q`` and ``q`` of the QP form of eq (9) for ``W >= 0``, in float64.

        ``gamma`` is a float (``Q`` is ``(N, N)``) or a ``(B,)`` tensor (``Q`` is ``(B, N, N)``).
        ``sketch`` ``(..., n, 3)`` -> ``q`` ``(..., N)``. The QP is kept in float64: its Hessian
        on 68 landmarks has a condition number of about 2.5e5, which would leave a float32
        solve with two or three correct digits. ``q`` stays differentiable w.r.t. ``sketch``.
        ``projections``: :meth:`projections` of ``sketch`` when already computed.
        """
        ns2 = self.num_vertices * self.s2.double()
        b = (projections or self.projections(sketch))[0]
        q = -2.0 * b / ns2 + lam
        eye = torch.eye(self.num_shapes, dtype=self.gram.dtype, device=self.gram.device)
        if isinstance(gamma, Tensor) and gamma.ndim > 0:
            g = gamma.to(self.gram)
            Q = 2.0 * self.gram / ns2 + 2.0 * lam * g[:, None, None] * eye
        else:
            Q = 2.0 * self.gram / ns2 + 2.0 * lam * float(gamma) * eye
        return Q, q

    def fit_rms(
        self, weights: Tensor, sketch: Tensor, *, projections: tuple | None = None
    ) -> Tensor:
        """e_rms (eq 10) of ``S0 + D W`` against ``sketch`` on these vertices, without building
        the meshes: ``||D w - D~||^2 = w'Gw - 2 w'D'D~ + D~'D~`` (float64).

        ``weights`` ``(B, G, N)``, ``sketch`` ``(B, n, 3)`` -> ``(B, G)`` in the sketch's dtype.
        """
        b, c = projections or self.projections(sketch)
        w = weights.double()
        sq = ((w @ self.gram) * w).sum(-1) - 2.0 * (w * b[:, None]).sum(-1) + c[:, None]
        return (sq.clamp_min(0.0) / self.num_vertices).sqrt().to(sketch.dtype)


    def box_qp(self, sketch: Tensor, lam: float, gamma, lower, upper):
        """The box QP of eq (9) on a flat batch ``(B, n, 3)``: ``Q, q, lo, hi, split``.

        With ``lower >= 0`` it is :meth:`quadratic` on the box. When weights may be negative
        (``lower < 0`` or ``None``) and ``lam > 0``, ``||W||_1`` is not smooth at 0:
        ``W = p - m`` with ``p, m >= 0`` makes it linear (``lam * (p + m)``), at the optimum
        ``min(p_i, m_i) = 0``, and the QP is ``2N``-dimensional (``split=True``).
        """
        Q, q = self.quadratic(sketch, lam, gamma)
        if not (lam > 0 and (lower is None or float(lower) < 0)):
            return Q, q, lower, upper, False
        data_q = q - lam
        Q2 = torch.cat([torch.cat([Q, -Q], -1), torch.cat([-Q, Q], -1)], -2)
        jitter = 1e-10 * torch.diagonal(Q, dim1=-2, dim2=-1).mean()
        Q2 = Q2 + jitter * torch.eye(Q2.shape[-1], dtype=Q.dtype, device=Q.device)
        q2 = torch.cat([data_q + lam, -data_q + lam], -1)
        inf = float("inf")
        hi_p = inf if upper is None else max(float(upper), 0.0)
        lo_p = 0.0 if lower is None else max(float(lower), 0.0)
        hi_m = inf if lower is None else max(-float(lower), 0.0)
        lo_m = 0.0 if upper is None else max(-float(upper), 0.0)
        n = Q.shape[-1]
        lo = torch.tensor([lo_p] * n + [lo_m] * n, dtype=q.dtype, device=q.device)
        hi = torch.tensor([hi_p] * n + [hi_m] * n, dtype=q.dtype, device=q.device)
        return Q2, q2, lo, hi, True


def system(rig: BlendshapeRig, vertex_ids=None) -> RegressionSystem:
    """The :class:`RegressionSystem` of ``rig`` on ``vertex_ids`` (``None``: all), cached on
    the rig (:meth:`~torchface.core.rig.BlendshapeRig.cached`; ``rig.to(...)`` clears it).

    ``D^T D`` is formed and kept in float64, since a float32 Gram of a 9,409-vertex rig loses
    digits the QP needs (its condition number is about 1e5).

    Example:
        >>> rig = BlendshapeRig(torch.zeros(4, 3), torch.eye(12).reshape(12, 4, 3)[:2])
        >>> s = system(rig, [0, 1])
        >>> s.gram.tolist(), float(s.s2), system(rig, [0, 1]) is s
        ([[1.0, 0.0], [0.0, 1.0]], 0.5, True)
    """
    ids = None if vertex_ids is None else as_vertex_ids(vertex_ids, rig.num_vertices,
                                                        device=rig.device)
    key = None if ids is None else tuple(ids.tolist())

    def build() -> RegressionSystem:
        neutral = rig.neutral if ids is None else rig.neutral[ids]
        deltas = rig.deltas if ids is None else rig.deltas[:, ids]
        basis = deltas.reshape(rig.num_shapes, -1)
        b64 = basis.double()
        s2 = mean_square_displacement(deltas)
        if s2 <= 0:
            raise ValueError("the rig's blendshapes do not move the vertices used (s^2 = 0)")
        return RegressionSystem(ids, neutral, basis, b64 @ b64.T, s2)

    return rig.cached("system", key, build)


def _auto_lambda(lam, rig, sketch, vertex_ids, lower, upper):
    """``lam="auto"``: :func:`torchface.core.lam.auto_lambda` (chosen from the sketch's noise)."""
    if isinstance(lam, str):
        if lam != "auto":
            raise ValueError(f"lam must be a number, None or 'auto', got {lam!r}")
        from torchface.core.lam import auto_lambda

        return auto_lambda(rig, sketch, vertex_ids=vertex_ids, lower=lower, upper=upper)
    return lam


# -- the numbers at the door ---------------------------------------------------------------------
def _finite(name: str, value, *, none_ok: bool = False, nonnegative: bool = False) -> None:
    if value is None and none_ok:
        return
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(v):
        hint = " (use None for no bound)" if none_ok else ""
        raise ValueError(f"{name} must be finite, got {v}{hint}")
    if nonnegative and v < 0:
        raise ValueError(f"{name} must be >= 0, got {v}")


def _check_settings(lam, gamma, lower, upper) -> None:
    _finite("lam", lam, none_ok=True, nonnegative=True)
    if gamma is not None:
        _finite("gamma", gamma, nonnegative=True)
    _finite("lower", lower, none_ok=True)
    _finite("upper", upper, none_ok=True)
    if lower is not None and upper is not None and float(lower) > float(upper):
        raise ValueError(f"lower bound {lower} exceeds upper bound {upper}")


def _resolve_lambda(lam, rig, vertex_ids) -> float:
    if lam is not None:
        return float(lam)
    n = rig.num_vertices if vertex_ids is None else torch.as_tensor(vertex_ids).numel()
    return default_lambda(n)


def _flat_sketch(rig, sketch, vertex_ids):
    """The sketch on the vertices fitted as ``(B, n, 3)`` in the promoted dtype, the rig in
    that dtype, and the batch shape."""
    sk = select_sketch(rig, sketch, vertex_ids)
    dtype = torch.promote_types(rig.dtype, sk.dtype)
    sk = sk.to(dtype)
    return rig.as_dtype(dtype), sk.reshape(-1, *sk.shape[-2:]), sk.shape[:-2]


def fit_weights(
    rig: BlendshapeRig,
    sketch: Tensor,
    *,
    lam: float | None = None,
    gamma: float = 0.0,
    lower: float | None = 0.0,
    upper: float | None = 1.0,
    vertex_ids=None,
    solver: str = "exact",
    init: Tensor | None = None,
    max_iter: int | None = None,
) -> Tensor:
    r"""Eq (9): the blendshape weights that explain a sketch.

    ``min_{lower <= W <= upper} ||D W - D~||^2 / (n s^2) + lam (||W||_1 + gamma ||W||_2^2)``.

    Args:
        rig: the rig (``N`` shapes, ``V`` vertices).
        sketch: the sketched mesh ``(..., V, 3)``, or with ``vertex_ids`` given the positions
            of those vertices ``(..., K, 3)`` (a full ``(..., V, 3)`` sketch is accepted too).
            Rig units. Any leading batch shape (frames), an empty one included.
        lam: ``lambda``; ``None`` (default): :func:`default_lambda` of the number of vertices
            fitted; ``"auto"``: chosen from the sketch's noise as well
            (:func:`torchface.core.lam.auto_lambda`). ``lam=0, lower=None, upper=None`` is the
            plain least squares of eq (5).
        gamma: ``gamma`` of eq (8), a float.
        lower, upper: the box (``None`` for no bound). Default ``[0, 1]``: no cancelling
            negative combinations, nothing past the AU peak.
        vertex_ids: ``(K,)`` vertex indices of a simplified mesh (e.g.
            ``rig.landmarks["ibug68"]``).
        solver: ``"exact"`` (block principal pivoting on the Gram matrix: exact to round-off,
            differentiable w.r.t. ``sketch``) or ``"lbfgs"`` (``torch.optim.LBFGS`` on
            :class:`~torchface.core.regression.ExpressionRegression`, weights clamped to the box
            after each step).
        init: ``(..., N)`` starting weights (default zeros, as Algorithm 1).
        max_iter: solver iterations (default 200 pivoting steps / 10000 LBFGS iterations;
            LBFGS stops early once the projected gradient vanishes).

    Returns:
        ``(..., N)`` weights, dtype the promotion of the rig's and the sketch's, on their device.

    Raises:
        ValueError: a sketch whose vertex count matches neither ``vertex_ids`` nor the rig;
            NaN, Inf or negative ``lam``/``gamma``; NaN/Inf or crossed bounds; an unknown
            solver.

    Example:
        >>> g = torch.Generator().manual_seed(0)
        >>> rig = BlendshapeRig(torch.randn(50, 3, generator=g), torch.randn(4, 50, 3, generator=g))
        >>> w_true = torch.tensor([0.8, 0.0, 0.3, 0.0])
        >>> fit_weights(rig, rig(w_true), lam=1e-6).round(decimals=3)
        tensor([0.8000, 0.0000, 0.3000, 0.0000])
        >>> fit_weights(rig, rig(w_true)[[0, 5, 9]], vertex_ids=[0, 5, 9]).shape
        torch.Size([4])
        >>> fit_weights(rig, torch.zeros(0, 50, 3)).shape   # no frames: no weights
        torch.Size([0, 4])
    """
    _check_settings(None if isinstance(lam, str) else lam, gamma, lower, upper)
    if solver not in ("exact", "lbfgs"):
        raise ValueError(f"solver must be 'exact' or 'lbfgs', got {solver!r}")
    lam = _auto_lambda(lam, rig, sketch, vertex_ids, lower, upper)
    lam = _resolve_lambda(lam, rig, vertex_ids)
    gamma = float(gamma)
    rig, flat, batch = _flat_sketch(rig, sketch, vertex_ids)
    N = rig.num_shapes
    if flat.shape[0] == 0:
        return flat.new_zeros(*batch, N)
    w0 = None
    if init is not None:
        w0 = torch.as_tensor(init, dtype=flat.dtype, device=flat.device)
        w0 = w0.expand(*batch, N).reshape(-1, N)
    if solver == "exact":
        Q, q, lo, hi, split = system(rig, vertex_ids).box_qp(flat, lam, gamma, lower, upper)
        if split and w0 is not None:
            w0 = torch.cat([w0.clamp(min=0), (-w0).clamp(min=0)], -1)
        w = solve_box_qp(
            Q, q, lo, hi, init=None if w0 is None else w0.double(), max_iter=max_iter or 200
        )
        if split:
            w = w[:, :N] - w[:, N:]
        w = w.to(flat.dtype)
    else:
        reg = ExpressionRegression(rig, lam, gamma, lower, upper, vertex_ids)
        sk = flat.detach()
        start = flat.new_zeros(flat.shape[0], N) if w0 is None else w0
        w = minimize_box_lbfgs(
            lambda x: reg(x, sk), start, lower, upper, max_iter=max_iter or 10000
        )
    return w.reshape(*batch, N)


@dataclass
class SweepResult(ResultMixin):
    """Algorithm 1's gamma loop on the fitted vertices.

    Attributes:
        gammas: ``(G,)`` gamma values.
        weights: ``(..., G, N)`` weights per gamma.
        rms: ``(..., G)`` e_rms (eq 10) of ``rig(W)`` against the sketch on the fitted vertices,
            rig units.
        best_index: index of the least e_rms: an ``int`` for one sketch, an ``(...)`` int64
            tensor for a batch; ``best_gamma``: its gamma (a ``float`` / an ``(...)`` tensor);
            ``best_weights``: ``(..., N)`` its weights.
        lam: the ``lambda`` used (resolved from ``None``); names: the rig's shape names.
    """

    gammas: Tensor
    weights: Tensor
    rms: Tensor
    best_index: int | Tensor
    best_gamma: float | Tensor
    best_weights: Tensor
    lam: float
    names: list[str] = field(default_factory=list)


def _gamma_values(gammas, dtype, device) -> Tensor:
    g = torch.as_tensor(
        list(gammas) if not isinstance(gammas, Tensor) else gammas, dtype=dtype, device=device
    ).flatten()
    if g.numel() == 0:
        raise ValueError("gammas is empty")
    if not torch.isfinite(g).all():
        raise ValueError(f"gammas must be finite, got {g[~torch.isfinite(g)][:3].tolist()}")
    if (g < 0).any():
        raise ValueError("gammas must be >= 0")
    return g


def sweep_gamma(
    rig: BlendshapeRig,
    sketch: Tensor,
    gammas: Iterable[float] | Tensor = range(0, 101),
    *,
    lam: float | None = None,
    vertex_ids=None,
    lower: float | None = 0.0,
    upper: float | None = 1.0,
    solver: str = "exact",
) -> SweepResult:
    """Algorithm 1's loop: solve eq (9) for every gamma and measure e_rms (eq 10).

    e_rms on the fitted vertices can only grow with gamma: to *choose* gamma on a simplified
    mesh, measure against the full sketch (:func:`torchface.core.algorithm.optimize_expression`).

    Args:
        rig, sketch, lam, vertex_ids, lower, upper: as :func:`fit_weights`; ``sketch`` is
            ``(..., V, 3)`` or ``(..., K, 3)``.
        gammas: the gamma values (default 0, 1, ..., 100 as the paper).
        solver: ``"exact"`` (all gammas in one batch: their QPs differ by ``2 lam gamma`` on
            ``Q``'s diagonal) or ``"lbfgs"`` (gamma in order, each warm-started from the last).

    Returns:
        :class:`SweepResult`.

    Raises:
        ValueError: as :func:`fit_weights`, and empty, negative, NaN or Inf ``gammas``.

    Example:
        >>> g = torch.Generator().manual_seed(0)
        >>> rig = BlendshapeRig(torch.randn(50, 3, generator=g), torch.randn(4, 50, 3, generator=g))
        >>> res = sweep_gamma(rig, rig(torch.tensor([0.8, 0.0, 0.3, 0.0])), [0.0, 10.0, 100.0])
        >>> res.weights.shape, res.best_index, res.best_gamma
        (torch.Size([3, 4]), 0, 0.0)
    """
    _check_settings(None if isinstance(lam, str) else lam, None, lower, upper)
    if solver not in ("exact", "lbfgs"):
        raise ValueError(f"solver must be 'exact' or 'lbfgs', got {solver!r}")
    lam = _auto_lambda(lam, rig, sketch, vertex_ids, lower, upper)
    lam = _resolve_lambda(lam, rig, vertex_ids)
    r, flat, batch = _flat_sketch(rig, sketch, vertex_ids)
    g = _gamma_values(gammas, flat.dtype, flat.device)
    G, N, B = g.numel(), rig.num_shapes, flat.shape[0]
    s = system(r, vertex_ids)
    proj = s.projections(flat)  # shared by the QP and the e_rms below
    split = lam > 0 and (lower is None or float(lower) < 0)
    if B == 0:
        w = flat.new_zeros(0, G, N)
    elif solver == "exact" and not split:
        Q, q = s.quadratic(flat, lam, 0.0, projections=proj)  # gammas shift Q's diagonal
        shift = (2.0 * lam * g.double()).repeat(B)
        qb = q.repeat_interleave(G, 0)
        w = solve_box_qp(Q, qb, lower, upper, shift=shift).reshape(B, G, N).to(flat.dtype)
    else:
        cols, prev = [], None
        for x in g:
            prev = fit_weights(r, flat, lam=lam, gamma=float(x), lower=lower, upper=upper,
                               vertex_ids=vertex_ids, solver=solver,
                               init=prev if solver == "lbfgs" else None)
            cols.append(prev)
        w = torch.stack(cols, 1)
    rms = s.fit_rms(w, flat, projections=proj)
    best = rms.argmin(-1) if B else torch.zeros(0, dtype=torch.long, device=flat.device)
    best_w = w[torch.arange(B, device=w.device), best]
    best_index, best_gamma = best.reshape(batch), g[best].reshape(batch)
    if not batch:
        best_index, best_gamma = int(best_index), float(best_gamma)
    return SweepResult(
        gammas=g,
        weights=w.reshape(*batch, G, N),
        rms=rms.reshape(*batch, G),
        best_index=best_index,
        best_gamma=best_gamma,
        best_weights=best_w.reshape(*batch, N),
        lam=float(lam),
        names=list(rig.names),
    )
