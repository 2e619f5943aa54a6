r"""Algorithm 1 of the paper end to end: gamma sweep, full-mesh rebuild, e_rms, best gamma.

For every gamma, eq (9) is solved on the vertices used (all of them, or a simplified mesh such
as the 68 landmarks); the full face is rebuilt from the weights (``rig(W)``, eq 1, or, as the
paper does for a simplified mesh, by Laplacian deformation of the neutral with the optimised
feature points ``S0 + D W`` at the subset as anchors, eq 12); e_rms (eq 10) against the *full*
sketch picks the gamma to suggest. On the fitted vertices e_rms can only grow with gamma, so
the full sketch is what makes the choice meaningful (DESIGN.md section 4).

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

from torchface.core.fit import DEFAULT_LAMBDA, sweep_gamma
from torchface.core.laplacian import LaplacianDeformer
from torchface.core.regression import rms_error
from torchface.core.rig import BlendshapeRig, blendshape

__all__ = ["ExpressionResult", "laplacian_deformer", "optimize_expression", "resolve_vertices"]

_REBUILDS = ("blendshape", "laplacian")


@dataclass
class ExpressionResult:
    """What Algorithm 1 found for one sketch.

    Attributes:
        gammas: ``(G,)`` the gamma values swept.
        weights: ``(G, N)`` weights of eq (9) per gamma.
        rms: ``(G,)`` e_rms (eq 10) of the rebuilt full mesh against the full sketch (rig units).
        meshes: ``(G, V, 3)`` the rebuilt full mesh per gamma.
        best_index: index of the least ``rms``; ``best_gamma``: its gamma (the suggestion).
        best_weights: ``(N,)``; ``best_mesh``: ``(V, 3)``.
        names: the rig's shape names (order of the weights).
        fit_rms: ``(G,)`` e_rms on the fitted vertices only (equal to ``rms`` on the full mesh).
        anchor_residual: ``(G,)`` RMS distance of the deformed anchors from the feature points
            (``rebuild="laplacian"``; ``None`` otherwise): alpha = 0.5 meets anchors softly.
        vertices: ``(K,)`` the simplified mesh's vertex indices, ``None`` for the full mesh.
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
    vertices: Tensor | None = None
    lam: float | None = None
    alpha: float = 0.5
    rebuild: str = "blendshape"
    units: str = "unknown"

    def dominant(self, k: int = 8, threshold: float = 1e-3) -> list[tuple[str, float]]:
        """The ``k`` largest weights of the chosen gamma above ``threshold``, as (name, weight)."""
        w = self.best_weights.detach().cpu().double().numpy()
        order = np.argsort(-w, kind="stable")
        return [(self.names[i], float(w[i])) for i in order[:k] if w[i] > threshold]

    def to_dict(self) -> dict:
        """JSON-ready summary (weights of the chosen gamma, the curve, settings)."""
        out = {
            "names": list(self.names),
            "weights": [float(x) for x in self.best_weights.detach().cpu().double()],
            "best_gamma": float(self.best_gamma),
            "best_index": int(self.best_index),
            "best_rms": float(self.rms[self.best_index]),
            "gammas": [float(x) for x in self.gammas.detach().cpu().double()],
            "rms": [float(x) for x in self.rms.detach().cpu().double()],
            "fit_rms": [float(x) for x in self.fit_rms.detach().cpu().double()],
            "units": self.units,
            "lam": None if self.lam is None else float(self.lam),
            "rebuild": self.rebuild,
            "alpha": float(self.alpha),
            "num_fitted_vertices": None if self.vertices is None else int(self.vertices.numel()),
        }
        if self.anchor_residual is not None:
            res = self.anchor_residual.detach().cpu().double()
            out["anchor_residual"] = [float(x) for x in res]
        return out


def resolve_vertices(rig: BlendshapeRig, vertices) -> Tensor | None:
    """Normalise a ``vertices`` argument: ``None``/``"all"`` -> ``None``, a landmark-set name
    (e.g. ``"ibug68"``) -> its indices, indices or a ``(V,)`` bool mask -> ``(K,)`` int64."""
    if vertices is None or (isinstance(vertices, str) and vertices == "all"):
        return None
    if isinstance(vertices, str):
        sets = rig.landmarks
        if vertices not in sets:
            raise ValueError(
                f"the rig has no landmark set {vertices!r}; it has {sorted(sets) or 'none'}"
            )
        return sets[vertices]
    ids = torch.as_tensor(np.asarray(vertices) if not isinstance(vertices, Tensor) else vertices)
    ids = ids.to(rig.device)
    if ids.dtype == torch.bool:
        if ids.shape != (rig.num_vertices,):
            raise ValueError(f"a vertex mask must be ({rig.num_vertices},), got {tuple(ids.shape)}")
        ids = ids.nonzero().flatten()
    if ids.is_floating_point():
        raise ValueError(f"vertices must be integer indices, got dtype {ids.dtype}")
    ids = ids.long().flatten()
    if ids.numel() == 0:
        raise ValueError("vertices is empty")
    if ids.min() < 0 or ids.max() >= rig.num_vertices:
        raise ValueError(f"vertices outside 0..{rig.num_vertices - 1}")
    return ids


