"""An exact, batched solver of box-constrained quadratic programs.

Eq (9) with ``W >= 0`` is the smooth QP ``min 0.5 w^T Q w + q^T w,  lower <= w <= upper`` on the
``N x N`` Gram matrix (``docs/method.md``). The paper solved it with MATLAB's
trust-region-reflective ``lsqlin``; here it is an active-set method, block principal pivoting
(Judice & Pires 1994; Kim & Park 2011): guess which weights sit at a bound, solve the others
*exactly*, swap every weight that breaks a KKT condition, repeat. Once the active set is right
the answer is exact to round-off; sparse expressions need a handful of iterations and no line
search. Pivoting is finite for a positive definite ``Q``; on an indefinite one it can cycle, so
a row still pivoting after ``max_iter`` rounds is solved once more from there with ``Q``'s
spectrum lifted to ``1e-6`` of its largest eigenvalue (``_solve_lifted``).

The Hessian of eq (9) on 68 landmarks has a condition number of about 2.5e5
(``docs/method.md``, "What is hard"): first-order methods crawl there, exact solves on the
free set do not care. The free sets of sparse expressions are small, so the ``Q_FF`` solves
are gathered into padded batches per size bucket (2, 4, 6, 8, 11, 16, 23, 32, N) and
factored together by one batched ``cholesky_ex``: a batch of 10,000 frames costs a few
batched factorisations of blocks of 2 to 32 per iteration instead of 10,000 factorisations
of size ``N`` (with a ``Q`` per row, the buckets are 8, 16, 32, N: fewer gathers a round).

The solve is differentiable by implicit differentiation on the final active set: with ``F`` the
free variables, ``w_F = -Q_FF^{-1} (q_F + Q_FA w_A)``, so ``dL/dq = -v`` with
``v_F = Q_FF^{-1} dL/dw_F``, ``v_A = 0``, and ``dL/dQ = -sym(v w^T)``.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

__all__ = ["kkt_residual", "minimize_box_lbfgs", "solve_box_qp"]

_BUCKETS = (2, 4, 6, 8, 11, 16, 23, 32)
#: coarser buckets where every row has its own Q (the video fit: a few hundred rows, most free
#: sets of 1-8): fewer gathers per pivoting round matter more there than padding's flops
_ROW_BUCKETS = (8, 16, 32)


def _bounds(lower, upper, like: Tensor) -> tuple[Tensor, Tensor]:
    def as_t(v, default):
        if v is None:
            return torch.full((), default, dtype=like.dtype, device=like.device)
        return torch.as_tensor(v, dtype=like.dtype, device=like.device)

    lo, hi = as_t(lower, -float("inf")), as_t(upper, float("inf"))
    if (lo > hi).any():
        raise ValueError("lower bound exceeds upper bound")
    return torch.broadcast_to(lo, like.shape), torch.broadcast_to(hi, like.shape)


def _matvec(Q: Tensor, w: Tensor, shift: Tensor | None = None) -> Tensor:
    """``(Q + diag(shift)) w`` per row; ``Q`` (N,N) or (B,N,N) symmetric, ``shift`` (B,) or None.

    Per-row ``Q`` is applied as ``w^T Q`` (the same for a symmetric ``Q``): a row vector times
    each matrix runs several times faster than each matrix times a column."""
    out = w @ Q.T if Q.ndim == 2 else (w.unsqueeze(-2) @ Q).squeeze(-2)
    return out if shift is None else out + shift.unsqueeze(-1) * w


def _spd_solve(A: Tensor, b: Tensor) -> Tensor:
    """Solve ``A x = b`` for a batch of SPD matrices ``A`` (B,K,K), ``b`` (B,K).

    A block that is not numerically positive definite (eq 5 on a rig with two identical
    shapes, say) is retried with a tiny ridge, which picks a minimum-norm-like answer along the
    flat direction instead of returning NaN; one that is still singular (a shape that moves
    nothing the fit sees: a zero row and column) takes the pseudo-inverse's minimum-norm answer.
    """
    L, info = torch.linalg.cholesky_ex(A)
    x = torch.cholesky_solve(b.unsqueeze(-1), L).squeeze(-1)
    bad = info != 0
    if bad.any():
        Ab, bb = A[bad], b[bad]
        ridge = 1e-12 * torch.diagonal(Ab, dim1=-2, dim2=-1).abs().amax(-1).clamp_min(1e-300)
        eye = torch.eye(A.shape[-1], dtype=A.dtype, device=A.device)
        xb, info_b = torch.linalg.solve_ex(Ab + ridge[:, None, None] * eye, bb)
        still = (info_b != 0) | ~torch.isfinite(xb).all(-1)
        if still.any():
            xb[still] = (torch.linalg.pinv(Ab[still], hermitian=True)
                         @ bb[still].unsqueeze(-1)).squeeze(-1)
        x[bad] = xb
    return x


def _free_solve(Q: Tensor, rhs: Tensor, free: Tensor, shift: Tensor | None = None,
                ids: Tensor | None = None) -> Tensor:
    """Solve ``(Q + shift I)_FF x_F = rhs_F`` per row (``x = 0`` off ``F``). ``Q`` (N,N)|(B,N,N);
    ``ids``: the rows' indices into a per-row ``Q`` (default: the rows themselves)."""
    B, N = rhs.shape
    out = torch.zeros_like(rhs)
    counts = free.sum(1)
    # the free indices of each row first, then the fixed ones (a stable sort keeps them ordered)
    order = torch.argsort((~free).to(torch.int8), dim=1, stable=True)
    zero = torch.zeros((), dtype=rhs.dtype, device=rhs.device)
    prev = 0
    for size in (*[b for b in (_BUCKETS if Q.ndim == 2 else _ROW_BUCKETS) if b < N], N):
        rows = ((counts > prev) & (counts <= size)).nonzero().flatten()
        prev = size
        if rows.numel() == 0:
            continue
        idx = order[rows, :size]  # (b, size)
        valid = torch.arange(size, device=rhs.device) < counts[rows, None]
        if Q.ndim == 2:
            sub = Q[idx[:, :, None], idx[:, None, :]]
        else:
            qr = rows if ids is None else ids[rows]
            sub = Q[qr[:, None, None], idx[:, :, None], idx[:, None, :]]
        if shift is not None:
            sub.diagonal(dim1=-2, dim2=-1).add_(shift[rows, None])
        pair = valid[:, :, None] & valid[:, None, :]
        eye = torch.eye(size, dtype=Q.dtype, device=Q.device)
        sub = torch.where(pair, sub, eye)
        b = torch.where(valid, rhs[rows[:, None], idx], zero)
        sol = torch.where(valid, _spd_solve(sub, b), zero)
        # the padding's indices are fixed variables of the row: they get the zero they have
        out[rows[:, None], idx] = sol
    return out


