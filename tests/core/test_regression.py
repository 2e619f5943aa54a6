import numpy as np
import pytest
import torch
from scipy.optimize import minimize

import torchface
from tests._sketches import known_au_sketches
from torchface import ExpressionRegression, fit_weights, rms_error, sweep_gamma
from torchface.core.fit import system
from torchface.core.rig import BlendshapeRig
from torchface.core.solvers import kkt_residual


@pytest.fixture(scope="module")
def sketches(ict_rig):
    return known_au_sketches(ict_rig, 8, seed=0)


def _scipy_reference(rig, sketch, lam, gamma, vertices, upper=1.0):
    """Eq (9) from its definition, minimised by scipy's L-BFGS-B (float64).

    The data term ``||D w - dev||^2`` is evaluated as ``w'(D'D)w - 2 w'D'dev + dev'dev`` with
    numpy's own products, which keeps the many L-BFGS-B iterations fast on 28k rows.
    """
    s = system(rig, vertices)
    if vertices is not None:
        sketch = sketch[vertices]
    D = s.basis.double().numpy().T  # (3n, N)
    dev = (sketch.double() - s.neutral.double()).flatten().numpy()
    n = D.shape[0] // 3
    ns2 = n * (D**2).sum() / (n * D.shape[1])
    G, b, c = D.T @ D, D.T @ dev, dev @ dev

    def f(w):
        val = (w @ G @ w - 2 * w @ b + c) / ns2 + lam * (w.sum() + gamma * w @ w)
        grad = 2 * (G @ w - b) / ns2 + lam * (1 + 2 * gamma * w)
        return val, grad

    N = D.shape[1]
    res = minimize(
        f,
        np.zeros(N),
        jac=True,
        method="L-BFGS-B",
        bounds=[(0, upper)] * N,
        options=dict(ftol=1e-16, gtol=1e-14, maxiter=100000, maxcor=60),
    )
    return res.x, res.fun, f


@pytest.mark.parametrize("gamma", [0.0, 14.0])
@pytest.mark.parametrize("where", ["full", "landmarks"])
def test_exact_matches_scipy_in_objective(ict_rig, sketches, gamma, where):
    vertices = None if where == "full" else ict_rig.landmarks["ibug68"]
    lam = torchface.default_lambda(ict_rig.num_vertices if vertices is None else len(vertices))
    for b in range(3):
        w = fit_weights(ict_rig, sketches[1][b], lam=lam, gamma=gamma, vertex_ids=vertices)
        _, ref, f = _scipy_reference(ict_rig, sketches[1][b], lam, gamma, vertices)
        ours = f(w.double().numpy())[0]
        assert ours <= ref * (1 + 1e-7), (ours, ref)


def test_kkt_bounds_and_module_objective(ict_rig64, sketches):
    rig = ict_rig64
    S = sketches[1].double()
    lam, gamma = 0.01, 5.0
    w = fit_weights(rig, S, lam=lam, gamma=gamma)
    assert w.dtype == torch.float64 and w.shape == (8, rig.num_shapes)
    assert (w >= 0).all() and (w <= 1).all()
    Q, q = system(rig).quadratic(S, lam, gamma)
    assert kkt_residual(Q, q, w, 0.0, 1.0).max() < 1e-6
    # the QP form and the module's direct form of eq (9) agree (up to a constant)
    reg = ExpressionRegression(rig, lam, gamma)
    w2 = (w + 0.01).clamp(0, 1)
    direct = reg(w2, S) - reg(w, S)
    quad = (
        0.5 * ((w2 @ Q) * w2).sum(-1)
        + (q * w2).sum(-1)
        - 0.5 * ((w @ Q) * w).sum(-1)
        - (q * w).sum(-1)
    )
    torch.testing.assert_close(direct, quad, atol=1e-9, rtol=1e-6)
    assert (direct > 0).all()  # w is the minimiser


