r"""The paper's intermediate model space (Yu & Liu 2014, sections III and V): optimise a sketch
drawn on a face that is not the rig's.

The artist's target face is another person, meshed differently (other topology, vertex count,
units and pose) from the source AU rig. The rig's neutral, used as a template, is registered
onto the target's neutral (:func:`~.registration.register`, landmark-guided non-rigid
ICP); the source AUs are transferred onto that fitted template
(:func:`~.transfer.transfer_blendshapes`), so the target has its own AU shapes with the
rig's topology; the target's sketch is carried into the template (it shares the target's
topology, so each template vertex takes the sketch at its correspondence on the target's
neutral); Algorithm 1 runs there (:func:`torchface.core.algorithm.optimize_expression`); and the
optimised expression is mapped back onto the target's own mesh through barycentric
coordinates (:func:`torchface.retarget.registration.barycentric_map`).

:class:`IntermediateSpace` keeps the one-off part (registration, transfer, maps) so that
many sketches of the same target cost only the per-sketch part; :func:`optimize_sketch` is
the one-call form.

A sketch's residual outliers are left out of the fit (:mod:`torchface.retarget.outliers`);
synthetic targets for tests and benchmarks are made in :mod:`torchface.synthetic`.
"""

from __future__ import annotations

import inspect
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from torchface.core.results import ResultMixin
from torchface.core.rig import BlendshapeRig
from torchface.retarget.outliers import fit_trimmed, trim_outliers
from torchface.retarget.registration import (
    BarycentricMap,
    RegistrationResult,
    _np,
    as_mesh_arrays,
    barycentric_map,
    check_mesh,
    register,
    similarity_transform,
)
from torchface.retarget.transfer import transfer_blendshapes

__all__ = [
    "INTERMEDIATE_LAMBDA",
    "IntermediateSpace",
    "SketchResult",
    "optimize_sketch",
    "trim_outliers",
]


#: ``lambda`` of eq (9) in the intermediate space. The template's 9,409 vertices alone would
#: call for ``default_lambda(9409)`` (about 0.0017), but the template sketch carries the
#: registration's error on top of the sketch's noise; on ``benchmarks/transfer.py`` 0.003
#: recovered the known shapes best (see ``docs/intermediate.md``).
INTERMEDIATE_LAMBDA = 0.003


@dataclass
class SketchResult(ResultMixin):
    """What :func:`optimize_sketch` returns.

    Attributes:
        weights: ``(N,)`` the best gamma's blendshape weights (order of ``names``).
        best_gamma: the suggested gamma (least ``rms``), or the fixed gamma.
        gammas: ``(G,)`` the gammas swept.
        rms: ``(G,)`` e_rms (eq 10) per gamma in the intermediate space (the rebuilt template
            against the template sketch), in the target's units.
        all_weights: ``(G, N)`` the weights per gamma.
        mesh: the optimised expression on the target's own mesh (``trimesh.Trimesh``, the
            target's vertices, faces, frame and units).
        mesh_rms: e_rms of ``mesh`` against the target sketch, over the target's vertices
            (target units).
        names: the shape names.
        template_expression: ``(V, 3)`` the optimised expression on the template (target
            frame and units); template_sketch: ``(V, 3)`` the sketch carried into the
            template (target frame).
        seconds: wall time of the per-sketch work (carry in, Algorithm 1, map back).
        lam: the ``lambda`` used (resolved from ``None`` / ``"auto"``); fit_on: where eq (9)
            was solved (``"target"`` or ``"template"``).
    """

    weights: Tensor
    best_gamma: float
    gammas: Tensor
    rms: Tensor
    all_weights: Tensor
    mesh: object
    mesh_rms: float
    names: list[str]
    template_expression: np.ndarray
    template_sketch: np.ndarray
    seconds: float = 0.0
    space: IntermediateSpace | None = field(default=None, repr=False)
    lam: float | None = None
    fit_on: str = "template"
    dict_exclude = ("mesh", "space", "template_expression", "template_sketch")

    def dominant(self, k: int = 5) -> list[tuple[str, float]]:
        """The ``k`` largest weights as ``(name, weight)`` pairs."""
        order = torch.argsort(self.weights, descending=True)[:k]
        return [(self.names[i], float(self.weights[i])) for i in order]