def kkt_residual(
    Q: Tensor, q: Tensor, w: Tensor, lower=None, upper=None, shift: Tensor | None = None
) -> Tensor:
    """Infinity norm of the projected gradient ``w - clip(w - (Q w + q))``, ``(B,)``.

    Zero exactly at a solution of the box QP (the KKT conditions: ``g_i = 0`` for free
    variables, ``g_i >= 0`` at a lower bound, ``g_i <= 0`` at an upper bound).

    Example:
        >>> Q, q = torch.eye(2), torch.tensor([[-0.5, 1.0]])
        >>> kkt_residual(Q, q, torch.tensor([[0.5, 0.0]]), 0.0, 1.0)
        tensor([0.])
    """
    g = _matvec(Q, w, shift) + q
    lo, hi = _bounds(lower, upper, w)
    return (w - torch.minimum(torch.maximum(w - g, lo), hi)).abs().amax(-1)


def _admm_start(Q, q, lo, hi, shift, iters, z0=None):
    """A cheap guess of the active set: ``iters`` steps of over-relaxed ADMM.

    With ``Q = V diag(e) V^T`` factored once (``N x N``), every step is two ``(B, N) @ (N, N)``
    products for the whole batch, whatever the per-row ``shift``. The penalty
    ``rho = sqrt(e_min e_max)`` is the classic choice for an ill-conditioned ``Q``.
    """
    # only a guess of the active set: float32 halves the memory traffic of the loop
    out_dtype = q.dtype
    work = torch.float32 if q.dtype == torch.float64 else q.dtype
    e, V = torch.linalg.eigh(Q)
    e, V = e.clamp_min(0).to(work), V.to(work)
    q, lo, hi = q.to(work), lo.to(work), hi.to(work)
    if shift is not None:
        shift = shift.to(work)
    if shift is not None:
        e = e + shift.unsqueeze(-1)
    else:
        e = e.expand_as(q)
    rho = (e[..., :1].clamp_min(1e-12 * e[..., -1:]) * e[..., -1:]).sqrt()
    inv = 1.0 / (e + rho)
    z = torch.zeros_like(q) if z0 is None else z0.to(q)
    z = torch.minimum(torch.maximum(z, lo), hi)
    u = torch.zeros_like(q)
    relax = 1.6
    if shift is None:
        # one shared (Q + rho I)^-1: a single (B, N) @ (N, N) product per step
        M = (V * inv[:1]) @ V.T
        qM = q @ M
        for _ in range(iters):
            x = (rho * (z - u)) @ M - qM
            xh = relax * x + (1 - relax) * z
            z = torch.minimum(torch.maximum(xh + u, lo), hi)
            u = u + xh - z
    else:
        for _ in range(iters):
            x = ((rho * (z - u) - q) @ V * inv) @ V.T
            xh = relax * x + (1 - relax) * z
            z = torch.minimum(torch.maximum(xh + u, lo), hi)
            u = u + xh - z
    return z.to(out_dtype)


