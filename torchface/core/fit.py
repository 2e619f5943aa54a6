"""Fitting blendshape weights to a sketch: eq (9) solved, and Algorithm 1's gamma sweep.

:func:`fit_weights` solves eq (9) for one sketch or a batch (frames of a video, say) with the
exact box-QP solver (:func:`torchface.core.solvers.solve_box_qp`) or with ``torch.optim.LBFGS`` on
:class:`~torchface.core.regression.ExpressionRegression` and clamping. :func:`sweep_gamma` is the
loop of Algorithm 1 on the vertices fitted; the full-mesh e_rms that picks gamma when fitting a
simplified mesh is :func:`torchface.core.algorithm.optimize_expression`.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

import torch
from torch import Tensor

from torchface.core.regression import ExpressionRegression, select_sketch, system
from torchface.core.rig import BlendshapeRig
from torchface.core.solvers import solve_box_qp

__all__ = ["DEFAULT_LAMBDA", "default_lambda", "fit_weights", "sweep_gamma", "SweepResult"]

#: ``lam=None`` (the default everywhere) means :func:`default_lambda` of the vertex count.
DEFAULT_LAMBDA = None

#: ``lambda`` that recovers the active shapes best on 68 landmarks (``benchmarks/known_au.py``)
LAMBDA_AT_68 = 0.02


def default_lambda(num_vertices: int) -> float:
    """The default ``lambda`` of eq (9) for a fit on ``num_vertices`` vertices.

    ``0.02 * sqrt(68 / n)``: 0.02 on the 68 iBUG landmarks, about 0.0017 on the 9,409-vertex ICT
    face. The known-AU benchmark (``benchmarks/known_au.py``) shows why one constant cannot
    serve both: on the full mesh the best support F1 comes at lambda ~ 1e-3 (0.99, falling to
    0.93 at 0.02), on 68 landmarks at ~0.02 (0.81, falling to 0.44 at 1e-3). The data term of
    eq (9) is a mean over ``n`` vertices, so the noise it carries falls like ``1/sqrt(n)``, and
    so does the penalty needed to keep noise out of the support.
    """
    if num_vertices <= 0:
        raise ValueError("num_vertices must be positive")
    return LAMBDA_AT_68 * math.sqrt(68.0 / num_vertices)


def _resolve_lambda(lam, rig, vertices) -> float:
    if lam is not None:
        return float(lam)
    n = rig.num_vertices if vertices is None else torch.as_tensor(vertices).numel()
    return default_lambda(n)


def _auto_lambda(lam, rig, sketch, vertices, lower, upper):
    """``lam="auto"``: :func:`torchface.core.lam.auto_lambda` (chosen from the sketch's noise)."""
    if isinstance(lam, str):
        if lam != "auto":
            raise ValueError(f"lam must be a number, None or 'auto', got {lam!r}")
        from torchface.core.lam import auto_lambda

        return auto_lambda(rig, sketch, vertices=vertices, lower=lower, upper=upper)
    return lam


def _check_bounds(lower, upper):
    if lower is not None and upper is not None and float(lower) > float(upper):
        raise ValueError(f"lower bound {lower} exceeds upper bound {upper}")


def _qp(rig, sketch, lam, gamma, lower, upper, vertices):
    """Q, q, bounds of eq (9) on a flat batch; split w = p - m when weights may be negative."""
    s = system(rig, vertices)
    Q, q = s.quadratic(sketch, lam, gamma)
    split = lam > 0 and (lower is None or float(lower) < 0)
    if not split:
        return Q, q, lower, upper, False
    # ||W||_1 is not smooth at 0 once W may be negative: W = p - m with p, m >= 0 makes it
    # linear (lam * (p + m)); at the optimum min(p_i, m_i) = 0 since lam > 0.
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


def fit_weights(
    rig: BlendshapeRig,
    sketch: Tensor,
    *,
    lam: float | None = DEFAULT_LAMBDA,
    gamma: float = 0.0,
    lower: float | None = 0.0,
    upper: float | None = 1.0,
    vertices=None,
    solver: str = "exact",
    init: Tensor | None = None,
    max_iter: int | None = None,
) -> Tensor:
    r"""Eq (9): the blendshape weights that explain a sketch.

    ``min_{lower <= W <= upper} ||D W - D~||^2 / (n s^2) + lam (||W||_1 + gamma ||W||_2^2)``.

    Args:
        rig: the rig (``N`` shapes, ``V`` vertices).
        sketch: the sketched mesh ``(..., V, 3)``, or with ``vertices`` given the positions of
            those vertices ``(..., K, 3)`` (a full ``(..., V, 3)`` sketch is accepted too).
            Rig units. Any leading batch shape (frames).
        lam: ``lambda``; ``None`` (default): :func:`default_lambda` of the number of vertices
            fitted; ``"auto"``: chosen from the sketch's noise as well
            (:func:`torchface.core.lam.auto_lambda`). ``lam=0, lower=None, upper=None`` is the
            plain least squares of eq (5).
        gamma: ``gamma`` of eq (8), a float.
        lower, upper: the box (``None`` for no bound). Default ``[0, 1]``: no cancelling
            negative combinations, nothing past the AU peak.
        vertices: ``(K,)`` vertex indices of a simplified mesh (e.g. ``rig.landmarks["ibug68"]``).
        solver: ``"exact"`` (batched projected Newton on the Gram matrix: exact to round-off,
            differentiable w.r.t. ``sketch``) or ``"lbfgs"`` (``torch.optim.LBFGS`` on
            :class:`~torchface.core.regression.ExpressionRegression`, weights clamped to the box
            after each step).
        init: ``(..., N)`` starting weights (default zeros, as Algorithm 1).
        max_iter: solver iterations (default 200 pivoting steps / 10000 LBFGS iterations;
            LBFGS stops early once the projected gradient vanishes).

    Returns:
        ``(..., N)`` weights, dtype the promotion of the rig's and the sketch's, on their device.

    Raises:
        ValueError: a sketch whose vertex count matches neither ``vertices`` nor the rig, bad
            bounds, an unknown solver.

    Example:
        >>> rig = torchface.load_rig("../shared/data/ict-facekit/ict_face.npz")  # doctest: +SKIP
        >>> w = fit_weights(rig, sketch)                  # (V, 3) -> (53,)      # doctest: +SKIP
    """
    _check_bounds(lower, upper)
    lam = _auto_lambda(lam, rig, sketch, vertices, lower, upper)
    lam = _resolve_lambda(lam, rig, vertices)
    if lam < 0 or gamma < 0:
        raise ValueError(f"lam and gamma must be >= 0, got lam={lam}, gamma={gamma}")
    sk = select_sketch(rig, sketch, vertices)
    dtype = torch.promote_types(rig.dtype, sk.dtype)
    if dtype != rig.dtype:
        rig = _rig_as(rig, dtype)
    sk = sk.to(dtype)
    batch = sk.shape[:-2]
    flat = sk.reshape(-1, *sk.shape[-2:])
    N = rig.num_shapes
    w0 = None
    if init is not None:
        w0 = torch.as_tensor(init, dtype=dtype, device=sk.device).expand(*batch, N).reshape(-1, N)
    if solver == "exact":
        Q, q, lo, hi, split = _qp(rig, flat, lam, gamma, lower, upper, vertices)
        if split and w0 is not None:
            w0 = torch.cat([w0.clamp(min=0), (-w0).clamp(min=0)], -1)
        w = solve_box_qp(
            Q, q, lo, hi, init=None if w0 is None else w0.double(), max_iter=max_iter or 200
        )
        if split:
            w = w[:, :N] - w[:, N:]
        w = w.to(dtype)
    elif solver == "lbfgs":
        w = _fit_lbfgs(rig, flat, lam, gamma, lower, upper, vertices, w0, max_iter or 10000)
    else:
        raise ValueError(f"solver must be 'exact' or 'lbfgs', got {solver!r}")
    return w.reshape(*batch, N)


def _rig_as(rig: BlendshapeRig, dtype) -> BlendshapeRig:
    cache = rig._cache.setdefault("as_dtype", {})
    if dtype not in cache:
        cache[dtype] = BlendshapeRig(
            rig.neutral.to(dtype),
            rig.deltas.to(dtype),
            rig.faces,
            rig.names,
            rig.landmarks,
            rig.units,
        )
    return cache[dtype]


def _fit_lbfgs(rig, sketch, lam, gamma, lower, upper, vertices, init, max_iter):
    """LBFGS on eq (9), weights clamped into the box after every step.

    The batch items are independent, so the sum of their objectives is minimised at once.
    Each step: the weights that sit at a bound with the gradient pushing them out are held
    (their gradient is zeroed, so LBFGS's directions leave them alone); LBFGS minimises over
    the others; the result is clamped into the box, backtracking towards the previous point
    if clamping made the objective worse. Plain "step, then clamp" stalls on this
    ill-conditioned problem: the step keeps pushing weights into a bound.
    """
    reg = ExpressionRegression(rig, lam, gamma, lower, upper, vertices)
    sk = sketch.detach()
    w = (
        torch.zeros(sk.shape[0], rig.num_shapes, dtype=sk.dtype, device=sk.device)
        if init is None
        else init.clone()
    )
    w = reg.project(w).detach()
    lo = -float("inf") if lower is None else float(lower)
    hi = float("inf") if upper is None else float(upper)
    N = rig.num_shapes
    inner = min(max_iter, 4 * N)

    def value_and_grad(x):
        x = x.detach().requires_grad_(True)
        f = reg(x, sk)
        (g,) = torch.autograd.grad(f.sum(), x)
        return f.detach(), g

    f, g = value_and_grad(w)
    used = 0
    while used < max_iter:
        pg = w - (w - g).clamp(min=lo, max=hi)
        if pg.abs().max() <= 1e-10 * max(1.0, g.abs().max().item()):
            break
        held = ((w <= lo) & (g > 0)) | ((w >= hi) & (g < 0))
        x = w.clone().requires_grad_(True)
        opt = torch.optim.LBFGS(
            [x],
            lr=1.0,
            max_iter=inner,
            history_size=max(10, N),
            line_search_fn="strong_wolfe",
            tolerance_grad=1e-14,
            tolerance_change=1e-18,
        )

        def closure(opt=opt, x=x, held=held):
            opt.zero_grad()
            val = reg(x, sk).sum()
            val.backward()
            x.grad[held] = 0.0
            return val

        opt.step(closure)
        used += opt.state[opt._params[0]].get("n_iter", inner)
        step = x.detach() - w
        t = torch.ones(w.shape[0], 1, dtype=w.dtype, device=w.device)
        for _ in range(40):  # backtrack rows whose clamped point is worse
            cand = reg.project(w + t * step)
            fc = reg(cand, sk).detach()
            worse = fc > f
            if not worse.any():
                break
            t[worse] *= 0.5
        better = fc <= f
        w = torch.where(better.unsqueeze(-1), cand, w)
        f_new, g = value_and_grad(w)
        if torch.allclose(f_new, f, rtol=1e-15, atol=0) and not (better & (fc < f)).any():
            break
        f = f_new
    return w


@dataclass
class SweepResult:
    """Algorithm 1's gamma loop on the fitted vertices.

    Attributes:
        gammas: ``(G,)`` gamma values.
        weights: ``(..., G, N)`` weights per gamma.
        rms: ``(..., G)`` e_rms (eq 10) of ``rig(W)`` against the sketch on the fitted vertices,
            rig units.
        best_index: ``(...)`` index of the least e_rms; ``best_gamma``: its gamma;
            ``best_weights``: ``(..., N)`` its weights.
        lam: the ``lambda`` used (resolved from ``None``); names: the rig's shape names.
    """

    gammas: Tensor
    weights: Tensor
    rms: Tensor
    best_index: Tensor
    best_gamma: Tensor
    best_weights: Tensor
    lam: float
    names: list[str]


def sweep_gamma(
    rig: BlendshapeRig,
    sketch: Tensor,
    gammas: Iterable[float] | Tensor = range(0, 101),
    *,
    lam: float | None = DEFAULT_LAMBDA,
    vertices=None,
    lower: float | None = 0.0,
    upper: float | None = 1.0,
    solver: str = "exact",
) -> SweepResult:
    """Algorithm 1's loop: solve eq (9) for every gamma and measure e_rms (eq 10).

    With ``solver="exact"`` all gammas are solved as one batch (their QPs differ only by
    ``2 lam gamma I``; one batched solve beats a Python loop, DESIGN.md section 4). With
    ``"lbfgs"`` gamma is walked in order, each solve warm-started from the previous gamma's
    weights.

    Note that e_rms on the fitted vertices can only grow with gamma (a larger penalty): to
    *choose* gamma meaningfully on a simplified mesh, measure against the full sketch with
    :func:`torchface.core.algorithm.optimize_expression`.

    Args:
        rig, sketch, lam, vertices, lower, upper: as :func:`fit_weights`; ``sketch`` is
            ``(..., V, 3)`` or ``(..., K, 3)``.
        gammas: the gamma values (default 0, 1, ..., 100 as the paper).

    Returns:
        :class:`SweepResult`.
    """
    _check_bounds(lower, upper)
    lam = _auto_lambda(lam, rig, sketch, vertices, lower, upper)
    lam = _resolve_lambda(lam, rig, vertices)
    sk = select_sketch(rig, sketch, vertices)
    dtype = torch.promote_types(rig.dtype, sk.dtype)
    sk = sk.to(dtype)
    g = torch.as_tensor(
        list(gammas) if not isinstance(gammas, Tensor) else gammas, dtype=dtype, device=sk.device
    ).flatten()
    if g.numel() == 0:
        raise ValueError("gammas is empty")
    if (g < 0).any():
        raise ValueError("gammas must be >= 0")
    G, N = g.numel(), rig.num_shapes
    batch = sk.shape[:-2]
    flat = sk.reshape(-1, *sk.shape[-2:])
    B = flat.shape[0]
    r = rig if dtype == rig.dtype else _rig_as(rig, dtype)
    s = system(r, vertices)
    proj = s.projections(flat)  # shared by the QP and the e_rms below
    if solver == "exact":
        split = lam > 0 and (lower is None or float(lower) < 0)
        if split:
            w = torch.stack(
                [
                    fit_weights(
                        r,
                        flat,
                        lam=lam,
                        gamma=float(x),
                        lower=lower,
                        upper=upper,
                        vertices=vertices,
                    )
                    for x in g
                ],
                1,
            )
        else:
            Q, q = s.quadratic(flat, lam, 0.0, projections=proj)  # gammas shift Q's diagonal
            shift = (2.0 * lam * g.double()).repeat(B)
            qb = q.repeat_interleave(G, 0)
            w = solve_box_qp(Q, qb, lower, upper, shift=shift).reshape(B, G, N).to(dtype)
    elif solver == "lbfgs":
        cols, prev = [], None
        for x in g:
            prev = fit_weights(
                r,
                flat,
                lam=lam,
                gamma=float(x),
                lower=lower,
                upper=upper,
                vertices=vertices,
                solver="lbfgs",
                init=prev,
            )
            cols.append(prev)
        w = torch.stack(cols, 1)
    else:
        raise ValueError(f"solver must be 'exact' or 'lbfgs', got {solver!r}")
    rms = s.fit_rms(w, flat, projections=proj)
    best = rms.argmin(-1)
    best_w = w[torch.arange(B), best]
    return SweepResult(
        gammas=g,
        weights=w.reshape(*batch, G, N),
        rms=rms.reshape(*batch, G),
        best_index=best.reshape(batch),
        best_gamma=g[best].reshape(batch),
        best_weights=best_w.reshape(*batch, N),
        lam=float(lam),
        names=list(rig.names),
    )