def _mesh_arrays(mesh, name: str) -> tuple[np.ndarray, np.ndarray]:
    v, f = as_mesh_arrays(mesh, name=name)
    check_mesh(v, f, name=name)
    return v, f


class IntermediateSpace:
    r"""The one-off part of the intermediate model space for one target face.

    Registers the rig's neutral onto the target's (unless the target has the rig's topology and
    no landmarks are given), transfers the rig's shapes onto it, maps template and target.

    Args:
        rig: the source rig (its neutral is the template; needs faces, and ``landmark_set``).
        target_neutral: ``trimesh.Trimesh``, ``(vertices, faces)`` or a mesh path; any units,
            frame, topology.
        landmarks: ``(K,)`` target vertex indices matching ``rig.landmarks[landmark_set]``
            one for one (in that order), or ``None`` when the target has the rig's topology.
        landmark_set: the rig's landmark set that ``landmarks`` follow (``"ibug68"``).
        epsilon: the transfer's mass-term weight (:func:`~.transfer.transfer_blendshapes`).
        progress: progress bars (``None``: only on a terminal).
        **register_kwargs: passed to :func:`~torchface.retarget.registration.register`.

    Attributes:
        rig, target_rig (the transferred rig: template topology, the rig's frame and units,
        float64), registration (the :class:`RegistrationResult`, ``None`` when skipped), map
        (the :class:`BarycentricMap` template -> target), seconds (a dict of one-off timings).

    Raises:
        ValueError: bad meshes (empty, non-manifold, NaN); landmarks missing (other topology),
            out of range, fewer than 5, or not matching the rig's set.
    """

    def __init__(
        self,
        rig: BlendshapeRig,
        target_neutral,
        *,
        landmarks=None,
        landmark_set: str = "ibug68",
        epsilon: float = 1e-2,
        progress: bool | None = None,
        **register_kwargs,
    ) -> None:
        if rig.faces.numel() == 0:
            raise ValueError("the rig has no triangles: the intermediate space needs them")
        self.rig = rig
        self.seconds: dict[str, float] = {}
        tv, tf = _mesh_arrays(target_neutral, "target neutral")
        self.target_vertices, self.target_faces = tv, tf
        rv = rig.neutral.detach().cpu().double().numpy()
        rf = rig.faces.cpu().numpy()
        t0 = time.perf_counter()
        same_topology = len(tv) == len(rv) and tf.shape == rf.shape and np.array_equal(tf, rf)
        if landmarks is None:
            if not same_topology:
                raise ValueError(
                    f"landmarks are needed: the target neutral has {len(tv)} vertices and "
                    f"{len(tf)} triangles, the rig {len(rv)} and {len(rf)} (other topology), "
                    f"so it must be registered; give the target vertex indices of the rig's "
                    f"{landmark_set!r} landmarks (landmarks=[...]; in the CLI --landmarks "
                    "FILE)"
                )
            # same mesh: correspondences are the identity, only the frame may differ
            self.registration = None
            s, R, t = similarity_transform(rv, tv)
            self.scale, self.rotation, self.translation = s, R, t
            self.template_target = tv.copy()  # the template on the target (target frame)
            self.map = None
        else:
            if landmark_set not in rig.landmarks:
                raise ValueError(
                    f"the rig has no landmark set {landmark_set!r} (it has "
                    f"{sorted(rig.landmarks)})"
                )
            lm = rig.landmarks[landmark_set].cpu().numpy()
            ids = _np(landmarks, np.float64).reshape(-1)
            if len(ids) != len(lm):
                raise ValueError(
                    f"{len(ids)} landmarks given but the rig's {landmark_set!r} set has "
                    f"{len(lm)}: they must match one for one"
                )
            reg = register(rv, rf, (tv, tf), template_landmarks=lm, target_landmarks=ids,
                           progress=progress, **register_kwargs)
            self.registration: RegistrationResult | None = reg
            self.scale, self.rotation, self.translation = reg.scale, reg.rotation, reg.translation
            self.template_target = reg.vertices
        self.seconds["register"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        template = self.to_template_frame(self.template_target)
        # float64: the fit in the intermediate space should not add rounding to the
        # registration's error
        self.target_rig = transfer_blendshapes(_rig64(rig), torch.as_tensor(template),
                                               epsilon=epsilon)
        self.target_rig.units = rig.units
        self.seconds["transfer"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        if self.registration is not None:
            self.map: BarycentricMap | None = barycentric_map(tv, self.template_target, rf)
        self.seconds["map"] = time.perf_counter() - t0

    # -- frames ----------------------------------------------------------------------------
    def to_template_frame(self, points) -> np.ndarray:
        """Target-frame points ``(..., 3)`` -> the rig's frame and units."""
        return ((_np(points) - self.translation) @ self.rotation) / self.scale

    def to_target_frame(self, points) -> np.ndarray:
        """Rig-frame points ``(..., 3)`` -> the target's frame and units."""
        return self.scale * _np(points) @ self.rotation.T + self.translation

    # -- carrying meshes across --------------------------------------------------------------
    def template_sketch(self, target_sketch_vertices) -> np.ndarray:
        """A target-topology sketch ``(V_target, 3)`` -> the template's vertices ``(V, 3)``
        (target frame): each template vertex moves as the sketch moves at its
        correspondence on the target's neutral (the registration to the sketch, exact here
        since neutral and sketch share the target's topology)."""
        sk = _np(target_sketch_vertices)
        if sk.shape != self.target_vertices.shape:
            raise ValueError(
                f"the target sketch must have the target neutral's topology: "
                f"{self.target_vertices.shape} vertices, got {sk.shape}"
            )
        if not np.isfinite(sk).all():
            raise ValueError("the target sketch has NaN or Inf vertex positions")
        if self.registration is None:
            return sk.copy()
        reg = self.registration
        corners = self.target_faces[reg.face_ids]
        motion = sk - self.target_vertices
        return self.template_target + np.einsum("vk,vkd->vd", reg.barycentric, motion[corners])

    def to_target_mesh(self, template_vertices) -> np.ndarray:
        """Template vertices ``(..., V, 3)`` (target frame) -> the target's own vertices."""
        if self.map is None:
            return _np(template_vertices)
        return self.map.apply(_np(template_vertices))

    def target_mesh_rig(self) -> BlendshapeRig:
        """The transferred shapes sampled on the target's own vertices: a rig with the
        target's topology (``V_target`` vertices, its faces), in the rig's frame and units
        (float64). Each target vertex moves as the registered template's surface moves at its
        correspondence (:attr:`map`, offsets kept rigid). Made once, on first use."""
        if getattr(self, "_target_mesh_rig", None) is None:
            if self.map is None:
                self._target_mesh_rig = self.target_rig
            else:
                tr = self.target_rig
                moved = self.to_target_frame(
                    (tr.neutral.unsqueeze(0) + tr.deltas).detach().cpu().numpy()
                )
                rest = self.to_target_frame(tr.neutral.detach().cpu().numpy())
                d = self.map.apply(moved, offsets=False) - self.map.apply(rest, offsets=False)
                d = (d @ self.rotation) / self.scale
                self._target_mesh_rig = BlendshapeRig(
                    torch.as_tensor(self.to_template_frame(self.target_vertices)),
                    torch.as_tensor(d), torch.as_tensor(self.target_faces), tr.names, {},
                    tr.units,
                )
        return self._target_mesh_rig

    # -- the per-sketch part -------------------------------------------------------------------
    def fit(
        self,
        target_sketch,
        *,
        gammas: Iterable[float] | Tensor = range(0, 101),
        lam: float | None = None,
        gamma: float | None = None,
        lower: float | None = 0.0,
        upper: float | None = 1.0,
        trim: float = 0.1,
        fit_on: str = "auto",
    ) -> SketchResult:
        """Algorithm 1 for one target sketch, in the intermediate space.

        Args:
            target_sketch: the sketched expression on the target's mesh (``trimesh``,
                ``(vertices, faces)``, a path, or ``(V_target, 3)`` vertices).
            gammas: gamma values swept (default 0..100).
            lam: ``lambda`` of eq (9), or ``"auto"`` (from the noise); default
                :data:`TARGET_LAMBDA` on the target's vertices, :data:`INTERMEDIATE_LAMBDA` on
                the template.
            gamma: a fixed gamma (overrides ``gammas``).
            lower, upper: the weights' box.
            trim: the largest fraction of vertices left out of the fit as outliers of the
                residual (:mod:`torchface.retarget.outliers`: what no combination of shapes
                explains; a vertex that moves with the shapes is never left out); Algorithm 1
                runs on the rest (e_rms on all), unless that costs what the shapes explain or
                leaves every weight at 0. 0 fits every vertex.
            fit_on: where eq (9) is solved: ``"target"``, the target's own vertices with the
                transferred shapes sampled there (:meth:`target_mesh_rig`: the sketch as drawn,
                never interpolated); ``"template"``, the sketch carried into the template (the
                paper's layout; on a coarser target that smooths the sketch); ``"auto"``
                (default): ``"target"`` when the target was registered, else ``"template"``.

        Returns:
            :class:`SketchResult`.
        """

        t0 = time.perf_counter()
        sk = _sketch_vertices(target_sketch)
        tsk = self.template_sketch(sk)
        if gamma is not None:
            gammas = [float(gamma)]
        if fit_on not in ("auto", "target", "template"):
            raise ValueError(f"fit_on must be 'auto', 'target' or 'template', got {fit_on!r}")
        if fit_on == "auto":
            fit_on = "target" if self.map is not None else "template"
        if fit_on == "target":
            rig = self.target_mesh_rig()
            sketch_rig_frame = torch.as_tensor(self.to_template_frame(sk))
            default = TARGET_LAMBDA
        else:
            rig = self.target_rig
            sketch_rig_frame = torch.as_tensor(self.to_template_frame(tsk))
            default = INTERMEDIATE_LAMBDA
        lam = default if lam is None else (lam if lam == "auto" else float(lam))
        res = fit_trimmed(rig, sketch_rig_frame, trim, gammas=gammas, lam=lam, lower=lower,
                           upper=upper)
        if fit_on == "target":
            mesh_vertices = self.to_target_frame(res.best_mesh.detach().cpu().numpy())
            expr = self.to_target_frame(self.target_rig(res.best_weights.to(
                self.target_rig.dtype)).detach().cpu().numpy())
        else:
            expr = self.to_target_frame(res.best_mesh.detach().cpu().numpy())
            mesh_vertices = self.to_target_mesh(expr)
        mesh_rms = float(np.sqrt(((mesh_vertices - sk) ** 2).sum(-1).mean()))
        import trimesh

        mesh = trimesh.Trimesh(mesh_vertices, self.target_faces, process=False)
        dtype = self.rig.dtype
        return SketchResult(
            weights=res.best_weights.to(dtype),
            best_gamma=float(res.best_gamma),
            gammas=res.gammas,
            rms=res.rms * self.scale,
            all_weights=res.weights.to(dtype),
            mesh=mesh,
            mesh_rms=mesh_rms,
            names=list(res.names),
            template_expression=expr,
            template_sketch=tsk,
            seconds=time.perf_counter() - t0,
            space=self,
            lam=None if res.lam is None else float(res.lam),
            fit_on=fit_on,
        )


def _sketch_vertices(target_sketch) -> np.ndarray:
    """A target sketch in any of its forms (a mesh, ``(vertices, faces)``, a path, vertices)
    -> its ``(V_target, 3)`` vertices."""
    if hasattr(target_sketch, "vertices") or isinstance(target_sketch, (str, Path)) or (
        isinstance(target_sketch, tuple) and len(target_sketch) == 2
    ):
        sk, _ = as_mesh_arrays(target_sketch, name="target sketch")
    else:
        sk = _np(target_sketch)
    if sk.ndim != 2 or sk.shape[-1] != 3:
        raise ValueError(f"the target sketch must be (V_target, 3) vertices, got {sk.shape}")
    if len(sk) == 0:
        raise ValueError("the target sketch is empty")
    return sk


#: ``lambda`` of eq (9) when fitting on the target's own vertices (``fit_on="target"``):
#: chosen from the residual (:func:`torchface.core.lam.auto_lambda`), which there carries the
#: sketch's noise and the transferred shapes' error; on coarse targets it beat any fixed value
#: (``benchmarks/rigs.py``)
TARGET_LAMBDA = "auto"


def _rig64(rig: BlendshapeRig) -> BlendshapeRig:
    if rig.dtype == torch.float64 and rig.device.type == "cpu":
        return rig
    return BlendshapeRig(
        rig.neutral.detach().cpu().double(), rig.deltas.detach().cpu().double(),
        rig.faces.cpu(), rig.names, {k: v.cpu() for k, v in rig.landmarks.items()}, rig.units,
    )


def optimize_sketch(
    rig: BlendshapeRig,
    target_neutral,
    target_sketch,
    *,
    landmarks=None,
    landmark_set: str = "ibug68",
    progress: bool | None = None,
    **options,
) -> SketchResult:
    r"""Optimise a sketch on a face that is not the rig's (the intermediate model space).

    Registers the rig's neutral onto ``target_neutral``, transfers the rig's AUs onto it,
    carries ``target_sketch`` into the template, runs Algorithm 1 there (gamma sweep, or a
    fixed ``gamma``) and maps the optimised expression back onto the target's own mesh.

    Args:
        rig: the source AU rig (needs faces; ``landmarks["ibug68"]`` when registering).
        target_neutral: the target's neutral face: ``trimesh.Trimesh``, ``(vertices, faces)``
            pair or mesh file; any units, frame and topology.
        target_sketch: the sketched expression on the target's mesh (same topology as
            ``target_neutral``): the same forms, or ``(V_target, 3)`` vertices.
        landmarks: ``(K,)`` target vertex indices matching ``rig.landmarks["ibug68"]`` one
            for one (68 for iBUG), as an annotator or a detector gives them. ``None``: the
            target must have the rig's topology and registration is skipped.
        landmark_set: the rig's landmark set that ``landmarks`` follow (default ``"ibug68"``;
            any set added with ``rig.add_landmarks(name, ids)``, 5 points or more).
        progress: progress bars (``None``: only on a terminal).
        **options: ``gammas``, ``lam``, ``gamma``, ``lower``, ``upper``, ``trim`` and ``fit_on``
            go to :meth:`IntermediateSpace.fit` (its defaults and meanings); the rest
            (``epsilon``, :func:`~.registration.register`'s) make the :class:`IntermediateSpace`.

    Returns:
        :class:`SketchResult` with ``weights (N,)``, ``best_gamma``, ``gammas (G,)``,
        ``rms (G,)`` (target units), ``mesh`` (``trimesh.Trimesh`` on the target's mesh),
        ``mesh_rms``, ``names``; ``result.space`` keeps the one-off part (its
        :meth:`IntermediateSpace.fit` optimises further sketches of the same target).

    Raises:
        ValueError: empty, non-manifold or non-finite meshes; a sketch whose vertex count
            is not the neutral's; landmarks missing (other topology), out of range, fewer than
            5, or not one per rig landmark.

    Example:
        >>> rig = load_rig("../shared/data/ict-facekit/ict_face.npz")    # doctest: +SKIP
        >>> res = optimize_sketch(rig, neutral_mesh, sketch_mesh, landmarks=ids)  # doctest: +SKIP
        >>> res.best_gamma, res.dominant(3), res.mesh.export("optimized.obj")  # doctest: +SKIP
    """
    fit_options = {k: options.pop(k) for k in _FIT_OPTIONS if k in options}
    space = IntermediateSpace(rig, target_neutral, landmarks=landmarks,
                              landmark_set=landmark_set, progress=progress, **options)
    return space.fit(target_sketch, **fit_options)


#: the keyword options of :meth:`IntermediateSpace.fit` (``gammas``, ``lam``, ...), which
#: :func:`optimize_sketch` hands to the fit; its other keywords make the space
_FIT_OPTIONS = tuple(inspect.signature(IntermediateSpace.fit).parameters)[2:]