def test_upper_none_and_plain_least_squares(ict_rig64, sketches):
    rig = ict_rig64
    lm = rig.landmarks["ibug68"]
    S = sketches[1][0].double()
    w = fit_weights(rig, S, lam=0.0, lower=None, upper=None)
    s = system(rig)
    ref = torch.linalg.lstsq(s.basis.T, s.deviation(S)).solution
    torch.testing.assert_close(w, ref, atol=1e-6, rtol=1e-6)
    w_up = fit_weights(rig, S * 1.5 - rig.neutral * 0.5, upper=None)
    assert (w_up >= 0).all() and w_up.max() > 1.0  # an exaggerated sketch goes past the peak
    # negative weights allowed: l1 splitting gives KKT-optimal answer of the |w| objective
    wneg = fit_weights(rig, S[lm], vertex_ids=lm, lower=-1.0, upper=1.0)
    reg = ExpressionRegression(rig, torchface.default_lambda(68), 0.0, -1.0, 1.0, vertex_ids=lm)
    base = reg(wneg, S[lm])
    g = torch.Generator().manual_seed(3)
    for _ in range(5):
        pert = (wneg + 1e-3 * torch.randn(wneg.shape, generator=g, dtype=wneg.dtype)).clamp(-1, 1)
        assert reg(pert, S[lm]) >= base - 1e-12


def test_batched_equals_per_item(ict_rig, sketches):
    lm = ict_rig.landmarks["ibug68"]
    W = fit_weights(ict_rig, sketches[1].reshape(2, 4, -1, 3), vertex_ids=lm)
    assert W.shape == (2, 4, ict_rig.num_shapes)
    for b in range(8):
        one = fit_weights(ict_rig, sketches[1][b][lm], vertex_ids=lm)
        torch.testing.assert_close(W.reshape(8, -1)[b], one, atol=1e-6, rtol=0)
    W = fit_weights(ict_rig, sketches[1])
    for b in range(0, 8, 3):
        torch.testing.assert_close(W[b], fit_weights(ict_rig, sketches[1][b]), atol=1e-6, rtol=0)


def test_gradcheck_wrt_sketch(ict_rig64, sketches):
    rig = ict_rig64
    lm = rig.landmarks["ibug68"][::4]
    S = sketches[1][:1, lm].double().clone().requires_grad_(True)

    def f(s):
        return fit_weights(rig, s, vertex_ids=lm, lam=0.01, gamma=3.0)

    assert torch.autograd.gradcheck(f, (S,), eps=1e-6, atol=1e-6)


@pytest.mark.parametrize("where, gamma", [pytest.param("landmarks", 0.0, marks=pytest.mark.slow),
                                          pytest.param("landmarks", 14.0, marks=pytest.mark.slow),
                                          ("full", 14.0)])
def test_lbfgs_matches_exact(ict_rig64, sketches, where, gamma):
    rig = ict_rig64
    vertices = rig.landmarks["ibug68"] if where == "landmarks" else None
    S = sketches[1][:3].double() if where == "landmarks" else sketches[1][:1].double()
    we = fit_weights(rig, S, gamma=gamma, vertex_ids=vertices)
    wl = fit_weights(rig, S, gamma=gamma, vertex_ids=vertices, solver="lbfgs")
    assert (wl >= 0).all() and (wl <= 1).all()
    assert (we - wl).abs().max() < 1e-4


def test_known_au_recovery_full_mesh(ict_rig):
    W, S = known_au_sketches(ict_rig, 40, seed=11)
    w = fit_weights(ict_rig, S)
    act, true = w > 0.05, W > 0.05
    tp = (act & true).sum().item()
    f1 = 2 * tp / (act.sum().item() + true.sum().item())
    assert f1 >= 0.95 and (w - W).abs().mean() <= 0.03


def test_sweep_gamma(ict_rig, sketches):
    S = sketches[1][0]
    gammas = [0.0, 2.0, 14.0, 27.0, 100.0]
    res = sweep_gamma(ict_rig, S, gammas)
    assert res.weights.shape == (5, ict_rig.num_shapes) and res.rms.shape == (5,)
    for i, g in enumerate(gammas):
        torch.testing.assert_close(
            res.weights[i], fit_weights(ict_rig, S, gamma=g), atol=1e-5, rtol=0
        )
    # on the fitted vertices a larger penalty can only raise e_rms (docs/method.md)
    assert (res.rms[1:] >= res.rms[:-1] - 1e-6).all()
    assert res.best_gamma == 0.0
    torch.testing.assert_close(res.rms, rms_error(ict_rig(res.weights), S))
    # ridge spreads weight: more active shapes, smaller largest weight
    assert (res.weights[-1] > 0.01).sum() >= (res.weights[0] > 0.01).sum()
    lm = ict_rig.landmarks["ibug68"]
    ex = sweep_gamma(ict_rig, S, [0.0, 14.0], vertex_ids=lm)
    lb = sweep_gamma(ict_rig, S, [0.0, 14.0], vertex_ids=lm, solver="lbfgs")
    assert (lb.weights - ex.weights).abs().max() < 1e-3