def laplacian_deformer(
    rig: BlendshapeRig, vertices, alpha: float = 0.5, kind: str = "uniform"
) -> LaplacianDeformer:
    """The :class:`LaplacianDeformer` of the rig's neutral anchored at ``vertices``.

    Cached on the rig (``rig.to(...)`` clears it), so a gamma sweep, a second sketch or a video
    pays the factorisation once per rig + vertex subset + alpha + kind.
    """
    if rig.faces.numel() == 0:
        raise ValueError("the rig has no triangles: a Laplacian rebuild needs its faces")
    ids = resolve_vertices(rig, vertices)
    if ids is None:
        ids = torch.arange(rig.num_vertices, device=rig.device)
    key = (ids.cpu().numpy().tobytes(), float(alpha), kind, rig.dtype)
    cache = rig._cache.setdefault("laplacian_deformer", {})
    deformer = cache.get(key)
    if deformer is None:
        deformer = LaplacianDeformer(rig.neutral, rig.faces, ids, alpha=alpha, kind=kind)
        cache[key] = deformer
    return deformer


def optimize_expression(
    rig: BlendshapeRig,
    sketch: Tensor,
    *,
    vertices=None,
    gammas: Iterable[float] | Tensor = range(0, 101),
    lam: float | None = DEFAULT_LAMBDA,
    alpha: float = 0.5,
    rebuild: str = "blendshape",
    lower: float | None = 0.0,
    upper: float | None = 1.0,
    kind: str = "uniform",
) -> ExpressionResult:
    r"""Algorithm 1: the blendshape weights and full face that best explain a sketch.

    For each gamma: solve eq (9) on ``vertices`` (all if ``None``), rebuild the full mesh,
    measure e_rms (eq 10) against the full sketch; suggest the gamma of least e_rms.

    Args:
        rig: the rig (``V`` vertices, ``N`` shapes, faces needed for ``rebuild="laplacian"``).
        sketch: ``(V, 3)`` the full sketched mesh, in the rig's vertex order and units.
        vertices: the simplified mesh: ``None`` or ``"all"`` (full mesh), a landmark-set name
            of the rig (``"ibug68"``), ``(K,)`` vertex indices or a ``(V,)`` bool mask.
        gammas: gamma values (default 0, 1, ..., 100 as the paper).
        lam: ``lambda`` of eq (9); ``None`` (default): ``torchface.core.fit.default_lambda`` of
            the number of vertices fitted (0.02 on 68 landmarks, about 0.0017 on the ICT face).
        alpha: anchor weight of eq (12) (``rebuild="laplacian"``).
        rebuild: how the full face comes back from the weights fitted on ``vertices``:
            ``"blendshape"`` (``rig(W)``, eq 1) or ``"laplacian"`` (deform the neutral with the
            feature points ``S0 + D W`` at ``vertices`` as anchors, eq 12, the paper's way).
            On the full mesh (``vertices=None``) both are ``rig(W)``.
        lower, upper: the box of eq (9) (``None``: unbounded).
        kind: Laplacian for ``rebuild="laplacian"``: ``"uniform"`` (paper) or ``"cotangent"``.

    Returns:
        :class:`ExpressionResult` with per-gamma ``weights (G, N)``, ``rms (G,)``,
        ``meshes (G, V, 3)`` and the best gamma's weights and mesh.

    Raises:
        ValueError: a sketch that is not ``(V, 3)`` for the rig, an unknown ``rebuild``, bad
            vertices, empty gammas.

    Example:
        >>> rig = load_rig("../shared/data/ict-facekit/ict_face.npz")  # doctest: +SKIP
        >>> res = optimize_expression(  # doctest: +SKIP
        ...     rig, sketch, vertices="ibug68", rebuild="laplacian")
        >>> res.best_gamma, res.dominant(3)  # doctest: +SKIP
    """
    if rebuild not in _REBUILDS:
        raise ValueError(f"rebuild must be one of {_REBUILDS}, got {rebuild!r}")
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
    sketch = sketch.to(device=rig.device)
    ids = resolve_vertices(rig, vertices)
    sweep = sweep_gamma(rig, sketch, gammas, lam=lam, vertices=ids, lower=lower, upper=upper)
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
    best = int(rms.argmin())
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
        vertices=ids,
        lam=float(sweep.lam),
        alpha=float(alpha),
        rebuild=rebuild,
        units=rig.units,
    )
