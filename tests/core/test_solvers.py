import numpy as np
import pytest
import torch
from scipy.optimize import lsq_linear, minimize

from torchface.core.solvers import kkt_residual, solve_box_qp


def _problem(seed, B=16, N=30, cond=1e5):
    g = torch.Generator().manual_seed(seed)
    A = torch.randn(3 * N, N, generator=g, dtype=torch.float64)
    A = A * torch.logspace(0, -0.5 * np.log10(cond), N, dtype=torch.float64)
    Q = A.T @ A
    q = 0.3 * torch.randn(B, N, generator=g, dtype=torch.float64)
    return Q, q


@pytest.mark.parametrize("lower, upper", [(0.0, 1.0), (0.0, None), (-0.2, 0.4), (None, None)])
def test_kkt_and_bounds(lower, upper):
    Q, q = _problem(0)
    w = solve_box_qp(Q, q, lower, upper)
    assert kkt_residual(Q, q, w, lower, upper).max() < 1e-9
    if lower is not None:
        assert (w >= lower).all()
    if upper is not None:
        assert (w <= upper).all()


def test_matches_scipy_lbfgsb():
    Q, q = _problem(1, B=4)
    w = solve_box_qp(Q, q, 0.0, 1.0)
    Qn = Q.numpy()
    for b in range(4):
        qn = q[b].numpy()
        ref = minimize(
            lambda x, qn=qn: (0.5 * x @ Qn @ x + qn @ x, Qn @ x + qn),
            np.zeros(len(qn)),
            jac=True,
            method="L-BFGS-B",
            bounds=[(0, 1)] * len(qn),
            options=dict(ftol=1e-16, gtol=1e-13, maxiter=50000, maxcor=50),
        )
        f = 0.5 * w[b] @ Q @ w[b] + q[b] @ w[b]
        # ours is at least as low as the reference (to 1e-9 of the objective's scale)
        assert f.item() <= ref.fun + 1e-9 * max(1.0, abs(ref.fun))


def test_shift_equals_explicit_ridge():
    Q, q = _problem(2, B=5)
    shift = torch.tensor([0.0, 0.1, 1.0, 5.0, 20.0], dtype=torch.float64)
    w = solve_box_qp(Q, q, 0.0, 1.0, shift=shift)
    eye = torch.eye(Q.shape[0], dtype=Q.dtype)
    for b in range(5):
        wb = solve_box_qp(Q + shift[b] * eye, q[b], 0.0, 1.0)
        torch.testing.assert_close(w[b], wb, atol=1e-10, rtol=0)


def test_batched_equals_per_item_and_init():
    Q, q = _problem(3, B=12)
    w = solve_box_qp(Q, q, 0.0, 1.0)
    for b in range(12):
        torch.testing.assert_close(w[b], solve_box_qp(Q, q[b], 0.0, 1.0), atol=1e-10, rtol=0)
    w2 = solve_box_qp(Q, q, 0.0, 1.0, init=w.roll(1, 0))
    torch.testing.assert_close(w, w2, atol=1e-10, rtol=0)
    w3 = solve_box_qp(Q.expand(12, -1, -1), q, 0.0, 1.0)  # per-row Q path
    torch.testing.assert_close(w, w3, atol=1e-10, rtol=0)


def test_unbounded_is_the_linear_solve():
    Q, q = _problem(4, B=3, cond=1e3)
    w = solve_box_qp(Q, q, None, None)
    torch.testing.assert_close(w, torch.linalg.solve(Q, -q.T).T, atol=1e-9, rtol=1e-9)


def test_least_squares_against_lsq_linear():
    g = torch.Generator().manual_seed(5)
    A = torch.randn(60, 12, generator=g, dtype=torch.float64)
    b = torch.randn(60, generator=g, dtype=torch.float64)
    w = solve_box_qp(A.T @ A, -(A.T @ b), 0.0, 0.5)
    ref = lsq_linear(A.numpy(), b.numpy(), bounds=(0, 0.5), method="bvls", tol=1e-14)
    np.testing.assert_allclose(w.numpy(), ref.x, atol=1e-9)