def _solve(Q, q, lo, hi, init, max_iter, tol, shift=None, warm_iters=20):
    """Block principal pivoting (Kim & Park 2011, after Judice & Pires 1994), box version.

    Every variable is free (F), at its lower bound (L) or at its upper bound (U). Given the
    partition, the free ones are solved for exactly; then every variable that breaks a KKT
    condition (a free one outside the box, a bound one whose gradient points inward) switches
    at once. When the number of such variables stops falling, a backup rule switches only the
    one of largest index, which makes the method finite for a positive definite ``Q``. The
    first partition comes from ``init`` or, without one, from a few ADMM steps (shared ``Q``).
    A variable whose bounds meet (``lower == upper``) is fixed there from the start and never
    switches: any gradient satisfies its KKT condition.
    """
    B, N = q.shape
    dev = q.device
    if Q.ndim == 2 and warm_iters > 0:
        # from init (e.g. the previous frame), ADMM refines the guess of the active set
        w = _admm_start(Q, q, lo, hi, shift, warm_iters, init)
        at_lo = torch.isfinite(lo) & (w <= lo)
        at_hi = torch.isfinite(hi) & (w >= hi) & ~at_lo
    else:
        if init is None:
            w = torch.minimum(torch.maximum(torch.zeros_like(q), lo), hi)
        else:
            w = torch.minimum(torch.maximum(init.to(q), lo), hi)
        at_lo = torch.isfinite(lo) & (w <= lo)
        at_hi = torch.isfinite(hi) & (w >= hi) & ~at_lo
        # bound variables that the gradient at the start pushes inward begin free
        g = _matvec(Q, w, shift) + q
        at_lo &= g >= 0
        at_hi &= g <= 0
    # a variable whose bounds meet (the refit's shapes outside the support) is fixed: any
    # gradient satisfies its KKT condition, so it never goes free and never counts as bad
    # (freed, it would flip between free and bound, and between the two bounds, on noise)
    pinned = torch.isfinite(lo) & (lo >= hi)
    at_lo |= pinned
    at_hi &= ~pinned
    span = (hi - lo).nan_to_num(0.0, posinf=0.0).abs().clamp(min=1.0)
    # the rows still pivoting, and their state, compacted as rows finish; a per-row Q is
    # never copied (its rows are read through ids)
    ids = torch.arange(B, device=dev)
    lor, hir, qr, sr = lo, hi, q, shift
    L, U, pin = at_lo, at_hi, pinned
    tol_w = 1e-12 * span
    tol_g = (q.abs().amax(-1, keepdim=True).clamp_min(1.0)) * tol
    best = torch.full((B,), N + 1, dtype=torch.long, device=dev)
    budget = torch.full((B,), 3, dtype=torch.long, device=dev)
    index = torch.arange(N, device=dev)
    zero = torch.zeros((), dtype=q.dtype, device=dev)

    def product(x):  # (Q + diag(shift)) x for the rows still pivoting
        if Q.ndim == 2 or ids.numel() == B:
            return _matvec(Q, x, sr)
        if 4 * ids.numel() >= B:  # most rows: all of Q at once beats copying its rows
            full = x.new_zeros(B, N)
            full[ids] = x
            out = _matvec(Q, full)[ids]
            return out if sr is None else out + sr.unsqueeze(-1) * x
        return _matvec(Q[ids], x, sr)

    for _ in range(max_iter):
        if ids.numel() == 0:
            break
        fixed = torch.where(L, lor, torch.where(U, hir, zero))
        free = ~(L | U)
        # (with lower = 0 and none at the upper bound, as is usual, the product is zero)
        rhs = -(qr + product(fixed)) if bool(fixed.any()) else -qr
        wr = torch.where(free, _free_solve(Q, rhs, free, sr, ids), fixed)
        gr = product(wr) + qr
        below = free & (wr < lor - tol_w)
        above = free & (wr > hir + tol_w)
        bad = below | above | (L & (gr < -tol_g)) | (U & (gr > tol_g))
        bad &= ~pin
        nbad = bad.sum(1)
        w[ids] = wr
        # backup rule: full exchange while the infeasible count falls (or within 3 tries)
        improved = nbad < best
        best = torch.where(improved, nbad, best)
        budget = torch.where(improved, torch.full_like(nbad, 3), budget - 1)
        full = improved | (budget >= 0)
        last = torch.where(bad, index, torch.full_like(index, -1)).amax(1, keepdim=True)
        flip = torch.where(full.unsqueeze(1), bad, index == last)
        L = torch.where(flip, below, L)
        U = torch.where(flip, above, U)
        left = nbad > 0
        if not bool(left.all()):
            ids, lor, hir, qr, L, U, pin = (t[left] for t in (ids, lor, hir, qr, L, U, pin))
            tol_w, tol_g, best, budget = (t[left] for t in (tol_w, tol_g, best, budget))
            sr = None if sr is None else sr[left]
    return torch.minimum(torch.maximum(w, lo), hi), ids


