"""Sparse Laplacian (eq 11) and anchored Laplacian deformation (eq 12-15)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from torchface.core.laplacian import LaplacianDeformer, laplacian_matrix


def grid_mesh(n: int = 7, seed: int = 0, dtype=torch.float64):
    """An ``n x n`` wavy grid (open surface with a boundary), triangulated."""
    g = torch.Generator().manual_seed(seed)
    r = torch.arange(n, dtype=dtype)
    xs, ys = torch.meshgrid(r, r, indexing="ij")
    z = 0.3 * torch.sin(xs) * torch.cos(ys) + 0.05 * torch.rand(n, n, generator=g, dtype=dtype)
    jitter = 0.1 * torch.rand(n, n, 2, generator=g, dtype=dtype)
    v = torch.stack([xs + jitter[..., 0], ys + jitter[..., 1], z], -1).reshape(-1, 3)
    faces = []
    for i in range(n - 1):
        for j in range(n - 1):
            a, b, c, d = i * n + j, (i + 1) * n + j, i * n + j + 1, (i + 1) * n + j + 1
            faces += [[a, b, c], [b, d, c]]
    return v, torch.tensor(faces)


def dense(L):
    return L.to_dense().numpy()


# -- laplacian_matrix --------------------------------------------------------------------------


def test_uniform_matches_eq11():
    v, f = grid_mesh(5)
    L = dense(laplacian_matrix(v, f))
    n = v.shape[0]
    nbrs = [set() for _ in range(n)]
    for a, b, c in f.tolist():
        for x, y in ((a, b), (b, c), (c, a)):
            nbrs[x].add(y)
            nbrs[y].add(x)
    ref = np.eye(n)
    for i in range(n):
        for j in nbrs[i]:
            ref[i, j] = -1.0 / len(nbrs[i])
    np.testing.assert_allclose(L, ref, atol=1e-15)
    # +1 on the diagonal (the paper's sign, opposite to PyTorch3D's)
    assert np.all(np.diag(L) == 1.0)
    np.testing.assert_allclose(L.sum(1), 0, atol=1e-14)
    combinatorial = dense(laplacian_matrix(v, f, normalize=False))
    np.testing.assert_allclose(np.diag(combinatorial), [len(s) for s in nbrs])


def test_dtype_device_follow_vertices():
    v, f = grid_mesh(4)
    for dtype in (torch.float32, torch.float64):
        for kind in ("uniform", "cotangent"):
            L = laplacian_matrix(v.to(dtype), f, kind=kind)
            assert L.dtype == dtype and L.device == v.device and L.shape == (16, 16)
            assert L.is_sparse


def test_cotangent_right_triangle_by_hand():
    v = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]], dtype=torch.float64)
    f = torch.tensor([[0, 1, 2]])
    # angles 90, 45, 45 degrees: w_12 = cot(90)/2 = 0, w_01 = w_02 = cot(45)/2 = 1/2
    ref = np.array([[1.0, -0.5, -0.5], [-0.5, 0.5, 0.0], [-0.5, 0.0, 0.5]])
    np.testing.assert_allclose(dense(laplacian_matrix(v, f, "cotangent", normalize=False)), ref,
                               atol=1e-15)
    np.testing.assert_allclose(
        dense(laplacian_matrix(v, f, "cotangent")),
        np.array([[1.0, -0.5, -0.5], [-1.0, 1.0, 0.0], [-1.0, 0.0, 1.0]]),
        atol=1e-15,
    )


def test_cotangent_against_law_of_cosines():
    """The known formula w_ij = (cot a_ij + cot b_ij) / 2, angles from edge lengths."""
    v, f = grid_mesh(6, seed=3)
    n = v.shape[0]
    P = v.numpy()
    ref = np.zeros((n, n))
    for tri in f.tolist():
        for k in range(3):
            o, a, b = tri[k], tri[(k + 1) % 3], tri[(k + 2) % 3]
            la = np.linalg.norm(P[a] - P[o])
            lb = np.linalg.norm(P[b] - P[o])
            lc = np.linalg.norm(P[a] - P[b])
            angle = math.acos((la**2 + lb**2 - lc**2) / (2 * la * lb))  # at corner o
            ref[a, b] -= 0.5 / math.tan(angle)
            ref[b, a] -= 0.5 / math.tan(angle)
    ref[np.diag_indices(n)] = -ref.sum(1)
    L = dense(laplacian_matrix(v, f, "cotangent", normalize=False))
    np.testing.assert_allclose(L, ref, atol=1e-12)
    np.testing.assert_allclose(L, L.T, atol=1e-14)  # symmetric
    np.testing.assert_allclose(L.sum(1), 0, atol=1e-12)  # rows sum to zero
    assert np.linalg.eigvalsh(L).min() > -1e-10  # positive semi-definite (our sign)
    Ln = dense(laplacian_matrix(v, f, "cotangent"))
    np.testing.assert_allclose(np.diag(Ln), 1.0)
    np.testing.assert_allclose(Ln.sum(1), 0, atol=1e-12)
    np.testing.assert_allclose(Ln, ref / np.diag(ref)[:, None], atol=1e-12)


def test_cotangent_rows_sum_to_zero_on_ict(ict_rig):
    L = laplacian_matrix(ict_rig.neutral.double(), ict_rig.faces, "cotangent")
    ones = torch.ones(ict_rig.num_vertices, 1, dtype=torch.float64)
    assert torch.sparse.mm(L, ones).abs().max() < 1e-10
    # on a plane the cotangent Laplacian of a linear function is zero away from the boundary
    v, f = grid_mesh(6)
    v[:, 2] = 0
    Lp = laplacian_matrix(v, f, "cotangent")
    interior = [i * 6 + j for i in range(1, 5) for j in range(1, 5)]
    lin = (2 * v[:, 0] - 3 * v[:, 1])[:, None]
    assert torch.sparse.mm(Lp, lin)[interior].abs().max() < 1e-12


def test_isolated_vertex_has_zero_row_and_errors():
    v, f = grid_mesh(3)
    v = torch.cat([v, torch.tensor([[9.0, 9, 9]], dtype=v.dtype)])  # vertex 9 in no triangle
    for kind in ("uniform", "cotangent"):
        L = dense(laplacian_matrix(v, f, kind))
        assert np.all(L[9] == 0) and np.all(L[:, 9] == 0)
    # a zero-area triangle (three collinear vertices) keeps the matrix finite
    line = torch.tensor([[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [1, 1, 0]], dtype=v.dtype)
    tris = torch.tensor([[0, 1, 2], [0, 2, 3]])
    for kind in ("uniform", "cotangent"):
        for normalize in (True, False):
            assert torch.isfinite(laplacian_matrix(line, tris, kind, normalize).values()).all()
    with pytest.raises(ValueError, match="kind"):
        laplacian_matrix(v, f, kind="mean")
    with pytest.raises(ValueError, match="outside"):
        laplacian_matrix(v, f + 100)
    with pytest.raises(ValueError, match=r"\(V, 3\)"):
        laplacian_matrix(v[:, :2], f)
    with pytest.raises(ValueError, match=r"\(F, 3\)"):
        laplacian_matrix(v, f[:, :2])


# -- LaplacianDeformer -------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["uniform", "cotangent"])
def test_matches_dense_scipy_reference(kind):
    """Eq (14)-(15) solved densely: [L; alpha H] V' = [L V0; alpha C] in the least-squares sense."""
    import scipy.linalg

    v, f = grid_mesh(7, seed=1)
    anchors = torch.tensor([0, 6, 24, 42, 48, 17, 31])
    alpha = 0.5
    g = torch.Generator().manual_seed(0)
    targets = v[anchors] + 0.4 * torch.randn(len(anchors), 3, generator=g, dtype=v.dtype)
    L = dense(laplacian_matrix(v, f, kind))
    H = np.zeros((len(anchors), v.shape[0]))
    H[np.arange(len(anchors)), anchors.numpy()] = 1.0
    A = np.vstack([L, alpha * H])
    b = np.vstack([L @ v.numpy(), alpha * targets.numpy()])
    ref = scipy.linalg.lstsq(A, b)[0]
    ref_normal = np.linalg.solve(A.T @ A, A.T @ b)
    for method in ("solve", "response"):
        out = LaplacianDeformer(v, f, anchors, alpha=alpha, kind=kind, method=method)(targets)
        np.testing.assert_allclose(out.numpy(), ref, atol=1e-6)
        np.testing.assert_allclose(out.numpy(), ref_normal, atol=1e-9)