def test_gradcheck():
    Q, q = _problem(6, B=3, N=8, cond=1e2)
    q = q.clone().requires_grad_(True)
    Qp = Q.clone().requires_grad_(True)
    shift = torch.tensor([0.0, 0.5, 2.0], dtype=torch.float64, requires_grad=True)

    def f(Q_, q_, s_):
        Qs = 0.5 * (Q_ + Q_.T)
        return solve_box_qp(Qs, q_, 0.0, 0.6, shift=s_)

    assert torch.autograd.gradcheck(f, (Qp, q, shift), eps=1e-6, atol=1e-6)


def test_bad_inputs():
    Q, q = _problem(7, B=2, N=4)
    with pytest.raises(ValueError, match="Q must be"):
        solve_box_qp(Q[0], q)
    with pytest.raises(ValueError, match="q must be"):
        solve_box_qp(Q, q[:, :3])
    with pytest.raises(ValueError, match="lower bound exceeds"):
        solve_box_qp(Q, q, 1.0, 0.0)



def test_a_shape_that_moves_nothing_seen_rests_at_zero():
    # shapes the fit cannot see (they move only in depth in an image fit, or no fitted vertex):
    # zero rows and columns in Q, only the penalty lambda in q. A free-set block of them alone
    # is all zeros; the solve must not fail or give NaN, and the weights rest at 0
    g = torch.Generator().manual_seed(3)
    A = torch.randn(12, 5, generator=g, dtype=torch.float64)
    A[:, [1, 3]] = 0.0
    lam = 0.01
    Q = 2 * A.T @ A
    q = -2 * A.T @ torch.randn(12, generator=g, dtype=torch.float64) + lam
    w = solve_box_qp(Q.expand(3, 5, 5), q.expand(3, 5), 0.0, 1.0)
    assert torch.isfinite(w).all() and (w[:, [1, 3]] == 0).all()
    ref = solve_box_qp(Q[[0, 2, 4]][:, [0, 2, 4]], q[[0, 2, 4]], 0.0, 1.0)
    torch.testing.assert_close(w[:, [0, 2, 4]], ref.expand(3, 3))
    zero = solve_box_qp(torch.zeros(2, 4, 4, dtype=torch.float64),
                        torch.full((2, 4), lam, dtype=torch.float64), 0.0, 1.0)
    assert torch.equal(zero, torch.zeros(2, 4, dtype=torch.float64))


def _bound_problem(seed, B=24, N=30, cond=1e4, degenerate=0.3, shared=False):
    """SPD problems (per row, or one ``Q`` shared) with a known solution: about a third of the
    weights at each bound of ``[0, 1]``, the rest free; a share ``degenerate`` of the bound ones
    with a zero gradient (degenerate: at the bound and at the unconstrained minimum along that
    axis at once)."""
    g = torch.Generator().manual_seed(seed)
    A = torch.randn(B, 2 * N, N, generator=g, dtype=torch.float64)
    A = A * torch.logspace(0, -0.5 * np.log10(cond), N, dtype=torch.float64)
    Q = A.transpose(-1, -2) @ A
    if shared:
        Q = Q[0]
    state = torch.randint(0, 3, (B, N), generator=g)  # 0 at lower, 1 free, 2 at upper
    w = torch.where(state == 0, 0.0, torch.where(state == 2, 1.0,
                    0.05 + 0.9 * torch.rand(B, N, generator=g, dtype=torch.float64)))
    mag = 0.01 + torch.rand(B, N, generator=g, dtype=torch.float64)
    mag = torch.where(torch.rand(B, N, generator=g, dtype=torch.float64) < degenerate, 0.0, mag)
    grad = torch.where(state == 0, mag, torch.where(state == 2, -mag, 0.0))
    q = grad - (w @ Q if shared else (Q @ w.unsqueeze(-1)).squeeze(-1))
    return Q, q, w


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("shared", [False, True])
def test_warm_start_equals_cold_at_degenerate_bounds(seed, shared):
    # many weights at the bounds, some with a zero gradient there (the still face: weights
    # hovering at zero); every start reaches the same, known, exact minimiser
    # shared: one Q for every row (the core fit's path, where ADMM guesses the active set);
    # else one per row (the video fit's)
    Q, q, truth = _bound_problem(seed, shared=shared)
    cold = solve_box_qp(Q, q, 0.0, 1.0)
    assert kkt_residual(Q, q, cold, 0.0, 1.0).max() < 1e-9
    torch.testing.assert_close(cold, truth, atol=1e-8, rtol=0)
    g = torch.Generator().manual_seed(100 + seed)
    starts = {
        "solution": truth,
        "neighbour": truth.roll(1, 0),  # the previous frame's solution
        "perturbed": (truth + 0.05 * torch.randn(truth.shape, generator=g,
                                                 dtype=truth.dtype)).clamp(0, 1),
        "upper": torch.ones_like(truth),
        "random": torch.rand(truth.shape, generator=g, dtype=truth.dtype),
    }
    for name, init in starts.items():
        warm = solve_box_qp(Q, q, 0.0, 1.0, init=init)
        torch.testing.assert_close(warm, cold, atol=1e-9, rtol=0, msg=name)
        assert kkt_residual(Q, q, warm, 0.0, 1.0).max() < 1e-9, name