def _solve_lifted(Q, q, lo, hi, init, max_iter, tol, shift=None, warm_iters=20):
    """:func:`_solve`; the rows whose pivoting did not finish within ``max_iter`` (block
    pivoting can cycle where ``Q`` is not positive definite) are solved once more from where
    they stopped, with ``Q``'s spectrum raised to ``1e-6`` of its largest eigenvalue where it
    is lower: the exact minimiser of that convex problem, not a cycle's last iterate."""
    w, left = _solve(Q, q, lo, hi, init, max_iter, tol, shift, warm_iters)
    if left.numel() == 0:
        return w
    Ql = Q if Q.ndim == 2 else Q[left]
    e = torch.linalg.eigvalsh(Ql.double())
    e = e.expand(left.numel(), -1) if e.ndim == 1 else e
    if shift is not None:
        e = e + shift[left, None].double()
    lift = (1e-6 * e[:, -1].abs() - e[:, 0]).clamp_min(0).to(q.dtype)
    sl = lift if shift is None else shift[left] + lift
    w[left], _ = _solve(Ql, q[left], lo[left], hi[left], w[left], max_iter, tol, sl, 0)
    return w


class _BoxQP(torch.autograd.Function):
    @staticmethod
    def forward(ctx, Q, q, shift, lo, hi, init, max_iter, tol, warm_iters):
        w = _solve_lifted(
            Q.detach(),
            q.detach(),
            lo,
            hi,
            init,
            max_iter,
            tol,
            None if shift is None else shift.detach(),
            warm_iters,
        )
        ctx.save_for_backward(Q, q, shift, w, lo, hi)
        return w

    @staticmethod
    def backward(ctx, grad_w):
        Q, q, shift, w, lo, hi = ctx.saved_tensors
        g = _matvec(Q, w, shift) + q
        span = (hi - lo).clamp(max=1.0).nan_to_num(1.0, posinf=1.0)
        tiny = 1e-9 * span
        active = ((w <= lo + tiny) & (g >= 0)) | ((w >= hi - tiny) & (g <= 0))
        v = _free_solve(Q, grad_w, ~active, shift)
        grad_q = -v if ctx.needs_input_grad[1] else None
        grad_Q = grad_shift = None
        if ctx.needs_input_grad[0]:
            outer = v.unsqueeze(-1) * w.unsqueeze(-2)
            outer = -0.5 * (outer + outer.transpose(-1, -2))
            grad_Q = outer.sum(0) if Q.ndim == 2 else outer
        if shift is not None and ctx.needs_input_grad[2]:
            grad_shift = -(v * w).sum(-1)
        return grad_Q, grad_q, grad_shift, None, None, None, None, None, None


