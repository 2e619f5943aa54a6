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

so after one ``D^T D`` (``N x N``, cached per rig and vertex subset in
:class:`torchface.core.fit.RegressionSystem`, next to :func:`~torchface.core.fit.fit_weights`
that solves it) every solve is tiny.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from torchface.core.rig import BlendshapeRig
from torchface.geometry.mesh import as_vertex_ids

__all__ = [
    "mean_square_displacement",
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

    Example:
        >>> rms_error(torch.zeros(2, 3), torch.tensor([[3.0, 4.0, 0.0], [0.0, 0.0, 0.0]]))
        tensor(3.5355)
    """
    if a.shape[-1] != 3 or b.shape[-1] != 3:
        raise ValueError(
            f"rms_error needs (..., n, 3) inputs, got {tuple(a.shape)}, {tuple(b.shape)}"
        )
    return (a - b).square().sum(-1).mean(-1).sqrt()


def mean_square_displacement(deltas: Tensor) -> Tensor:
    r"""``s^2 = ||D||_F^2 / (n N)`` of eq (9): the mean squared blendshape displacement per
    vertex, of ``deltas`` ``(N, n, 3)``; summed in float64, returned in ``deltas``' dtype.

    Example:
        >>> mean_square_displacement(torch.ones(2, 4, 3))
        tensor(3.)
    """
    N, n = deltas.shape[0], deltas.shape[1]
    return (deltas.double().square().sum() / (n * N)).to(deltas.dtype)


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

    Example:
        >>> neutral, deltas = torch.zeros(2, 3), torch.ones(1, 2, 3)
        >>> regression_objective(torch.tensor([[0.5], [1.0]]), torch.ones(2, 3), neutral, deltas,
        ...                      lam=0.1, gamma=0.0)
        tensor([0.3000, 0.1000])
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
        vertex_ids: ``(K,)`` vertex indices of the simplified mesh, or ``None`` (all vertices).

    ``forward``: ``weights`` ``(B, N)`` or ``(N,)``, ``sketch`` ``(B, V, 3)`` / ``(V, 3)`` (the
    full sketch) or, with ``vertex_ids``, ``(B, K, 3)`` -> ``(B,)`` (or a scalar). It is an
    ordinary differentiable torch expression: put it in any optimiser or pipeline. With
    ``lower >= 0`` the ``l1`` term is taken as ``sum_i w_i``, its value on the feasible set.

    Example:
        >>> from torchface.core.rig import BlendshapeRig
        >>> g = torch.Generator().manual_seed(0)
        >>> rig = BlendshapeRig(torch.randn(10, 3, generator=g), torch.randn(4, 10, 3, generator=g))
        >>> loss = ExpressionRegression(rig, lam=0.01, gamma=10.0)
        >>> w = torch.zeros(rig.num_shapes, requires_grad=True)
        >>> loss(w, rig(torch.tensor([0.5, 0.0, 0.0, 0.2]))).backward()
        >>> w.grad.shape
        torch.Size([4])
    """

    def __init__(
        self,
        rig: BlendshapeRig,
        lam: float,
        gamma: float = 0.0,
        lower: float | None = 0.0,
        upper: float | None = 1.0,
        vertex_ids=None,
    ) -> None:
        super().__init__()
        self.rig = rig
        self.lam = float(lam)
        self.gamma = float(gamma)
        self.lower = lower
        self.upper = upper
        self.vertex_ids = (
            None
            if vertex_ids is None
            else as_vertex_ids(vertex_ids, rig.num_vertices, name="vertex_ids").cpu()
        )

    def terms(self) -> tuple[Tensor, Tensor, Tensor]:
        """``S0`` ``(n, 3)``, ``D`` ``(N, n, 3)`` and ``s^2`` on the vertices used (cached on
        the rig)."""
        ids = self.vertex_ids
        key = None if ids is None else tuple(ids.tolist())

        def build():
            rig = self.rig
            neutral = rig.neutral if ids is None else rig.neutral[ids.to(rig.device)]
            deltas = rig.deltas if ids is None else rig.deltas[:, ids.to(rig.device)]
            return neutral, deltas, mean_square_displacement(deltas)

        return self.rig.cached("objective_terms", key, build)

    def select(self, sketch: Tensor) -> Tensor:
        """The sketch on the vertices used: ``(..., V|K, 3)`` -> ``(..., K, 3)``."""
        return select_sketch(self.rig, sketch, self.vertex_ids)

    def forward(self, weights: Tensor, sketch: Tensor) -> Tensor:
        """Eq (9)'s objective: ``weights (B, N)``, ``sketch (B, V|K, 3)`` -> ``(B,)``."""
        neutral, deltas, s2 = self.terms()
        return regression_objective(
            weights,
            self.select(sketch),
            neutral,
            deltas,
            self.lam,
            self.gamma,
            s2,
            nonnegative=self.lower is not None and self.lower >= 0,
        )

    def project(self, weights: Tensor) -> Tensor:
        """Clamp ``weights`` to ``[lower, upper]``."""
        return weights.clamp(min=self.lower, max=self.upper)

    def extra_repr(self) -> str:
        k = "all" if self.vertex_ids is None else self.vertex_ids.numel()
        return (
            f"lam={self.lam}, gamma={self.gamma}, lower={self.lower}, upper={self.upper}, "
            f"vertex_ids={k}"
        )


def select_sketch(rig: BlendshapeRig, sketch: Tensor, vertex_ids) -> Tensor:
    """Sketch positions on ``vertex_ids``: takes ``(..., K, 3)`` or a full ``(..., V, 3)``
    sketch."""
    if not isinstance(sketch, Tensor):
        sketch = torch.as_tensor(sketch, dtype=rig.dtype, device=rig.device)
    if sketch.ndim < 2 or sketch.shape[-1] != 3:
        raise ValueError(f"sketch must be (..., V, 3), got {tuple(sketch.shape)}")
    V = rig.num_vertices
    if vertex_ids is None:
        if sketch.shape[-2] != V:
            raise ValueError(
                f"sketch has {sketch.shape[-2]} vertices but the rig has {V} (pass "
                "vertex_ids=... for a sketch of a vertex subset; a mesh of another topology "
                "needs registration)"
            )
        return sketch
    ids = torch.as_tensor(vertex_ids, device=sketch.device).long().flatten()
    K = ids.numel()
    if sketch.shape[-2] == K:
        return sketch
    if sketch.shape[-2] == V:
        return sketch[..., ids, :]
    raise ValueError(
        f"sketch has {sketch.shape[-2]} vertices: expected {K} (one per entry of vertex_ids) "
        f"or the rig's {V}"
    )
