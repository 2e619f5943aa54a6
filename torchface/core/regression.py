r"""The regression of eq (4), (8), (9) and the error of eq (10).

With ``D`` the ``3n x N`` matrix of blendshape deltas on the ``n`` vertices used, ``D~ = S~ - S0``
the sketch deviation and ``s^2 = ||D||_F^2 / (n N)`` the rig's mean squared blendshape
displacement per vertex,

.. math::

    F(W) = \frac{\|D W - \tilde D\|^2}{n s^2} + \lambda \left(\|W\|_1 + \gamma \|W\|_2^2\right),
    \qquad \text{lower} \le W \le \text{upper}  \qquad (9)

Dividing the data term by ``n s^2`` makes ``lambda`` and ``gamma`` mean the same for a dense
mesh and a handful of landmarks, and for centimetres and millimetres.

With ``W >= 0`` the ``l1`` term is linear and (9) is the box-constrained QP

.. math::  \min\ \tfrac12 W^T Q W + q^T W,\quad
           Q = \frac{2 D^T D}{n s^2} + 2\lambda\gamma I,\quad
           q = -\frac{2 D^T \tilde D}{n s^2} + \lambda \mathbf 1

so after one ``D^T D`` (``N x N``, cached per rig and vertex subset in :class:`RegressionSystem`)
every solve is tiny.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from torchface.core.rig import BlendshapeRig

__all__ = [
    "RegressionSystem",
    "system",
    "regression_objective",
    "ExpressionRegression",
    "rms_error",
]


def rms_error(a: Tensor, b: Tensor) -> Tensor:
    r"""Eq (10): ``e_rms = sqrt((1/n) sum_v ||a_v - b_v||^2)``, in the meshes' units.

    Args:
        a, b: ``(..., n, 3)`` vertex positions (broadcastable).

    Returns:
        ``(...)`` root-mean-square vertex distance.
    """
    if a.shape[-1] != 3 or b.shape[-1] != 3:
        raise ValueError(
            f"rms_error needs (..., n, 3) inputs, got {tuple(a.shape)}, {tuple(b.shape)}"
        )
    return (a - b).square().sum(-1).mean(-1).sqrt()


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
    _basis64: Tensor | None = None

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


def system(rig: BlendshapeRig, vertices=None) -> RegressionSystem:
    """The :class:`RegressionSystem` of ``rig`` on ``vertices`` (``None``: all), cached on the rig.

    The cache key is the vertex index list, the device and the dtype; ``rig.to(...)`` clears it.
    ``D^T D`` is formed and kept in float64, since a float32 Gram of a 9,409-vertex rig loses
    digits the QP needs (its condition number is about 1e5).
    """
    if vertices is None:
        key = None
        ids = None
    else:
        ids = torch.as_tensor(vertices, device=rig.device).long().flatten()
        if ids.numel() == 0:
            raise ValueError("vertices is empty")
        if ids.min() < 0 or ids.max() >= rig.num_vertices:
            raise ValueError(f"vertices outside 0..{rig.num_vertices - 1}")
        key = tuple(ids.tolist())
    cache = rig._cache.setdefault("system", {})
    hit = cache.get(key)
    if hit is not None:
        return hit
    neutral = rig.neutral if ids is None else rig.neutral[ids]
    deltas = rig.deltas if ids is None else rig.deltas[:, ids]
    basis = deltas.reshape(rig.num_shapes, -1)
    b64 = basis.double()
    gram = b64 @ b64.T
    s2 = (b64.square().sum() / (neutral.shape[0] * rig.num_shapes)).to(rig.dtype)
    if s2 <= 0:
        raise ValueError("the rig's blendshapes do not move the vertices used (s^2 = 0)")
    sys_ = RegressionSystem(ids, neutral, basis, gram, s2)
    cache[key] = sys_
    return sys_


def regression_objective(
    weights: Tensor,
    sketch: Tensor,
    neutral: Tensor,
    deltas: Tensor,
    lam: float,
    gamma: float,
    s2: Tensor | float | None = None,
    nonnegative: bool = False,
) -> Tensor:
    r"""Eq (9)'s objective ``||D W - D~||^2 / (n s^2) + lam (||W||_1 + gamma ||W||_2^2)``.

    The pure function behind :class:`ExpressionRegression`: call it on any tensors.

    Args:
        weights: ``(..., N)``.
        sketch: ``(..., n, 3)`` sketched positions of the vertices used.
        neutral: ``(n, 3)``; ``deltas``: ``(N, n, 3)``.
        lam, gamma: ``lambda`` and ``gamma`` of eq (9).
        s2: ``s^2``; default ``||D||_F^2 / (n N)``.
        nonnegative: take ``||W||_1 = sum_i w_i`` (its value for ``W >= 0``, and smooth there,
            which first- and second-order optimisers need at the bound ``w = 0``); default
            ``sum_i |w_i|``.

    Returns:
        ``(...)`` objective values.
    """
    n, N = neutral.shape[0], deltas.shape[0]
    if s2 is None:
        s2 = deltas.square().sum() / (n * N)
    fit = weights.to(deltas.dtype) @ deltas.reshape(N, -1)
    data = (fit - (sketch - neutral).flatten(-2)).square().sum(-1) / (n * s2)
    l1 = weights.sum(-1) if nonnegative else weights.abs().sum(-1)
    return data + lam * (l1 + gamma * weights.square().sum(-1))


class ExpressionRegression(nn.Module):
    r"""Eq (9) as a module: ``forward(weights, sketch)`` is the objective ``F(W)``.

    Args:
        rig: the :class:`~torchface.core.rig.BlendshapeRig`.
        lam: ``lambda``; gamma: ``gamma`` (eq 8).
        lower, upper: the box of eq (9) (``None``: unbounded); kept for :meth:`project`.
        vertices: ``(K,)`` vertex indices of the simplified mesh, or ``None`` (all vertices).

    ``forward``: ``weights`` ``(B, N)`` or ``(N,)``, ``sketch`` ``(B, V, 3)`` / ``(V, 3)`` (the
    full sketch) or, with ``vertices``, ``(B, K, 3)`` -> ``(B,)`` (or a scalar). It is an
    ordinary differentiable torch expression: put it in any optimiser or pipeline. With
    ``lower >= 0`` the ``l1`` term is taken as ``sum_i w_i``, its value on the feasible set.

    Example:
        >>> loss = ExpressionRegression(rig, lam=0.01, gamma=10.0)       # doctest: +SKIP
        >>> w = torch.zeros(rig.num_shapes, requires_grad=True)          # doctest: +SKIP
        >>> loss(w, sketch).backward()                                    # doctest: +SKIP
    """

    def __init__(
        self,
        rig: BlendshapeRig,
        lam: float,
        gamma: float = 0.0,
        lower: float | None = 0.0,
        upper: float | None = 1.0,
        vertices=None,
    ) -> None:
        super().__init__()
        self.rig = rig
        self.lam = float(lam)
        self.gamma = float(gamma)
        self.lower = lower
        self.upper = upper
        self.vertices = None if vertices is None else torch.as_tensor(vertices).long().flatten()

    def system(self) -> RegressionSystem:
        """The rig on the vertices used, with its cached Gram matrix."""
        return system(self.rig, self.vertices)

    def select(self, sketch: Tensor) -> Tensor:
        """The sketch on the vertices used: ``(..., V|K, 3)`` -> ``(..., K, 3)``."""
        return select_sketch(self.rig, sketch, self.vertices)

    def forward(self, weights: Tensor, sketch: Tensor) -> Tensor:
        """Eq (9)'s objective: ``weights (B, N)``, ``sketch (B, V|K, 3)`` -> ``(B,)``."""
        s = self.system()
        deltas = s.basis.reshape(s.num_shapes, s.num_vertices, 3)
        return regression_objective(
            weights,
            self.select(sketch),
            s.neutral,
            deltas,
            self.lam,
            self.gamma,
            s.s2,
            nonnegative=self.lower is not None and self.lower >= 0,
        )

    def project(self, weights: Tensor) -> Tensor:
        """Clamp ``weights`` to ``[lower, upper]``."""
        return weights.clamp(min=self.lower, max=self.upper)

    def extra_repr(self) -> str:
        k = "all" if self.vertices is None else self.vertices.numel()
        return (
            f"lam={self.lam}, gamma={self.gamma}, lower={self.lower}, upper={self.upper}, "
            f"vertices={k}"
        )


def select_sketch(rig: BlendshapeRig, sketch: Tensor, vertices) -> Tensor:
    """Sketch positions on ``vertices``: takes ``(..., K, 3)`` or a full ``(..., V, 3)`` sketch."""
    if not isinstance(sketch, Tensor):
        sketch = torch.as_tensor(sketch, dtype=rig.dtype, device=rig.device)
    if sketch.ndim < 2 or sketch.shape[-1] != 3:
        raise ValueError(f"sketch must be (..., V, 3), got {tuple(sketch.shape)}")
    V = rig.num_vertices
    if vertices is None:
        if sketch.shape[-2] != V:
            raise ValueError(
                f"sketch has {sketch.shape[-2]} vertices but the rig has {V} (pass vertices=... "
                "for a sketch of a vertex subset; a mesh of another topology needs registration)"
            )
        return sketch
    ids = torch.as_tensor(vertices, device=sketch.device).long().flatten()
    K = ids.numel()
    if sketch.shape[-2] == K:
        return sketch
    if sketch.shape[-2] == V:
        return sketch[..., ids, :]
    raise ValueError(
        f"sketch has {sketch.shape[-2]} vertices: expected {K} (one per entry of vertices) "
        f"or the rig's {V}"
    )
