r"""Sparse mesh Laplacians and anchored Laplacian deformation (eq 11-15).

The paper rebuilds a full face from a few optimised feature points ("anchors") by Laplacian
surface editing (Sorkine et al. 2004): keep every vertex's differential coordinate
``delta = L S0`` while pulling the anchors towards their targets,

.. math::

    E(V') = \|L V' - \delta\|^2 + \alpha^2 \sum_{k \in anchors} \|v'_k - c_k\|^2  \qquad (12)

whose minimiser solves the normal equations of ``[L; alpha H] V' = [delta; alpha C]``
(eq 14-15), ``(L^T L + alpha^2 H^T H) V' = L^T delta + alpha^2 H^T C``.

* :func:`laplacian_matrix` builds ``L`` (uniform, eq 11, or cotangent) as a torch sparse matrix.
* :class:`LaplacianDeformer` factors the normal matrix once (sparse Cholesky in float64,
  ``cholespy``) and maps batches of anchor positions to full meshes, differentiably.

Sign convention: **+1 on the diagonal** (the paper's eq 11, and the positive semi-definite
sign of the graph Laplacian). PyTorch3D's ``laplacian`` uses the opposite sign (-1 on the
diagonal, ``+1/deg`` off it); ``libigl``'s ``cotmatrix`` too (negative diagonal).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor, nn

from torchface.geometry.mesh import as_faces, as_vertex_ids

__all__ = ["LaplacianDeformer", "laplacian_matrix"]

_KINDS = ("uniform", "cotangent")


def _check_vertices(vertices) -> Tensor:
    if not isinstance(vertices, Tensor):
        vertices = torch.as_tensor(np.asarray(vertices))
    if vertices.ndim != 2 or vertices.shape[1] != 3 or vertices.shape[0] == 0:
        raise ValueError(f"vertices must be (V, 3) with V > 0, got {tuple(vertices.shape)}")
    if not vertices.is_floating_point():
        vertices = vertices.to(torch.get_default_dtype())
    return vertices


def _sparse(indices: Tensor, values: Tensor, n: int) -> Tensor:
    # indices are built here and known to be in range: skip torch's invariant checks
    return torch.sparse_coo_tensor(indices, values, (n, n), check_invariants=False).coalesce()


def _edge_weights(vertices: Tensor, faces: Tensor, kind: str) -> tuple[Tensor, Tensor]:
    """``(2, E)`` directed edges ``i -> j`` and their weights: 1 per distinct edge (uniform)
    or half the cotangent of each opposite angle, summed when coalesced (cotangent)."""
    num_v = vertices.shape[0]
    device, dtype = vertices.device, vertices.dtype
    if kind == "uniform":
        i = faces[:, [0, 1, 2]].reshape(-1)  # the three edges of each triangle
        j = faces[:, [1, 2, 0]].reshape(-1)
        ij = torch.stack([torch.cat([i, j]), torch.cat([j, i])])
        ij = ij[:, ij[0] != ij[1]]
        # an edge shared by two triangles counts once: coalesce, then reset the weights to 1
        ij = _sparse(ij, torch.ones(ij.shape[1], dtype=dtype, device=device), num_v).indices()
        w = torch.ones(ij.shape[1], dtype=dtype, device=device)
    else:
        v = vertices[faces]  # (F, 3 corners, 3)
        # corner k is opposite the edge (k+1, k+2)
        a = v[:, [1, 2, 0]] - v[:, [0, 1, 2]]
        b = v[:, [2, 0, 1]] - v[:, [0, 1, 2]]
        cross = torch.linalg.cross(a, b).norm(dim=-1)
        scale = (a * a).sum(-1).amax().clamp_min(torch.finfo(dtype).tiny)
        cot = (a * b).sum(-1) / cross.clamp_min(torch.finfo(dtype).eps * scale)  # (F, 3)
        # edge opposite corner 0 is (1, 2), etc.
        ei = faces[:, [1, 2, 0]].reshape(-1)
        ej = faces[:, [2, 0, 1]].reshape(-1)
        half = 0.5 * cot.reshape(-1)
        ij = torch.stack([torch.cat([ei, ej]), torch.cat([ej, ei])])
        w = torch.cat([half, half])
        keep = ij[0] != ij[1]
        ij, w = ij[:, keep], w[keep]
    return ij, w


def laplacian_matrix(
    vertices: Tensor, faces: Tensor, kind: str = "uniform", normalize: bool = True
) -> Tensor:
    r"""The mesh Laplacian ``L`` (eq 11) as a sparse ``(V, V)`` torch tensor.

    Uniform (the paper's umbrella operator: ``L_ij = -1/deg(i)`` on the one-ring) or cotangent
    (``L_ij = -w_ij / sum_k w_ik``, ``w_ij = (cot a_ij + cot b_ij) / 2``) weights; ``L_ii = 1``
    (the paper's sign), every row sums to zero. Boundary and isolated vertices, degenerate
    triangles and the signs of other libraries: ``docs/laplacian.md``, "The Laplacian (eq 11)".

    Args:
        vertices: ``(V, 3)`` positions (read by ``kind="cotangent"``; else dtype, device, ``V``).
        faces: ``(F, 3)`` integer triangles, 0-based.
        kind: ``"uniform"`` or ``"cotangent"``.
        normalize: divide each row by its total weight (default ``True``: every vertex weighs
            the same in eq 12); ``False``: ``deg(i)`` / ``-1`` or ``sum_k w_ik`` / ``-w_ij``.

    Returns:
        Coalesced sparse COO tensor ``(V, V)``, dtype and device of ``vertices``.

    Raises:
        ValueError: bad shapes, indices out of range, unknown ``kind``.

    Example:
        >>> v = torch.tensor([[0., 0, 0], [1, 0, 0], [0, 1, 0]])
        >>> laplacian_matrix(v, torch.tensor([[0, 1, 2]])).to_dense()[0]  # vertex 0's row
        tensor([ 1.0000, -0.5000, -0.5000])
    """
    if kind not in _KINDS:
        raise ValueError(f"kind must be one of {_KINDS}, got {kind!r}")
    vertices = _check_vertices(vertices)
    num_v = vertices.shape[0]
    device, dtype = vertices.device, vertices.dtype
    faces = as_faces(faces, num_v, device)
    ij, w = _edge_weights(vertices, faces, kind)
    adj = _sparse(ij, w, num_v)
    ij, w = adj.indices(), adj.values()
    total = torch.zeros(num_v, dtype=dtype, device=device).index_add(0, ij[0], w)
    degree = torch.zeros(num_v, dtype=torch.long, device=device).index_add(
        0, ij[0], torch.ones_like(ij[0])
    )
    diag = (degree > 0).to(dtype)  # isolated vertices: a zero row
    if normalize:
        # positive for non-degenerate triangles; the guard only keeps degenerate input finite
        safe = torch.where(total.abs() > torch.finfo(dtype).tiny, total, torch.ones_like(total))
        off = -w / safe[ij[0]]
    else:
        off = -w
        diag = total
    eye = torch.arange(num_v, device=device)
    indices = torch.cat([ij, torch.stack([eye, eye])], dim=1)
    values = torch.cat([off, diag])
    return _sparse(indices, values, num_v)


# -- sparse Cholesky ---------------------------------------------------------------------------

_CUDA_MAX_RHS = 128  # cholespy's limit on right-hand-side columns for CUDA arrays


def _cholesky_solve(solver, rhs: Tensor) -> Tensor:
    """``N^-1 rhs`` for a ``(V, M)`` float64 ``rhs`` (chunked where cholespy limits columns)."""
    rhs = rhs.detach()
    out = torch.empty_like(rhs, memory_format=torch.contiguous_format)
    step = _CUDA_MAX_RHS if rhs.is_cuda else max(rhs.shape[1], 1)
    for start in range(0, rhs.shape[1], step):
        b = rhs[:, start : start + step].contiguous()
        x = torch.empty_like(b)
        solver.solve(b, x)
        out[:, start : start + step] = x
    return out


class _CholeskySolve(torch.autograd.Function):
    """``x = N^-1 b`` with ``N`` symmetric: the adjoint is a solve with the same factor."""

    @staticmethod
    def forward(ctx, solver, rhs: Tensor) -> Tensor:  # noqa: D102
        ctx.solver = solver
        return _cholesky_solve(solver, rhs)

    @staticmethod
    def backward(ctx, grad: Tensor):  # noqa: D102
        # applying the Function again (not a raw solve) keeps higher derivatives available
        return None, _CholeskySolve.apply(ctx.solver, grad.contiguous())


def _connected_components(num_v: int, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    graph = sp.coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(num_v, num_v))
    return connected_components(graph, directed=False)[1]


class LaplacianDeformer(nn.Module):
    r"""Anchored Laplacian deformation (eq 12-15) with a factorisation kept for every call.

    Minimises eq (12), ``||L V' - L V0||^2 + alpha^2 sum_k ||v'_{a_k} - c_k||^2``, for each set
    of anchor targets, solving for the displacement ``V' - V0`` (the rest mesh stays exact) with
    one sparse Cholesky factor (``cholespy``), in float64 whatever the input dtype (a float32
    factor is too coarse on a face). Vertices of a mesh component without an anchor keep their
    rest position (:attr:`pinned`); alpha = 0.5 meets the anchors softly (:meth:`anchor_residual`).
    Differentiable in ``anchor_positions``; CUDA anchors get a factor rebuilt for their device.
    Why and how, measured: ``docs/laplacian.md``, "The deformation (eq 12-15)".

    Args:
        rest_vertices: ``(V, 3)`` rest mesh ``V0`` (e.g. the rig's neutral).
        faces: ``(F, 3)`` integer triangles.
        anchors: ``(K,)`` vertex indices of the anchors (a repeated index counts twice).
        alpha: anchor weight of eq (12) (the paper: 0.5).
        kind: Laplacian of :func:`laplacian_matrix`: ``"uniform"`` (paper) or ``"cotangent"``.
        method: ``"solve"`` (the factor at every call), ``"response"`` (the dense ``(V, K)``
            response ``R = alpha^2 N^-1 H^T``, ``V' = V0 + R (C - C0)``, built at the first
            call) or ``"auto"`` (the response once a call brings ``K`` right-hand sides, while
            it stays under :attr:`max_response_bytes`); all give the same result.

    Shape:
        ``forward(anchor_positions (..., K, 3)) -> (..., V, 3)``, dtype and device of
        ``anchor_positions``.

    Raises:
        ValueError: bad shapes, anchors out of range or empty, ``alpha <= 0``.

    Example:
        >>> v = torch.tensor([[0., 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]])
        >>> f = torch.tensor([[0, 1, 2], [1, 3, 2]])
        >>> deformer = LaplacianDeformer(v, f, anchors=[0, 3])
        >>> deformer(v[[0, 3]] + 1.0).sub(v).mean().item()  # all anchors moved by 1: translation
        1.0
    """

    rest_vertices: Tensor
    faces: Tensor
    anchors: Tensor
    pinned: Tensor
    #: ``method="auto"`` builds the dense ``(V, K)`` float64 response only below this size
    max_response_bytes: int = 256 * 2**20

    def __init__(
        self,
        rest_vertices: Tensor,
        faces: Tensor,
        anchors,
        alpha: float = 0.5,
        kind: str = "uniform",
        method: str = "auto",
    ) -> None:
        super().__init__()
        import scipy.sparse as sp

        rest = _check_vertices(rest_vertices)
        if not torch.isfinite(rest).all():
            raise ValueError("rest_vertices has NaN or Inf")
        num_v = rest.shape[0]
        faces = as_faces(faces, num_v, rest.device)
        anchors = as_vertex_ids(anchors, num_v, name="anchors", device=rest.device,
                                allow_mask=False)
        alpha = float(alpha)
        if not alpha > 0:
            raise ValueError(f"alpha must be > 0, got {alpha}")
        if method not in ("auto", "solve", "response"):
            raise ValueError(f"method must be 'auto', 'solve' or 'response', got {method!r}")
        self.alpha, self.kind, self.method = alpha, kind, method
        self.register_buffer("rest_vertices", rest)
        self.register_buffer("faces", faces)
        self.register_buffer("anchors", anchors)

        lap = laplacian_matrix(rest.detach().cpu().double(), faces.cpu(), kind=kind).coalesce()
        idx = lap.indices().numpy()
        L = sp.csr_matrix((lap.values().numpy(), (idx[0], idx[1])), shape=(num_v, num_v))
        self._laplacian = L
        a_np = anchors.cpu().numpy()
        hth = np.bincount(a_np, minlength=num_v).astype(np.float64)
        # vertices that no anchor reaches through the mesh: pin their displacement to zero
        labels = _connected_components(num_v, idx[0], idx[1])
        anchored = np.zeros(labels.max() + 1, dtype=bool)
        anchored[labels[a_np]] = True
        pinned = ~anchored[labels]
        self.register_buffer("pinned", torch.from_numpy(pinned).to(rest.device))
        normal = (L.T @ L + sp.diags(alpha**2 * hth + pinned.astype(np.float64))).tocoo()
        normal.sum_duplicates()
        self._normal = (
            torch.from_numpy(normal.row.astype(np.int32)),
            torch.from_numpy(normal.col.astype(np.int32)),
            torch.from_numpy(normal.data.astype(np.float64)),
        )
        self._solvers: dict[str, object] = {}
        self._responses: dict[str, Tensor] = {}
        self._solver(rest.device)  # factor now, so construction pays the one-off cost

    # -- properties ------------------------------------------------------------------------
    @property
    def num_vertices(self) -> int:
        return self.rest_vertices.shape[0]

    @property
    def num_anchors(self) -> int:
        return self.anchors.shape[0]

    @property
    def laplacian(self) -> Tensor:
        """The ``(V, V)`` Laplacian ``L`` (float64 sparse, CPU)."""
        c = self._laplacian.tocoo()
        ij = torch.from_numpy(np.stack([c.row, c.col]).astype(np.int64))
        return _sparse(ij, torch.from_numpy(c.data), c.shape[0])

    def extra_repr(self) -> str:
        return (
            f"vertices={self.num_vertices}, anchors={self.num_anchors}, alpha={self.alpha}, "
            f"kind={self.kind!r}, method={self.method!r}, pinned={int(self.pinned.sum())}"
        )

    def __getstate__(self):
        # a cholespy factor cannot be pickled or deep-copied: drop it, it is rebuilt on demand
        state = self.__dict__.copy()
        state["_solvers"] = {}
        return state

    # -- factor and solve ------------------------------------------------------------------
    def _solver(self, device: torch.device):
        import cholespy

        key = str(device)
        solver = self._solvers.get(key)
        if solver is None:
            rows, cols, vals = (t.to(device) for t in self._normal)
            solver = cholespy.CholeskySolverD(
                self.num_vertices, rows, cols, vals, cholespy.MatrixType.COO
            )
            self._solvers[key] = solver
        return solver

    def solve(self, rhs: Tensor) -> Tensor:
        """``N^-1 rhs`` for the normal matrix ``N = L^T L + alpha^2 H^T H`` (+ pinned rows).

        Args:
            rhs: ``(V, M)`` right-hand sides (any float dtype; solved in float64).

        Returns:
            ``(V, M)`` float64, differentiable with respect to ``rhs``.
        """
        if rhs.ndim != 2 or rhs.shape[0] != self.num_vertices:
            raise ValueError(f"rhs must be ({self.num_vertices}, M), got {tuple(rhs.shape)}")
        return _CholeskySolve.apply(self._solver(rhs.device), rhs.to(torch.float64))

    def response(self, device=None) -> Tensor:
        """The ``(V, K)`` float64 response ``R = alpha^2 N^-1 H^T``, so ``V' = V0 + R (C - C0)``.

        Column ``k`` is how the whole mesh follows a unit move of anchor ``k``. Cached per device.
        """
        device = torch.device(device) if device is not None else self.rest_vertices.device
        key = str(device)
        resp = self._responses.get(key)
        if resp is None:
            num_k = self.num_anchors
            ht = torch.zeros(self.num_vertices, num_k, dtype=torch.float64, device=device)
            ht[self.anchors.to(device), torch.arange(num_k, device=device)] = self.alpha**2
            resp = _cholesky_solve(self._solver(device), ht)
            self._responses[key] = resp
        return resp

    # -- eq (12) ---------------------------------------------------------------------------
    def forward(self, anchor_positions: Tensor) -> Tensor:
        """Deform the rest mesh so its anchors move towards ``anchor_positions``.

        Args:
            anchor_positions: ``(..., K, 3)`` anchor targets ``c_k``, in the rest mesh's units.

        Returns:
            ``(..., V, 3)`` deformed vertices ``V'``, dtype/device of ``anchor_positions``.
        """
        num_k = self.num_anchors
        if anchor_positions.ndim < 2 or anchor_positions.shape[-2:] != (num_k, 3):
            raise ValueError(
                f"anchor_positions must be (..., {num_k}, 3) for the {num_k} anchors, "
                f"got {tuple(anchor_positions.shape)}"
            )
        if not anchor_positions.is_floating_point():
            raise ValueError("anchor_positions must be a floating-point tensor")
        device, dtype = anchor_positions.device, anchor_positions.dtype
        batch = anchor_positions.shape[:-2]
        rest = self.rest_vertices.to(device=device, dtype=torch.float64)
        anchors = self.anchors.to(device)
        moves = anchor_positions.reshape(-1, num_k, 3).to(torch.float64) - rest[anchors]
        num_b = moves.shape[0]
        moves = moves.permute(1, 0, 2).reshape(num_k, num_b * 3)  # (K, B*3)
        use_response = self.method == "response" or (
            self.method == "auto"
            and (
                str(device) in self._responses
                or (num_b * 3 >= num_k and self.num_vertices * num_k * 8 <= self.max_response_bytes)
            )
        )
        if use_response:
            disp = self.response(device) @ moves
        else:
            rhs = torch.zeros(self.num_vertices, num_b * 3, dtype=torch.float64, device=device)
            rhs = rhs.index_add(0, anchors, moves * self.alpha**2)
            disp = _CholeskySolve.apply(self._solver(device), rhs)
        disp = disp.reshape(self.num_vertices, num_b, 3).permute(1, 0, 2)
        out = rest + disp
        return out.reshape(*batch, self.num_vertices, 3).to(dtype)

    def anchor_residual(self, result: Tensor, anchor_positions: Tensor) -> Tensor:
        """How far the deformed anchors are from their targets (alpha = 0.5 meets them softly).

        Args:
            result: ``(..., V, 3)`` output of :meth:`forward`.
            anchor_positions: ``(..., K, 3)`` the targets it was called with.

        Returns:
            ``(..., K)`` Euclidean distances ``||v'_{a_k} - c_k||``, in the mesh's units.
        """
        if result.shape[-2:] != (self.num_vertices, 3):
            raise ValueError(
                f"result must be (..., {self.num_vertices}, 3), got {tuple(result.shape)}"
            )
        got = result[..., self.anchors.to(result.device), :]
        return (got - anchor_positions.to(got.dtype)).norm(dim=-1)
