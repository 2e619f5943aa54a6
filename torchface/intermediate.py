r"""The paper's intermediate model space (Yu & Liu 2014, sections III and V): optimise a sketch
drawn on a face that is not the rig's.

The artist's target face is another person, meshed differently (other topology, vertex count,
units and pose) from the source AU rig. The rig's neutral, used as a template, is registered
onto the target's neutral (:func:`torchface.registration.register`, landmark-guided non-rigid
ICP); the source AUs are transferred onto that fitted template
(:func:`torchface.transfer.transfer_blendshapes`), so the target has its own AU shapes with the
rig's topology; the target's sketch is carried into the template (it shares the target's
topology, so each template vertex takes the sketch at its correspondence on the target's
neutral); Algorithm 1 runs there (:func:`torchface.algorithm.optimize_expression`); and the
optimised expression is mapped back onto the target's own mesh through barycentric
coordinates (:func:`torchface.registration.barycentric_map`).

:class:`IntermediateSpace` keeps the one-off part (registration, transfer, maps) so that
many sketches of the same target cost only the per-sketch part; :func:`optimize_sketch` is
the one-call form.

The end of the module makes synthetic targets for tests and benchmarks
(:func:`remesh`, :func:`synthetic_target`): a new ICT identity, re-meshed to another topology by
a linear re-meshing (so a sketch can be re-meshed exactly the same way), in millimetres, with a
rigid motion.
"""

from __future__ import annotations

import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from scipy import sparse
from torch import Tensor

from torchface.registration import (
    BarycentricMap,
    RegistrationResult,
    _np,
    as_mesh_arrays,
    barycentric_map,
    check_mesh,
    register,
    similarity_transform,
)
from torchface.rig import BlendshapeRig
from torchface.transfer import transfer_blendshapes

__all__ = [
    "INTERMEDIATE_LAMBDA",
    "IntermediateSpace",
    "SketchResult",
    "optimize_sketch",
    "random_weights",
    "remesh",
    "synthetic_target",
]


#: ``lambda`` of eq (9) in the intermediate space. The template's 9,409 vertices alone would
#: call for ``default_lambda(9409)`` (about 0.0017), but the template sketch carries the
#: registration's error on top of the sketch's noise; on ``benchmarks/transfer.py`` 0.003
#: recovered the known shapes best (see ``docs/intermediate.md``).
INTERMEDIATE_LAMBDA = 0.003


