"""Property-based tests (hypothesis, derandomized so every run draws the same cases) of the
invariants the method rests on: the box-QP solver of eq (9) and the Laplacian of eq (12)."""

from __future__ import annotations

import pytest
import torch

hypothesis = pytest.importorskip("hypothesis", reason="pip install hypothesis (the test extra)")
from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from torchface.core.fit import fit_weights  # noqa: E402
from torchface.core.laplacian import LaplacianDeformer  # noqa: E402
from torchface.core.rig import BlendshapeRig  # noqa: E402
from torchface.core.solvers import kkt_residual, solve_box_qp  # noqa: E402

from .test_laplacian import grid_mesh  # noqa: E402

QUICK = settings(derandomize=True, max_examples=20, deadline=None, database=None)


@st.composite
def box_qps(draw):
    """A random SPD ``Q`` (condition number up to ~1e6, as eq 9 on landmarks), a batch of
    ``q``, and a box (either bound may be absent)."""
    seed = draw(st.integers(0, 2**31 - 1))
    n = draw(st.integers(1, 9))
    batch = draw(st.integers(1, 6))
    g = torch.Generator().manual_seed(seed)
    A = torch.randn(n, n, generator=g, dtype=torch.float64)
    U, _ = torch.linalg.qr(A)
    spread = draw(st.floats(0.0, 6.0))
    e = torch.logspace(-spread, 0.0, n, dtype=torch.float64)
    Q = (U * e) @ U.T
    Q = 0.5 * (Q + Q.T)
    q = torch.randn(batch, n, generator=g, dtype=torch.float64)
    lower = draw(st.one_of(st.none(), st.floats(-1.0, 0.0)))
    upper = draw(st.one_of(st.none(), st.floats(0.1, 2.0)))
    return Q, q, lower, upper, g


def _objective(Q, q, w):
    return 0.5 * ((w @ Q) * w).sum(-1) + (q * w).sum(-1)


@QUICK
@given(box_qps())
def test_box_qp_bounds_kkt_and_optimality(case):
    Q, q, lower, upper, g = case
    w = solve_box_qp(Q, q, lower, upper)
    lo = -float("inf") if lower is None else lower
    hi = float("inf") if upper is None else upper
    # bounds hold exactly (the answer is clamped into the box)
    assert (w >= lo).all() and (w <= hi).all()
    # the KKT conditions hold to round-off, relative to the size of the problem
    scale = 1.0 + q.abs().amax() + Q.abs().amax() * w.abs().amax()
    assert (kkt_residual(Q, q, w, lower, upper) <= 1e-7 * scale).all()
    # no feasible point tried is lower: random points of the box and perturbations of w
    f = _objective(Q, q, w)
    for _ in range(20):
        x = w + torch.randn(w.shape, generator=g, dtype=w.dtype) * 0.3
        x = x.clamp(min=lo, max=hi)
        assert (f <= _objective(Q, q, x) + 1e-9 * (1.0 + f.abs())).all()


@QUICK
@given(box_qps())
def test_box_qp_batched_equals_per_item(case):
    Q, q, lower, upper, _ = case
    w = solve_box_qp(Q, q, lower, upper)
    for b in range(q.shape[0]):
        one = solve_box_qp(Q, q[b], lower, upper)
        f_one, f_all = _objective(Q, q[b], one), _objective(Q, q[b], w[b])
        # the minimiser is unique up to the conditioning: compare values, and points loosely
        assert abs(float(f_one - f_all)) <= 1e-9 * (1.0 + abs(float(f_one)))
        assert torch.allclose(one, w[b], atol=1e-5)


@QUICK
@given(st.integers(0, 2**31 - 1), st.integers(2, 6), st.integers(0, 4))
def test_fit_weights_batched_equals_per_item_and_stays_in_the_box(seed, shapes, frames):
    g = torch.Generator().manual_seed(seed)
    rig = BlendshapeRig(torch.randn(12, 3, generator=g, dtype=torch.float64),
                        torch.randn(shapes, 12, 3, generator=g, dtype=torch.float64))
    w_true = torch.rand(frames, shapes, generator=g, dtype=torch.float64) * 1.4 - 0.2
    sketch = rig(w_true) + 0.05 * torch.randn(frames, 12, 3, generator=g, dtype=torch.float64)
    w = fit_weights(rig, sketch, lam=0.01, gamma=1.0)
    assert w.shape == (frames, shapes)
    assert ((w >= 0) & (w <= 1)).all()
    for b in range(frames):
        assert torch.allclose(fit_weights(rig, sketch[b], lam=0.01, gamma=1.0), w[b], atol=1e-8)


@st.composite
def anchored_grids(draw):
    """A wavy ``n x n`` grid mesh, ``count`` random anchors and a generator for targets."""
    n, seed, count = draw(st.integers(3, 7)), draw(st.integers(0, 2**31 - 1)), draw(
        st.integers(1, 6))
    v, f = grid_mesh(n, seed=seed % 1000)
    g = torch.Generator().manual_seed(seed)
    return v, f, torch.randperm(n * n, generator=g)[:count], g


@QUICK
@given(anchored_grids())
def test_laplacian_reproduces_the_rest_mesh(case):
    v, f, anchors, _ = case
    deformer = LaplacianDeformer(v, f, anchors, alpha=0.5)
    assert torch.allclose(deformer(v[anchors]), v, atol=1e-9)


@QUICK
@given(anchored_grids())
def test_laplacian_anchors_are_met_as_alpha_grows(case):
    v, f, anchors, g = case
    count = anchors.numel()
    targets = v[anchors] + 0.5 * torch.randn(count, 3, generator=g, dtype=v.dtype)
    residuals = []
    for alpha in (0.1, 0.5, 2.0, 10.0, 100.0):
        d = LaplacianDeformer(v, f, anchors, alpha=alpha)
        residuals.append(float(d.anchor_residual(d(targets), targets).max()))
    assert all(b <= a + 1e-12 for a, b in zip(residuals, residuals[1:], strict=False))
    assert residuals[-1] < 1e-2 * max(residuals[0], 1e-12) + 1e-9