def test_errors(ict_rig):
    with pytest.raises(ValueError, match="sketch has 10 vertices"):
        fit_weights(ict_rig, torch.zeros(10, 3))
    with pytest.raises(ValueError, match="expected 68"):
        fit_weights(ict_rig, torch.zeros(10, 3), vertex_ids=ict_rig.landmarks["ibug68"])
    with pytest.raises(ValueError, match="solver"):
        fit_weights(ict_rig, ict_rig.neutral, solver="nope")
    with pytest.raises(ValueError, match="exceeds"):
        fit_weights(ict_rig, ict_rig.neutral, lower=1.0, upper=0.0)


def test_rms_error():
    a = torch.zeros(2, 4, 3)
    b = torch.zeros(2, 4, 3)
    b[:, :, 0] = 2.0
    torch.testing.assert_close(rms_error(a, b), torch.tensor([2.0, 2.0]))


def _tiny_rig():
    g = torch.Generator().manual_seed(3)
    return BlendshapeRig(torch.randn(20, 3, generator=g), torch.randn(5, 20, 3, generator=g),
                         names=[f"s{i}" for i in range(5)])


@pytest.mark.parametrize("kwargs", [
    dict(lam=float("nan")), dict(lam=float("inf")), dict(lam=-1.0), dict(gamma=float("nan")),
    dict(gamma=float("inf")), dict(lower=float("nan")), dict(upper=float("inf")),
    dict(lower=float("-inf")), dict(lower=1.0, upper=0.0),
])
def test_numbers_are_checked_at_the_door(kwargs):
    rig = _tiny_rig()
    sketch = rig.neutral
    with pytest.raises(ValueError, match="lam|gamma|lower|upper|bound"):
        fit_weights(rig, sketch, **kwargs)
    sweep_kwargs = {k: v for k, v in kwargs.items() if k != "gamma"}
    if sweep_kwargs:
        with pytest.raises(ValueError, match="lam|lower|upper|bound"):
            sweep_gamma(rig, sketch, [0.0, 1.0], **sweep_kwargs)


def test_bad_gammas_and_empty_batches():
    rig = _tiny_rig()
    for gammas in ([0.0, float("nan")], [float("inf")], [-1.0], []):
        with pytest.raises(ValueError, match="gammas"):
            sweep_gamma(rig, rig.neutral, gammas)
    empty = torch.zeros(0, 20, 3)
    assert fit_weights(rig, empty).shape == (0, 5)
    assert fit_weights(rig, empty, solver="lbfgs").shape == (0, 5)
    assert fit_weights(rig, empty[:, :4], vertex_ids=[0, 1, 2, 3]).shape == (0, 5)
    res = sweep_gamma(rig, empty, [0.0, 1.0, 2.0])
    assert res.weights.shape == (0, 3, 5) and res.rms.shape == (0, 3)
    assert res.best_index.shape == (0,) and res.best_weights.shape == (0, 5)


def test_results_are_json_safe_and_share_names():
    import json

    rig = _tiny_rig()
    one = sweep_gamma(rig, rig(torch.tensor([0.5, 0, 0, 0.2, 0])), [0.0, 5.0])
    assert isinstance(one.best_index, int) and isinstance(one.best_gamma, float)
    d = one.to_dict()
    assert set(d) >= {"gammas", "weights", "rms", "best_index", "best_gamma", "best_weights"}
    assert d["best_index"] == one.best_index and len(d["weights"]) == 2
    json.dumps(d, allow_nan=False)
    batch = sweep_gamma(rig, rig(torch.rand(3, 5)), [0.0, 5.0])
    assert batch.best_index.shape == (3,) and batch.best_index.dtype == torch.long
    json.dumps(batch.to_dict(), allow_nan=False)


def test_rig_cache_is_public_and_cleared_by_to():
    rig = _tiny_rig()
    s = system(rig, [0, 1, 2])
    assert system(rig, torch.tensor([0, 1, 2])) is s
    assert rig.cached("system", (0, 1, 2), lambda: None) is s
    r64 = rig.as_dtype(torch.float64)
    assert r64.dtype == torch.float64 and rig.as_dtype(torch.float64) is r64
    assert rig.as_dtype(rig.dtype) is rig
    rig.to(torch.float64)
    assert system(rig, [0, 1, 2]) is not s and system(rig, [0, 1, 2]).neutral.dtype == torch.float64