@dataclass
class SketchResult:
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

    Registers the rig's neutral onto the target's neutral (unless the target already has the
    rig's topology and no landmarks are given), transfers the rig's blendshapes onto the
    registered template, and builds the maps between template and target.

    Args:
        rig: the source rig (its neutral is the template; needs faces and, for
            registration, the landmark set ``landmark_set``).
        target_neutral: the target's neutral face: ``trimesh.Trimesh``, ``(vertices, faces)``
            or a mesh file path; any units, frame, topology.
        landmarks: ``(K,)`` target vertex indices matching ``rig.landmarks[landmark_set]``
            one for one (in that order), or ``None`` when the target has the rig's topology.
        landmark_set: the rig's landmark set that ``landmarks`` follow (``"ibug68"``).
        epsilon: the transfer's mass-term weight (:func:`~torchface.transfer.transfer_blendshapes`).
        progress: progress bars (``None``: only on a terminal).
        **register_kwargs: passed to :func:`~torchface.registration.register`.

    Attributes:
        rig: the source rig; target_rig: the transferred rig (template topology, the rig's
        frame and units, float64); registration: the :class:`RegistrationResult` (``None``
        when skipped); map: the :class:`BarycentricMap` template -> target; seconds: dict of
        the one-off timings (``register``, ``transfer``, ``map``).

    Raises:
        ValueError: bad meshes (empty, non-manifold, NaN), landmarks missing where the
            topology differs, out of range, fewer than 5, or not matching the rig's set.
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
                    f"{landmark_set!r} landmarks"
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
    ) -> SketchResult:
        """Algorithm 1 for one target sketch, in the intermediate space.

        Args:
            target_sketch: the sketched expression on the target's mesh (``trimesh``,
                ``(vertices, faces)``, a path, or ``(V_target, 3)`` vertices).
            gammas: gamma values swept (default 0..100).
            lam: ``lambda`` of eq (9) (default :data:`INTERMEDIATE_LAMBDA`).
            gamma: a fixed gamma (overrides ``gammas``).
            lower, upper: the weights' box.
            trim: fraction of template vertices left out of the fit: those the sketch
                disagrees with most after a first fit (gamma 0), where the registration's
                residual sliding (lips, lids) or the sketch's own spikes would otherwise pull
                in helper shapes. Algorithm 1 then runs on the rest as on a simplified mesh,
                with e_rms measured on the whole template. 0 fits every vertex.

        Returns:
            :class:`SketchResult`.
        """
        from torchface.algorithm import optimize_expression
        from torchface.optimize import fit_weights

        t0 = time.perf_counter()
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
        tsk = self.template_sketch(sk)
        sketch_rig_frame = torch.as_tensor(self.to_template_frame(tsk))
        if gamma is not None:
            gammas = [float(gamma)]
        lam = INTERMEDIATE_LAMBDA if lam is None else float(lam)
        if not 0.0 <= trim < 1.0:
            raise ValueError(f"trim must be in [0, 1), got {trim}")
        vertices = None
        if trim > 0:
            first = fit_weights(self.target_rig, sketch_rig_frame, lam=lam, gamma=0.0,
                                lower=lower, upper=upper)
            residual = (self.target_rig(first) - sketch_rig_frame).norm(dim=-1)
            n = residual.numel()
            vertices = torch.argsort(residual)[: n - int(trim * n)].sort().values
        res = optimize_expression(self.target_rig, sketch_rig_frame, vertices=vertices,
                                  gammas=gammas, lam=lam, lower=lower, upper=upper)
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
        )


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
    gammas: Iterable[float] | Tensor = range(0, 101),
    lam: float | None = None,
    gamma: float | None = None,
    lower: float | None = 0.0,
    upper: float | None = 1.0,
    trim: float = 0.1,
    progress: bool | None = None,
    **register_kwargs,
) -> SketchResult:
    r"""Optimise a sketch on a face that is not the rig's (the intermediate model space).

    Registers the rig's neutral onto ``target_neutral`` (landmark-guided non-rigid ICP),
    transfers the rig's AUs onto it (deformation transfer), carries ``target_sketch`` into the
    template, runs Algorithm 1 there (gamma sweep, or a fixed ``gamma``) and maps the
    optimised expression back onto the target's own mesh.

    Args:
        rig: the source AU rig (needs faces; ``landmarks["ibug68"]`` when registering).
        target_neutral: the target's neutral face: ``trimesh.Trimesh``, ``(vertices, faces)``
            pair or mesh file; any units, frame and topology.
        target_sketch: the sketched expression on the target's mesh (same topology as
            ``target_neutral``): the same forms, or ``(V_target, 3)`` vertices.
        landmarks: ``(K,)`` target vertex indices matching ``rig.landmarks["ibug68"]`` one
            for one (68 for iBUG), as an annotator or a detector gives them. ``None``: the
            target must have the rig's topology and registration is skipped.
        gammas: gamma values swept (default 0..100, the paper's).
        lam: ``lambda`` of eq (9) (default :data:`INTERMEDIATE_LAMBDA`).
        gamma: a fixed gamma instead of the sweep.
        lower, upper: the weights' box (default ``[0, 1]``).
        trim: fraction of template vertices left out of the fit (see
            :meth:`IntermediateSpace.fit`).
        progress: progress bars (``None``: only on a terminal).
        **register_kwargs: passed on to :func:`~torchface.registration.register`.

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
        >>> res = optimize_sketch(rig, neutral_mesh, sketch_mesh, landmarks=ids)
        >>> res.best_gamma, res.dominant(3), res.mesh.export("optimized.obj")  # doctest: +SKIP
    """
    space = IntermediateSpace(rig, target_neutral, landmarks=landmarks, progress=progress,
                              **register_kwargs)
    return space.fit(target_sketch, gammas=gammas, lam=lam, gamma=gamma, lower=lower,
                     upper=upper, trim=trim)