def test_rest_mesh_reproduced_on_ict(ict_rig):
    lm = ict_rig.landmarks["ibug68"]
    deformer = LaplacianDeformer(ict_rig.neutral, ict_rig.faces, lm)
    assert deformer.pinned.sum() == 0
    for method in ("solve", "response"):
        deformer.method = method
        out = deformer(ict_rig.neutral[lm])
        assert out.dtype == torch.float32 and out.shape == (ict_rig.num_vertices, 3)
        assert (out - ict_rig.neutral).abs().max() < 1e-6
        out64 = deformer(ict_rig.neutral[lm].double())
        assert out64.dtype == torch.float64
        assert (out64 - ict_rig.neutral.double()).abs().max() < 1e-10


def test_translation_and_batching_on_ict(ict_rig):
    lm = ict_rig.landmarks["ibug68"]
    S0 = ict_rig.neutral.double()
    deformer = LaplacianDeformer(S0, ict_rig.faces, lm, method="solve")
    shift = torch.tensor([0.7, -1.3, 2.1], dtype=torch.float64)
    moved = deformer(S0[lm] + shift)
    assert (moved - (S0 + shift)).abs().max() < 1e-8
    assert deformer.anchor_residual(moved, S0[lm] + shift).max() < 1e-8

    g = torch.Generator().manual_seed(1)
    targets = S0[lm] + 0.3 * torch.randn(2, 3, 68, 3, generator=g, dtype=torch.float64)
    batched = deformer(targets)
    assert batched.shape == (2, 3, ict_rig.num_vertices, 3)
    for a in range(2):
        for b in range(3):
            assert (batched[a, b] - deformer(targets[a, b])).abs().max() < 1e-10
    # the dense response path gives the same answer as the factor solve
    by_response = LaplacianDeformer(S0, ict_rig.faces, lm, method="response")(targets)
    assert (by_response - batched).abs().max() < 1e-9
    auto = LaplacianDeformer(S0, ict_rig.faces, lm)  # auto: solve for 1 item, response for 30
    assert (auto(targets[0, 0]) - batched[0, 0]).abs().max() < 1e-10
    assert (auto(targets.expand(10, 2, 3, 68, 3))[3] - batched).abs().max() < 1e-9

    # the soft anchors (alpha = 0.5) move, but towards their targets
    res = deformer.anchor_residual(batched, targets)
    assert res.shape == (2, 3, 68)
    assert 1e-3 < res.mean() < 0.5 * (targets - S0[lm]).norm(dim=-1).mean()