def solve_box_qp(
    Q: Tensor,
    q: Tensor,
    lower=0.0,
    upper=None,
    *,
    shift: Tensor | None = None,
    init: Tensor | None = None,
    max_iter: int = 200,
    tol: float = 1e-10,
    warm_iters: int = 20,
) -> Tensor:
    r"""Solve ``min_w 0.5 w^T (Q + diag(shift)) w + q^T w  s.t.  lower <= w <= upper``, exactly.

    Args:
        Q: ``(N, N)`` shared or ``(B, N, N)`` per-row symmetric positive (semi-)definite matrix.
        q: ``(N,)`` or ``(B, N)`` linear term, one problem per row.
        lower, upper: ``None`` (unbounded), a float, or a tensor broadcastable to ``(B, N)``.
        shift: optional ``(B,)`` per-row ridge added to ``Q``'s diagonal (the ``2 lam gamma``
            of a gamma sweep: one shared ``Q`` serves every gamma).
        init: ``(B, N)`` starting point (clipped to the box; e.g. the previous frame); with
            per-row ``Q`` it is the first guess of the active set.
        warm_iters: with a shared ``Q``, ADMM steps from ``init`` (or 0) that guess it.
        max_iter: pivoting iterations (sparse problems take 2-10; rows left: _solve_lifted).
        tol: relative tolerance of the KKT test on the gradient.

    Returns:
        ``(B, N)`` (``(N,)`` for an unbatched ``q``) minimiser, dtype/device of ``q``,
        differentiable w.r.t. ``Q``, ``q``, ``shift`` (implicit differentiation on the active set).

    Raises:
        ValueError: inconsistent shapes or ``lower > upper``.

    Example:
        >>> solve_box_qp(2 * torch.eye(2), torch.tensor([-1.0, 1.0]), 0.0, 1.0)
        tensor([0.5000, 0.0000])
    """
    if Q.ndim not in (2, 3) or Q.shape[-1] != Q.shape[-2]:
        raise ValueError(f"Q must be (N, N) or (B, N, N), got {tuple(Q.shape)}")
    squeeze = q.ndim == 1
    if squeeze:
        q = q.unsqueeze(0)
    if q.ndim != 2 or q.shape[-1] != Q.shape[-1]:
        raise ValueError(f"q must be (B, N) with N = {Q.shape[-1]}, got {tuple(q.shape)}")
    if Q.ndim == 3 and Q.shape[0] != q.shape[0]:
        if Q.shape[0] == 1:
            Q = Q[0]
        else:
            raise ValueError(f"Q is batched with B = {Q.shape[0]} but q has B = {q.shape[0]}")
    Q = Q.to(q.dtype)
    if shift is not None:
        shift = torch.as_tensor(shift, dtype=q.dtype, device=q.device).flatten()
        shift = torch.broadcast_to(shift, (q.shape[0],))
    lo, hi = _bounds(lower, upper, q)
    if q.shape[-1] == 0:  # nothing to solve (e.g. an empty support)
        return q.clone()[0] if squeeze else q.clone()
    if init is not None:
        init = torch.broadcast_to(init.detach().to(q), q.shape)
    w = _BoxQP.apply(Q, q, shift, lo.contiguous(), hi.contiguous(), init, max_iter, tol, warm_iters)
    return w[0] if squeeze else w


def minimize_box_lbfgs(
    objective: Callable[[Tensor], Tensor],
    init: Tensor,
    lower: float | None = 0.0,
    upper: float | None = 1.0,
    *,
    max_iter: int = 10000,
) -> Tensor:
    """Minimise a smooth ``objective`` of a batch of points on a box, with
    ``torch.optim.LBFGS`` and clamping into the box after every step.

    Args:
        objective: ``(B, N) -> (B,)``, the rows independent (their sum is minimised at once).
        init: ``(B, N)`` starting points (clamped into the box first).
        lower, upper: the box (``None``: unbounded).
        max_iter: LBFGS iterations in all; it stops early once the projected gradient
            vanishes.

    Returns:
        ``(B, N)`` detached minimiser, dtype and device of ``init``.

    Example:
        >>> target = torch.tensor([[0.3, 2.0, -1.0]], dtype=torch.float64)
        >>> minimize_box_lbfgs(lambda w: (w - target).square().sum(-1), torch.zeros(1, 3))
        tensor([[0.3000, 1.0000, 0.0000]])

    The batch items are independent, so the sum of their objectives is minimised at once.
    Each step: the weights that sit at a bound with the gradient pushing them out are held
    (their gradient is zeroed, so LBFGS's directions leave them alone); LBFGS minimises over
    the others; the result is clamped into the box, backtracking towards the previous point
    if clamping made the objective worse. Plain "step, then clamp" stalls on this
    ill-conditioned problem: the step keeps pushing weights into a bound.
    """
    lo = -float("inf") if lower is None else float(lower)
    hi = float("inf") if upper is None else float(upper)

    def project(x):
        return x.clamp(min=lo, max=hi)

    w = project(init.detach().clone())
    N = w.shape[-1]
    inner = min(max_iter, 4 * N)

    def value_and_grad(x):
        x = x.detach().requires_grad_(True)
        f = objective(x)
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
            val = objective(x).sum()
            val.backward()
            x.grad[held] = 0.0
            return val

        opt.step(closure)
        used += opt.state[opt._params[0]].get("n_iter", inner)
        step = x.detach() - w
        t = torch.ones(w.shape[0], 1, dtype=w.dtype, device=w.device)
        for _ in range(40):  # backtrack rows whose clamped point is worse
            cand = project(w + t * step)
            fc = objective(cand).detach()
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