# ---------------------------------------------------------------------------------------------
# synthetic targets (tests and benchmarks)
# ---------------------------------------------------------------------------------------------
def _subdivide_midpoint(faces: np.ndarray, nv: int):
    e = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    uniq, inv = np.unique(e, axis=0, return_inverse=True)
    m = nv + inv.reshape(-1, 3)
    a, b, c = faces.T
    m01, m12, m20 = m.T
    f = np.concatenate([
        np.stack([a, m01, m20], 1), np.stack([b, m12, m01], 1),
        np.stack([c, m20, m12], 1), np.stack([m01, m12, m20], 1),
    ])
    ne = len(uniq)
    rows = np.r_[np.arange(nv), nv + np.arange(ne), nv + np.arange(ne)]
    cols = np.r_[np.arange(nv), uniq[:, 0], uniq[:, 1]]
    vals = np.r_[np.ones(nv), np.full(ne, 0.5), np.full(ne, 0.5)]
    return f, sparse.csr_matrix((vals, (rows, cols)), shape=(nv + ne, nv))


def _largest_cos(p0, p1, p2):
    def cos(a, b, c):
        u, v = b - a, c - a
        den = np.maximum(np.linalg.norm(u, axis=-1) * np.linalg.norm(v, axis=-1), 1e-300)
        return (u * v).sum(-1) / den

    return np.maximum(np.maximum(cos(p0, p1, p2), cos(p1, p2, p0)), cos(p2, p0, p1))


def _decimate(vertices, faces, n_target, rng, min_angle=12.0, min_cos=0.6):
    """Random half-edge collapses of interior vertices (each removed vertex's one-ring is
    re-triangulated as a fan from one neighbour), keeping the mesh edge-manifold, the
    triangles' orientation and a minimum angle. Returns faces and the kept vertex ids."""
    nv = len(vertices)
    F = [list(t) for t in faces.tolist()]
    alive = [True] * len(F)
    vf = [set() for _ in range(nv)]
    ecount: dict = {}
    for fi, t in enumerate(F):
        for x in t:
            vf[x].add(fi)
        a, b, c = t
        for x, y in ((a, b), (b, c), (c, a)):
            k = (x, y) if x < y else (y, x)
            ecount[k] = ecount.get(k, 0) + 1
    boundary = np.zeros(nv, bool)
    for (x, y), n in ecount.items():
        if n == 1:
            boundary[x] = boundary[y] = True
    edges = set(ecount)
    removed = np.zeros(nv, bool)
    n_alive = nv
    cos_lim = np.cos(np.radians(min_angle))
    P = vertices
    for _ in range(8):
        if n_alive <= n_target:
            break
        for u in rng.permutation(nv).tolist():
            if n_alive <= n_target:
                break
            if boundary[u] or removed[u]:
                continue
            fs = list(vf[u])
            nx = {}
            for fi in fs:
                t = F[fi]
                i = t.index(u)
                nx[t[(i + 1) % 3]] = t[(i + 2) % 3]
            if len(nx) != len(fs) or len(fs) < 3:
                continue
            ring = [next(iter(nx))]
            while len(ring) <= len(fs):
                n = nx.get(ring[-1])
                if n is None or n == ring[0]:
                    break
                ring.append(n)
            if len(ring) != len(fs) or nx.get(ring[-1]) != ring[0]:
                continue
            ref = np.cross(P[ring] - P[u], P[ring[1:] + ring[:1]] - P[u]).sum(0)
            ref /= max(float(np.linalg.norm(ref)), 1e-300)
            dist = np.linalg.norm(P[ring] - P[u], axis=1)
            chosen = None
            for j in np.argsort(dist).tolist():
                v = ring[j]
                rr = ring[j:] + ring[:j]
                new_edges = [(v, w) if v < w else (w, v) for w in rr[2:-1]]
                if any(e in edges for e in new_edges):
                    continue
                a, b = np.array(rr[1:-1]), np.array(rr[2:])
                tn = np.cross(P[a] - P[v], P[b] - P[v])
                nn = tn / np.maximum(np.linalg.norm(tn, axis=1, keepdims=True), 1e-300)
                if (nn @ ref).min() < min_cos:
                    continue
                if _largest_cos(P[v][None], P[a], P[b]).max() > cos_lim:
                    continue
                chosen = (v, rr, new_edges)
                break
            if chosen is None:
                continue
            v, rr, new_edges = chosen
            for fi in fs:
                alive[fi] = False
                for x in F[fi]:
                    vf[x].discard(fi)
            for w in rr:
                edges.discard((u, w) if u < w else (w, u))
            edges.update(new_edges)
            for i in range(1, len(rr) - 1):
                F.append([v, rr[i], rr[i + 1]])
                alive.append(True)
                for x in F[-1]:
                    vf[x].add(len(F) - 1)
            removed[u] = True
            n_alive -= 1
    out = np.asarray([t for t, a in zip(F, alive, strict=True) if a], np.int64)
    keep = np.flatnonzero(~removed)
    remap = -np.ones(nv, np.int64)
    remap[keep] = np.arange(len(keep))
    return remap[out], keep