def _count_free_solves(monkeypatch):
    import torchface.core.solvers as S

    calls = []
    real = S._free_solve

    def counted(Q, rhs, free, *args):
        calls.append(rhs.shape[0])
        return real(Q, rhs, free, *args)

    monkeypatch.setattr(S, "_free_solve", counted)
    return calls


def test_pinned_weights_stay_put(monkeypatch):
    # a weight whose bounds meet (the refit's shapes outside the support, upper = 0) is fixed
    # whatever its gradient: the solve equals the one on the other weights alone, and pinning
    # costs no pivoting (it used to flip such weights between free and bound for 13-15 rounds)
    Q, q, _ = _bound_problem(3, B=16, N=20, degenerate=0.0)
    upper = torch.ones_like(q)
    upper[:, 12:] = 0.0
    calls = _count_free_solves(monkeypatch)
    w = solve_box_qp(Q, q, 0.0, upper, init=torch.zeros_like(q))
    assert (w[:, 12:] == 0).all()
    assert kkt_residual(Q, q, w, 0.0, upper).max() < 1e-9
    ref = solve_box_qp(Q[:, :12, :12].contiguous(), q[:, :12], 0.0, 1.0)
    torch.testing.assert_close(w[:, :12], ref, atol=1e-9, rtol=0)
    calls.clear()
    zero = solve_box_qp(Q, q, 0.0, torch.zeros_like(q), init=torch.zeros_like(q))
    assert torch.equal(zero, torch.zeros_like(q)) and len(calls) == 1


def test_a_row_that_cannot_finish_is_solved_lifted():
    # an indefinite Q (one negative eigenvalue): block pivoting cycles on some rows to its cap;
    # those are solved once more with the spectrum raised to 1e-6 of the largest eigenvalue
    # (the exact minimiser of that convex problem, in the box), the others are the plain QP's
    g = torch.Generator().manual_seed(5)
    N = 12
    A = torch.randn(2 * N, N, generator=g, dtype=torch.float64)
    e, V = torch.linalg.eigh(A.T @ A)
    e[0] = -0.05 * e[-1]
    Q = (V * e) @ V.T
    q = torch.randn(4, N, generator=g, dtype=torch.float64)
    lifted = Q + (1e-6 * e[-1] - e[0]) * torch.eye(N, dtype=Q.dtype)
    for Qs in (Q.expand(4, N, N).contiguous(), Q):  # per-row and shared (started cold)
        w = solve_box_qp(Qs, q, 0.0, 1.0, init=torch.zeros_like(q), warm_iters=0)
        assert ((w >= 0) & (w <= 1)).all()
        plain = kkt_residual(Q, q, w, 0.0, 1.0) < 1e-9
        assert plain.any() and not plain.all(), plain
        assert kkt_residual(lifted, q[~plain], w[~plain], 0.0, 1.0).max() < 1e-9