def test_gradcheck_float64():
    v, f = grid_mesh(5, seed=2)
    anchors = torch.tensor([0, 4, 12, 20, 24])
    g = torch.Generator().manual_seed(0)
    targets = (v[anchors] + 0.2 * torch.randn(2, 5, 3, generator=g, dtype=v.dtype))
    targets.requires_grad_(True)
    for method in ("solve", "response"):
        deformer = LaplacianDeformer(v, f, anchors, method=method, kind="cotangent")
        assert torch.autograd.gradcheck(deformer, (targets,), eps=1e-6, atol=1e-7)
    deformer = LaplacianDeformer(v, f, anchors, method="solve")
    assert torch.autograd.gradgradcheck(deformer, (targets,), eps=1e-6, atol=1e-7)
    # the solve's adjoint: <grad, dX> equals a dense solve with the normal matrix
    L = laplacian_matrix(v, f).to_dense()
    H = torch.zeros(5, 25, dtype=v.dtype)
    H[torch.arange(5), anchors] = 1
    N = L.T @ L + 0.25 * H.T @ H
    w = torch.randn(25, 3, generator=g, dtype=v.dtype)
    (grad,) = torch.autograd.grad((deformer(targets[0]) * w).sum(), targets)
    ref = 0.25 * (H @ torch.linalg.solve(N, w))
    assert (grad[0] - ref).abs().max() < 1e-10