def remesh(
    vertices, faces, *, num_vertices: int, subdivisions: int = 0, seed: int = 0
) -> tuple[np.ndarray, sparse.csr_matrix]:
    """A linear re-meshing: midpoint subdivision then random decimation by half-edge
    collapses (topology and vertex count change; edge-manifoldness and orientation kept).

    Every new vertex is a fixed linear combination of the old ones (a subdivision midpoint or
    a surviving vertex), so ``S @ other_vertices`` re-meshes any other pose of the same mesh
    (a sketch) exactly the same way.

    Args:
        vertices: ``(V, 3)``; faces: ``(F, 3)``.
        num_vertices: vertex count to decimate to (fewer if the collapses run out).
        subdivisions: midpoint subdivisions first (each about quadruples the triangles).
        seed: random seed of the collapse order.

    Returns:
        ``faces`` ``(F', 3)`` int64 and ``S`` ``(V', V)`` sparse: new vertices ``= S @ vertices``.
    """
    v = _np(vertices)
    f = _np(faces, np.int64)
    rng = np.random.default_rng(seed)
    S = sparse.identity(len(v), format="csr")
    for _ in range(subdivisions):
        f, S1 = _subdivide_midpoint(f, S.shape[0])
        S = (S1 @ S).tocsr()
    f, keep = _decimate(S @ v, f, num_vertices, rng)
    return f, S[keep].tocsr()


@dataclass
class SyntheticTarget:
    """A synthetic target face made by :func:`synthetic_target` (see there)."""

    neutral: np.ndarray  # (V_t, 3) the target's neutral (target topology, frame, mm)
    faces: np.ndarray  # (F_t, 3)
    landmarks: np.ndarray  # (68,) target vertex ids of the rig's ibug68 landmarks
    identity: np.ndarray  # (V, 3) the new identity on the rig's topology (rig frame, cm)
    truth: np.ndarray  # (V, 3) the identity in the target frame: where each template
    #                    vertex should land
    remesh: sparse.csr_matrix  # (V_t, V): target vertices = remesh @ rig-topology vertices
    scale: float
    rotation: np.ndarray
    translation: np.ndarray
    coefficients: np.ndarray  # (K,) identity coefficients

    def to_target(self, rig_topology_vertices) -> np.ndarray:
        """``(..., V, 3)`` rig-topology vertices (rig frame) -> target vertices (re-meshed,
        target frame and units)."""
        x = _np(rig_topology_vertices)
        x = self.scale * x @ self.rotation.T + self.translation
        flat = np.moveaxis(x, -2, 0)
        out = self.remesh @ flat.reshape(flat.shape[0], -1)
        return np.moveaxis(out.reshape(-1, *flat.shape[1:]), 0, -2)

    def sketch(
        self,
        deltas,
        weights,
        *,
        seed: int = 0,
        noise: float = 0.05,
        twist: float = 0.3,
        twist_fraction: float = 0.05,
    ) -> np.ndarray:
        """The same person with known blendshape weights, as the known-AU benchmark makes a
        sketch (Gaussian ``noise`` per coordinate on every vertex, ``twist_fraction`` of the
        vertices offset by ``twist`` in random directions; both in the rig's units), then
        re-meshed and moved exactly like the neutral.

        Args:
            deltas: ``(N, V, 3)`` the rig's blendshape deltas (rig frame and units).
            weights: ``(N,)``.

        Returns:
            ``(V_target, 3)`` the target's sketch (target topology, frame and units).
        """
        rng = np.random.default_rng(seed)
        D, w = _np(deltas), _np(weights).reshape(-1)
        V = len(self.identity)
        x = self.identity + np.einsum("n,nvd->vd", w, D)
        x = x + noise * rng.standard_normal((V, 3))
        idx = rng.permutation(V)[: int(round(twist_fraction * V))]
        d = rng.standard_normal((len(idx), 3))
        x[idx] += twist * d / np.linalg.norm(d, axis=1, keepdims=True)
        return self.to_target(x)

    def trimesh(self, vertices=None):
        import trimesh

        return trimesh.Trimesh(self.neutral if vertices is None else vertices, self.faces,
                               process=False)


