r"""Algorithm 1 of the paper end to end: gamma sweep, full-mesh rebuild, e_rms, best gamma.

For every gamma, eq (9) is solved on the vertices used (all of them, or a simplified mesh such
as the 68 landmarks); the full face is rebuilt from the weights (``rig(W)``, eq 1, or, as the
paper does for a simplified mesh, by Laplacian deformation of the neutral with the optimised
feature points ``S0 + D W`` at the subset as anchors, eq 12); e_rms (eq 10) against the *full*
sketch picks the gamma to suggest. On the fitted vertices e_rms can only grow with gamma, so
the full sketch is what makes the choice meaningful (``docs/method.md``, "Choosing gamma").

The suggestion is made on the weights' own face ``rig(W)`` (``suggest="weights"``, default),
not on the Laplacian rebuild (``suggest="rebuilt"``, the paper's rule): the rebuild's own error
grows with the size of the expression (the neutral's differential coordinates cannot follow a
dropped jaw or raised brows: the forehead rides up with the brow anchors), so on 68 landmarks
the paper's rule suggests a nearly neutral face for clearly expressive sketches (measured in
``docs/method.md``, "Choosing gamma"). Without a rebuild both rules are the same.

All gammas are solved as one batch (:func:`torchface.core.fit.sweep_gamma`), and the Laplacian
rebuild of the whole sweep is one call of a :class:`~torchface.core.laplacian.LaplacianDeformer`
factored once and cached on the rig for that vertex subset.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from torchface.core.fit import sweep_gamma
from torchface.core.laplacian import LaplacianDeformer
from torchface.core.regression import rms_error
from torchface.core.results import ResultMixin, jsonable
from torchface.core.rig import BlendshapeRig, blendshape
from torchface.geometry.mesh import as_vertex_ids, top_k

__all__ = [
    "ExpressionResult",
    "laplacian_deformer",
    "optimize_expression",
    "resolve_vertex_ids",
]

_REBUILDS = ("blendshape", "laplacian")
_SUGGEST = ("weights", "rebuilt")


@dataclass
class ExpressionResult(ResultMixin):
    """What Algorithm 1 found for one sketch.

    Attributes:
        gammas: ``(G,)`` the gamma values swept.
        weights: ``(G, N)`` weights of eq (9) per gamma.
        rms: ``(G,)`` e_rms (eq 10) of the rebuilt full mesh against the full sketch (rig units).
        meshes: ``(G, V, 3)`` the rebuilt full mesh per gamma.
        weights_rms: ``(G,)`` e_rms of the weights' own face ``rig(W)`` against the full
            sketch (equal to ``rms`` without a Laplacian rebuild).
        best_index: index of the suggested gamma, the least ``weights_rms`` (``suggest=
            "weights"``) or the least ``rms`` (``"rebuilt"``); ``best_gamma``: its gamma.
        best_weights: ``(N,)``; ``best_mesh``: ``(V, 3)``.
        names: the rig's shape names (order of the weights).
        fit_rms: ``(G,)`` e_rms on the fitted vertices only (equal to ``rms`` on the full mesh).
        anchor_residual: ``(G,)`` RMS distance of the deformed anchors from the feature points
            (``rebuild="laplacian"``; ``None`` otherwise): alpha = 0.5 meets anchors softly.
        vertex_ids: ``(K,)`` the simplified mesh's vertex indices, ``None`` for the full mesh.
        lam, alpha, rebuild, units: the settings used (``lam`` resolved from ``None``) and the
            rig's length unit.
    """

    gammas: Tensor
    weights: Tensor
    rms: Tensor
    meshes: Tensor
    best_index: int
    best_gamma: float
    best_weights: Tensor
    best_mesh: Tensor
    names: list[str]
    fit_rms: Tensor
    anchor_residual: Tensor | None = None
    vertex_ids: Tensor | None = None
    lam: float | None = None
    alpha: float = 0.5
    rebuild: str = "blendshape"
    units: str = "unknown"
    weights_rms: Tensor | None = None
    suggest: str = "weights"

    def dominant(self, k: int = 8, threshold: float = 1e-3) -> list[tuple[str, float]]:
        """The ``k`` largest weights of the chosen gamma above ``threshold``, as (name, weight)."""
        w = self.best_weights
        return [(self.names[i], float(w[i])) for i in top_k(w, k, threshold)]

    def to_dict(self) -> dict:
        """JSON-safe summary, what ``torchface fit`` writes to ``result.json``: ``weights``
        are the chosen gamma's ``(N,)`` (the per-gamma ``(G, N)`` and the meshes are left out),
        with the curve (``gammas``, ``rms``, ``fit_rms``, ``anchor_residual``) and settings."""
        out = {
            "names": list(self.names),
            "weights": self.best_weights,
            "best_gamma": self.best_gamma,
            "best_index": self.best_index,
            "best_rms": self.rms[self.best_index],
            "gammas": self.gammas,
            "rms": self.rms,
            "fit_rms": self.fit_rms,
            "weights_rms": self.weights_rms,
            "suggest": self.suggest,
            "units": self.units,
            "lam": self.lam,
            "rebuild": self.rebuild,
            "alpha": self.alpha,
            # the full mesh is fitted when no subset is given
            "num_fitted_vertices": int(self.best_mesh.shape[-2]) if self.vertex_ids is None
            else self.vertex_ids.numel(),
        }
        if self.anchor_residual is not None:
            out["anchor_residual"] = self.anchor_residual
        return jsonable(out)


def resolve_vertex_ids(rig: BlendshapeRig, vertex_ids) -> Tensor | None:
    """Normalise a ``vertex_ids`` argument: ``None``/``"all"`` -> ``None``, a landmark-set
    name (e.g. ``"ibug68"``) -> its indices, indices or a ``(V,)`` bool mask -> ``(K,)`` int64.

    Example:
        >>> rig = BlendshapeRig(torch.zeros(4, 3), torch.ones(1, 4, 3), landmarks={"lm": [1, 3]})
        >>> resolve_vertex_ids(rig, "lm"), resolve_vertex_ids(rig, "all")
        (tensor([1, 3]), None)
    """
    if vertex_ids is None or (isinstance(vertex_ids, str) and vertex_ids == "all"):
        return None
    if isinstance(vertex_ids, str):
        sets = rig.landmarks
        if vertex_ids not in sets:
            raise ValueError(
                f"the rig has no landmark set {vertex_ids!r}; it has {sorted(sets) or 'none'}"
            )
        return sets[vertex_ids]
    return as_vertex_ids(vertex_ids, rig.num_vertices, device=rig.device)


def laplacian_deformer(
    rig: BlendshapeRig, vertex_ids, alpha: float = 0.5, kind: str = "uniform"
) -> LaplacianDeformer:
    """The :class:`LaplacianDeformer` of the rig's neutral anchored at ``vertex_ids``.

    Cached on the rig (``rig.to(...)`` clears it), so a gamma sweep, a second sketch or a video
    pays the factorisation once per rig + vertex subset + alpha + kind.
    """
    if rig.faces.numel() == 0:
        raise ValueError("the rig has no triangles: a Laplacian rebuild needs its faces")
    ids = resolve_vertex_ids(rig, vertex_ids)
    if ids is None:
        ids = torch.arange(rig.num_vertices, device=rig.device)
    key = (ids.cpu().numpy().tobytes(), float(alpha), kind, rig.dtype)
    return rig.cached(
        "laplacian_deformer",
        key,
        lambda: LaplacianDeformer(rig.neutral, rig.faces, ids, alpha=alpha, kind=kind),
    )


def _full_sketch(rig: BlendshapeRig, sketch) -> Tensor:
    """The sketch as a finite ``(V, 3)`` tensor on the rig's device (e_rms needs all of it)."""
    if not isinstance(sketch, Tensor):
        sketch = torch.as_tensor(np.asarray(sketch), dtype=rig.dtype, device=rig.device)
    if sketch.shape != (rig.num_vertices, 3):
        raise ValueError(
            f"sketch must be the full mesh ({rig.num_vertices}, 3) in the rig's vertex order "
            f"(e_rms is measured on all of it), got {tuple(sketch.shape)}; a mesh of another "
            "topology needs registration (torchface.retarget.intermediate.optimize_sketch)"
        )
    if not torch.isfinite(sketch).all():
        raise ValueError("sketch has NaN or Inf vertex positions")
    return sketch.to(device=rig.device)