def test_anchor_free_components_keep_rest_position():
    v, f = grid_mesh(4)
    v2, f2 = grid_mesh(3, seed=5)
    v_all = torch.cat([v, v2 + 10, torch.tensor([[-5.0, -5, -5]], dtype=v.dtype)])
    f_all = torch.cat([f, f2 + 16])
    deformer = LaplacianDeformer(v_all, f_all, anchors=[0, 5, 15])
    assert deformer.pinned.tolist() == [False] * 16 + [True] * 10
    out = deformer(v_all[[0, 5, 15]] + 1.0)
    assert torch.allclose(out[:16], v_all[:16] + 1.0, atol=1e-9)
    assert torch.equal(out[16:], v_all[16:])


def test_anchor_on_every_component_and_errors():
    v, f = grid_mesh(4)
    with pytest.raises(ValueError, match="empty"):
        LaplacianDeformer(v, f, anchors=[])
    with pytest.raises(ValueError, match="outside"):
        LaplacianDeformer(v, f, anchors=[99])
    with pytest.raises(ValueError, match="alpha"):
        LaplacianDeformer(v, f, anchors=[0], alpha=0)
    with pytest.raises(ValueError, match="integer"):
        LaplacianDeformer(v, f, anchors=torch.tensor([0.0]))
    deformer = LaplacianDeformer(v, f, anchors=[0, 3])
    with pytest.raises(ValueError, match=r"\(\.\.\., 2, 3\)"):
        deformer(torch.zeros(3, 3, dtype=v.dtype))


def test_float32_input_is_solved_in_float64(ict_rig):
    """A float32 factor would bring the rest mesh back ~1 mm off (docs/method.md)."""
    lm = ict_rig.landmarks["ibug68"]
    deformer = LaplacianDeformer(ict_rig.neutral, ict_rig.faces, lm, method="solve")
    w = torch.zeros(ict_rig.num_shapes)
    w[ict_rig.index("jawOpen")] = 1.0
    target = ict_rig(w)[lm]
    out32 = deformer(target)
    out64 = deformer(target.double())
    assert (out32.double() - out64).abs().max() < 1e-5


def test_deepcopy_and_pickle_refactor_on_demand():
    import copy
    import pickle

    v, f = grid_mesh(4)
    deformer = LaplacianDeformer(v, f, anchors=[0, 15])
    targets = v[[0, 15]] + torch.tensor([0.5, 0.0, 0.0], dtype=v.dtype)
    ref = deformer(targets)
    for clone in (copy.deepcopy(deformer), pickle.loads(pickle.dumps(deformer))):
        assert torch.equal(clone(targets), ref)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_matches_cpu():
    v, f = grid_mesh(8)
    anchors = torch.tensor([0, 7, 27, 56, 63])
    g = torch.Generator().manual_seed(0)
    targets = v[anchors] + 0.3 * torch.randn(50, 5, 3, generator=g, dtype=v.dtype)  # 150 rhs
    ref = LaplacianDeformer(v, f, anchors, method="solve")(targets)
    for method in ("solve", "response"):
        deformer = LaplacianDeformer(v, f, anchors, method=method)
        out = deformer(targets.cuda())  # the factor is rebuilt for CUDA, rhs chunked by 128
        assert out.is_cuda and (out.cpu() - ref).abs().max() < 1e-9
        on_gpu = LaplacianDeformer(v.cuda(), f.cuda(), anchors.cuda(), method=method)
        assert (on_gpu(targets.cuda()).cpu() - ref).abs().max() < 1e-9