def random_weights(num_shapes: int, *, seed: int = 0, max_active: int = 6) -> np.ndarray:
    """Known-AU weights: 1..``max_active`` random shapes with weights in ``[0.2, 1]``."""
    rng = np.random.default_rng(seed)
    k = int(rng.integers(1, max_active + 1))
    w = np.zeros(num_shapes)
    w[rng.permutation(num_shapes)[:k]] = rng.uniform(0.2, 1.0, k)
    return w


def synthetic_target(
    neutral,
    faces,
    identity_modes,
    landmarks,
    *,
    seed: int = 0,
    num_vertices: int | None = None,
    subdivisions: int | None = None,
    units_scale: float = 10.0,
    rotation_deg: float = 20.0,
    translation: float = 50.0,
) -> SyntheticTarget:
    r"""A target face that is a genuinely different face and mesh from the rig.

    A new identity ``neutral + sum_k c_k identity_modes[k]`` with ``c ~ N(0, 1)``, re-meshed
    (:func:`remesh`; by default one of: no subdivision and decimation to 5-8k vertices, or one
    subdivision and decimation to 11-14k), scaled by ``units_scale`` (cm -> mm) and moved by a
    random rotation (about ``rotation_deg`` degrees) and translation. The landmarks are the
    nearest target vertices to the rig's landmark vertices (an annotator's error of up to
    half an edge).

    Args:
        neutral: ``(V, 3)`` rig neutral; faces: ``(F, 3)``; identity_modes: ``(K, V, 3)``;
        landmarks: ``(L,)`` rig landmark vertex ids.
        seed: the random seed (identity, mesh, motion).

    Returns:
        :class:`SyntheticTarget`.
    """
    from scipy.spatial import cKDTree
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    x = _np(neutral)
    modes = _np(identity_modes)
    c = rng.standard_normal(modes.shape[0])
    ident = x + np.einsum("k,kvd->vd", c, modes)
    if subdivisions is None:
        subdivisions = int(rng.integers(0, 2))
    if num_vertices is None:
        lo, hi = ((5000, 8000), (11000, 14000))[min(subdivisions, 1)]
        num_vertices = int(rng.integers(lo, hi))
    f, S = remesh(ident, faces, num_vertices=num_vertices, subdivisions=subdivisions,
                  seed=seed)
    axis = rng.standard_normal(3)
    axis /= np.linalg.norm(axis)
    R = Rotation.from_rotvec(np.radians(rotation_deg) * axis).as_matrix()
    t = rng.standard_normal(3) * translation
    truth = units_scale * ident @ R.T + t
    tv = S @ truth
    lm = _np(landmarks, np.int64)
    ids = cKDTree(tv).query(truth[lm])[1]
    return SyntheticTarget(
        neutral=tv, faces=f, landmarks=np.asarray(ids, np.int64), identity=ident, truth=truth,
        remesh=S, scale=units_scale, rotation=R, translation=t, coefficients=c,
    )