def optimize_expression(
    rig: BlendshapeRig,
    sketch: Tensor,
    *,
    vertex_ids=None,
    gammas: Iterable[float] | Tensor = range(0, 101),
    lam: float | None = None,
    alpha: float = 0.5,
    rebuild: str = "blendshape",
    lower: float | None = 0.0,
    upper: float | None = 1.0,
    kind: str = "uniform",
    suggest: str = "weights",
) -> ExpressionResult:
    r"""Algorithm 1: the blendshape weights and full face that best explain a sketch.

    For each gamma: solve eq (9) on ``vertex_ids`` (all if ``None``), rebuild the full mesh,
    measure e_rms (eq 10) against the full sketch; suggest the gamma of least e_rms.

    Args:
        rig: the rig (``V`` vertices, ``N`` shapes, faces needed for ``rebuild="laplacian"``).
        sketch: ``(V, 3)`` the full sketched mesh, in the rig's vertex order and units.
        vertex_ids: the simplified mesh: ``None`` or ``"all"`` (full mesh), a landmark-set name
            of the rig (``"ibug68"``), ``(K,)`` vertex indices or a ``(V,)`` bool mask.
        gammas: gamma values (default 0, 1, ..., 100 as the paper).
        lam: ``lambda`` of eq (9); ``None`` (default): ``torchface.core.fit.default_lambda`` of
            the number of vertices fitted (0.02 on 68 landmarks, about 0.0017 on the ICT face).
        alpha: anchor weight of eq (12) (``rebuild="laplacian"``).
        rebuild: how the full face comes back from the weights fitted on ``vertex_ids``:
            ``"blendshape"`` (``rig(W)``, eq 1) or ``"laplacian"`` (deform the neutral with the
            feature points ``S0 + D W`` at ``vertex_ids`` as anchors, eq 12, the paper's way).
            On the full mesh (``vertex_ids=None``) both are ``rig(W)``.
        lower, upper: the box of eq (9) (``None``: unbounded).
        kind: Laplacian for ``rebuild="laplacian"``: ``"uniform"`` (paper) or ``"cotangent"``.
        suggest: which e_rms picks the gamma: ``"weights"`` (of ``rig(W)``, default) or
            ``"rebuilt"`` (of the rebuilt mesh, the paper's rule; see the module docstring).

    Returns:
        :class:`ExpressionResult` with per-gamma ``weights (G, N)``, ``rms (G,)``,
        ``meshes (G, V, 3)`` and the best gamma's weights and mesh.

    Raises:
        ValueError: a sketch that is not ``(V, 3)`` for the rig, an unknown ``rebuild`` or
            ``suggest``, bad vertex ids, empty, NaN or Inf gammas, NaN/Inf ``lam`` or bounds.

    Example:
        >>> g = torch.Generator().manual_seed(0)
        >>> v = torch.rand(30, 3, generator=g)
        >>> faces = torch.tensor([[i, i + 1, i + 2] for i in range(28)])
        >>> rig = BlendshapeRig(v, 0.1 * torch.randn(3, 30, 3, generator=g), faces,
        ...                     names=["a", "b", "c"], landmarks={"lm": list(range(0, 30, 3))})
        >>> sketch = rig(torch.tensor([0.7, 0.0, 0.2]))
        >>> res = optimize_expression(rig, sketch, vertex_ids="lm", rebuild="laplacian",
        ...                           gammas=range(0, 101, 10))
        >>> res.meshes.shape, res.best_index == int(res.weights_rms.argmin())
        (torch.Size([11, 30, 3]), True)
        >>> [name for name, _ in res.dominant(2)]
        ['a', 'c']
    """
    if rebuild not in _REBUILDS:
        raise ValueError(f"rebuild must be one of {_REBUILDS}, got {rebuild!r}")
    if suggest not in _SUGGEST:
        raise ValueError(f"suggest must be one of {_SUGGEST}, got {suggest!r}")
    sketch = _full_sketch(rig, sketch)
    ids = resolve_vertex_ids(rig, vertex_ids)
    sweep = sweep_gamma(rig, sketch, gammas, lam=lam, vertex_ids=ids, lower=lower, upper=upper)
    weights = sweep.weights  # (G, N)
    dtype = weights.dtype
    residual = None
    if ids is not None and rebuild == "laplacian":
        deformer = laplacian_deformer(rig, ids, alpha=alpha, kind=kind)
        features = blendshape(rig.neutral[ids], rig.deltas[:, ids], weights)  # (G, K, 3)
        meshes = deformer(features.to(dtype))
        residual = rms_error(meshes[:, ids], features)
    else:
        rebuild = "blendshape" if ids is None else rebuild
        meshes = rig(weights).to(dtype)
    rms = rms_error(meshes, sketch.to(dtype))
    weights_rms = rms if residual is None else rms_error(rig(weights).to(dtype), sketch.to(dtype))
    best = int((weights_rms if suggest == "weights" else rms).argmin())
    return ExpressionResult(
        gammas=sweep.gammas,
        weights=weights,
        rms=rms,
        meshes=meshes,
        best_index=best,
        best_gamma=float(sweep.gammas[best]),
        best_weights=weights[best],
        best_mesh=meshes[best],
        names=list(rig.names),
        fit_rms=sweep.rms,
        anchor_residual=residual,
        vertex_ids=ids,
        lam=float(sweep.lam),
        alpha=float(alpha),
        rebuild=rebuild,
        units=rig.units,
        weights_rms=weights_rms,
        suggest=suggest,
    )
