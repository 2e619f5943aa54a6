r"""Landmark-guided non-rigid registration of a template face onto a target face.

The first half of the paper's intermediate model space (Yu & Liu 2014, section III): a
template with the source rig's topology is fitted to the target's neutral face, so that the
target gets a mesh in one-to-one correspondence with the rig. :func:`register` is optimal-step
non-rigid ICP (Amberg, Romdhani & Vetter, CVPR 2007): one affine transform ``X_v`` (4 x 3) per
template vertex, energy

.. math::
    E(X) = \alpha^2 \|(M \otimes G) X\|^2 + \|W (D X - U)\|^2 + \beta^2 \|D_L X - U_L\|^2

(``M`` the node-arc incidence matrix of the template's edges, ``G = diag(1, 1, 1, g)`` with
``g`` the ``translation_weight``, ``D`` the template vertices in homogeneous form, ``U`` their
closest points on the target, ``W`` the match weights -- 0 for rejected matches -- and ``D_L``,
``U_L`` the landmarks), minimised for a decreasing stiffness ``alpha``, each step one sparse
Cholesky solve. The pre-alignment (:func:`torchface.geometry.alignment.similarity_transform`),
the closest points (:func:`torchface.geometry.closest.closest_points`) and the map back
(:mod:`torchface.retarget.barycentric`) are re-exported here. Plain arrays in (numpy or torch,
``float64`` inside), numpy arrays out.

Our own NRICP rather than ``trimesh.registration.nricp_amberg`` (the same energy), for speed:
one sparse Cholesky factor per stiffness, reused by the step's later iterations as a
conjugate-gradient preconditioner, and a k-d tree + vectorised point-triangle match search
(``docs/intermediate.md``, "Measured" and "Choices and why").
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
from scipy import sparse
from tqdm.auto import tqdm

from torchface.core.results import ResultMixin
from torchface.geometry.alignment import similarity_transform
from torchface.geometry.closest import MeshQuery, closest_on_segments, closest_points
from torchface.geometry.mesh import to_numpy, unique_edges, vertex_id_array, vertex_normals
from torchface.retarget.barycentric import BarycentricMap, barycentric_map
from torchface.retarget.linalg import cholesky_factor, cholesky_solve, pcg
from torchface.retarget.meshes import as_mesh_arrays, check_mesh

__all__ = [
    "BarycentricMap",
    "RegistrationResult",
    "as_mesh_arrays",
    "barycentric_map",
    "check_mesh",
    "closest_points",
    "register",
    "similarity_transform",
]

_np = to_numpy  # the retarget modules' short name for it

DEFAULT_STIFFNESS = (50.0, 10.0, 3.0, 1.0, 0.5)

@dataclass
class RegistrationResult(ResultMixin):
    """What :func:`register` returns.

    Attributes:
        vertices: ``(V, 3)`` the template deformed onto the target, in the target's frame and
            units (same topology as the template).
        faces: ``(F, 3)`` the template's triangles.
        scale, rotation, translation: the landmark similarity that pre-aligned the template:
            ``target ~ scale * template @ rotation.T + translation``.
        face_ids, barycentric: ``(V,)`` and ``(V, 3)``: each registered template vertex's
            closest point on the target (target triangle + barycentric coordinates): the
            template -> target correspondences.
        distance: ``(V,)`` template vertex to target surface distance (target units).
        valid: ``(V,)`` bool, matches kept in the last ICP step (not on the target's border,
            normals agreeing, not too far).
        landmark_error: ``(K,)`` distance between registered template landmarks and the
            target landmarks (target units).
        iterations: ICP iterations run; seconds: wall time; history: one dict per
            iteration (stiffness, landmark weight, step, share of valid matches, distance).

    ``to_dict()`` gives every field as JSON-safe lists and numbers.
    """

    vertices: np.ndarray
    faces: np.ndarray
    scale: float
    rotation: np.ndarray
    translation: np.ndarray
    face_ids: np.ndarray
    barycentric: np.ndarray
    distance: np.ndarray
    valid: np.ndarray
    landmark_error: np.ndarray
    iterations: int = 0
    seconds: float = 0.0
    history: list = field(default_factory=list)

    def to_template_frame(self, points):
        """Map ``(..., 3)`` points of the target frame into the template's frame and units
        (the inverse of the pre-alignment similarity)."""
        p = _np(points)
        return ((p - self.translation) @ self.rotation) / self.scale

    def to_target_frame(self, points):
        """Map ``(..., 3)`` points of the template's frame into the target's frame."""
        p = _np(points)
        return self.scale * p @ self.rotation.T + self.translation

    def surface_error(self, percentile: float = 95.0) -> tuple[float, float]:
        """``(mean, percentile)`` of the template-to-target-surface distance over all
        template vertices (target units)."""
        return float(self.distance.mean()), float(np.percentile(self.distance, percentile))


def register(
    template_vertices,
    template_faces,
    target_mesh,
    *,
    template_landmarks,
    target_landmarks,
    stiffness=DEFAULT_STIFFNESS,
    landmark_weight: float = 10.0,
    iterations_per_step: int = 3,
    translation_weight: float = 1.0,
    max_normal_angle: float = 60.0,
    max_distance: float | None = None,
    min_threshold: float = 0.1,
    reject_boundary: bool = True,
    match_boundary: bool = False,
    reuse_factor: bool = True,
    progress: bool | None = None,
) -> RegistrationResult:
    r"""Landmark-guided non-rigid ICP of a template onto a target mesh (Amberg et al. 2007).

    A similarity from the template landmarks to the target's (Umeyama) brings the template
    into the target's frame and units; then, for each stiffness ``alpha`` of the schedule, a
    few ICP iterations: closest points on the target, bad matches dropped, the per-vertex
    affines solved in one sparse Cholesky solve. The options are explained at length in
    ``docs/intermediate.md`` ("Registration options").

    Args:
        template_vertices: ``(V, 3)`` template (e.g. a rig's neutral), any units.
        template_faces: ``(F, 3)`` its triangles.
        target_mesh: the target face: a ``trimesh.Trimesh``, a ``(vertices, faces)`` pair or
            a mesh file path; any units, frame and topology. Must be edge-manifold.
        template_landmarks: ``(K,)`` template vertex indices, ``K >= 5``.
        target_landmarks: ``(K,)`` target vertex indices matching ``template_landmarks`` one
            for one, or ``(K, 3)`` target-frame positions.
        stiffness: decreasing ``alpha`` schedule (unit-free: the template is scaled to unit
            size inside).
        landmark_weight: ``beta`` at the first step; it falls with ``alpha`` to a tenth.
        iterations_per_step: ICP iterations per stiffness.
        translation_weight: ``g`` of ``G``, the translation's weight in each affine.
        max_normal_angle: degrees; matches whose normals differ more are dropped.
        max_distance: matches farther than this (target units) are dropped; default: five
            times the iteration's median match distance, at least ``min_threshold``.
        min_threshold: the least default distance threshold, a fraction of the aligned
            template's RMS radius.
        reject_boundary: drop matches on the target's border.
        match_boundary: match the template's border to the target's border (for targets cut
            like the template).
        reuse_factor: factor once per stiffness, later iterations by preconditioned CG.
        progress: show a progress bar (``None``: only on a terminal).

    Returns:
        A :class:`RegistrationResult` (registered vertices in the target frame, the
        similarity, the correspondences and the errors).

    Raises:
        ValueError: empty, non-manifold or non-finite meshes; fewer than 5 landmarks;
            landmark indices out of range; landmark lists of different lengths.

    Example:
        >>> res = register(rig.neutral, rig.faces, target,  # doctest: +SKIP
        ...                template_landmarks=rig.landmarks["ibug68"], target_landmarks=ids)
        >>> res.vertices.shape, res.surface_error()  # doctest: +SKIP
    """
    t0 = time.perf_counter()
    tv, tf, gv, gf, t_ids, target_lm = _inputs(
        template_vertices, template_faces, target_mesh, template_landmarks, target_landmarks
    )
    s, R, t, x0, center, size = _prealign(tv, t_ids, target_lm)
    x0n = (x0 - center) / size
    target_n = (gv - center) / size
    query = MeshQuery(target_n, gf)
    system = _NricpSystem(x0n, tf, t_ids, (target_lm - center) / size, translation_weight)
    matcher = _Matcher(
        query, gf, tv, tf, target_n, match_boundary, reject_boundary,
        math.cos(math.radians(max_normal_angle)),
        min_threshold,
        None if max_distance is None else max_distance / size,
    )
    cur, valid, history = _icp(system, matcher, x0n, stiffness, landmark_weight,
                               iterations_per_step, reuse_factor, progress, size)
    fid, bary, closest, dist = query.query(cur, k=8)
    verts = cur * size + center
    return RegistrationResult(
        vertices=verts,
        faces=tf,
        scale=s,
        rotation=R,
        translation=t,
        face_ids=fid,
        barycentric=bary,
        distance=dist * size,
        valid=valid,
        landmark_error=np.linalg.norm(verts[t_ids] - target_lm, axis=1),
        iterations=len(history),
        seconds=time.perf_counter() - t0,
        history=history,
    )


def _prealign(tv, t_ids, target_lm):
    """The landmark similarity ``(s, R, t)``, the template it aligns ``x0`` and that template's
    center and RMS radius: registration runs in the target's frame with lengths divided by
    that size, so that the stiffness schedule is unit-free."""
    s, R, t = similarity_transform(tv[t_ids], target_lm)
    x0 = s * tv @ R.T + t
    center = x0.mean(0)
    size = float(np.sqrt(((x0 - center) ** 2).sum(1).mean()))
    return s, R, t, x0, center, size


def _icp(system, matcher, x0n, stiffness, landmark_weight, iterations_per_step, reuse_factor,
         progress, size):
    """The stiffness schedule: per stiffness, a few match-and-solve iterations. Returns the
    registered template (normalised frame), the last matches kept and the history."""
    X = np.tile(np.vstack([np.eye(3), np.zeros((1, 3))]), (len(x0n), 1))
    cur = x0n.copy()
    alphas = list(stiffness)
    betas = landmark_weight * np.geomspace(1.0, 0.1, len(alphas)) if alphas else []
    history = []
    bar = tqdm(total=len(alphas) * iterations_per_step, desc="register",
               disable=None if progress is None else not progress, leave=False)
    valid = np.ones(len(x0n), bool)
    for alpha, beta in zip(alphas, betas, strict=True):
        solver = None
        for _ in range(iterations_per_step):
            closest, dist, valid = matcher(cur)
            A, rhs = system.normal_equations(alpha, beta, closest, valid.astype(np.float64))
            if solver is None or not reuse_factor:
                solver = cholesky_factor(A)
                X = cholesky_solve(solver, rhs)
            else:
                # same stiffness, a few matches changed: the factor of this step's first
                # matrix preconditions conjugate gradients, warm-started from the last X
                X = pcg(A, rhs, X, lambda r, s=solver: cholesky_solve(s, r))
            new = system.D @ X
            step = float(np.sqrt(((new - cur) ** 2).sum(1).mean())) * size
            cur = new
            history.append({"alpha": alpha, "beta": float(beta), "step": step,
                            "valid": float(valid.mean()),
                            "distance": float(dist[valid].mean()) * size if valid.any() else 0.0})
            bar.update(1)
    bar.close()
    return cur, valid, history


def _inputs(template_vertices, template_faces, target_mesh, template_landmarks,
            target_landmarks):
    """The two meshes as checked arrays, the template landmark ids and the target landmark
    positions (given as target vertex ids or as ``(K, 3)`` positions)."""
    tv, tf = as_mesh_arrays(template_vertices, template_faces, name="template")
    check_mesh(tv, tf, name="template")
    gv, gf = as_mesh_arrays(target_mesh, name="target mesh")
    check_mesh(gv, gf, name="target mesh")
    t_ids = vertex_id_array(template_landmarks, len(tv), name="template_landmarks",
                            mesh_name="template")
    tl = to_numpy(target_landmarks)
    if tl.ndim == 2 and tl.shape[1] == 3 and tl.dtype.kind == "f" and not np.all(
        tl == np.round(tl)
    ):
        if not np.isfinite(tl).all():
            raise ValueError("target_landmarks contain NaN or Inf")
        target_lm = tl
    else:
        g_ids = vertex_id_array(target_landmarks, len(gv), name="target_landmarks",
                                mesh_name="target mesh")
        target_lm = gv[g_ids]
    if len(t_ids) != len(target_lm):
        raise ValueError(
            f"{len(t_ids)} template landmarks but {len(target_lm)} target landmarks: they must "
            "match one for one"
        )
    if len(t_ids) < 5:
        raise ValueError(f"registration needs at least 5 landmarks, got {len(t_ids)}")
    return tv, tf, gv, gf, t_ids, target_lm


class _NricpSystem:
    """The sparse normal equations of one NRICP step, with the parts that stay fixed over
    the whole registration (stiffness term, homogeneous template, landmark term) built once."""

    def __init__(self, x0n, faces, landmark_ids, landmarks, translation_weight):
        nv = len(x0n)
        edges = unique_edges(faces)
        ne = len(edges)
        M = sparse.coo_matrix(
            (np.r_[np.ones(ne), -np.ones(ne)], (np.r_[np.arange(ne), np.arange(ne)],
                                               np.r_[edges[:, 0], edges[:, 1]])),
            shape=(ne, nv),
        ).tocsr()
        MtM = (M.T @ M).tocsr()
        G2 = sparse.diags([1.0, 1.0, 1.0, translation_weight**2])
        self.stiff_base = sparse.kron(MtM, G2, format="csr")
        Dh = np.concatenate([x0n, np.ones((nv, 1))], 1)  # homogeneous template
        rows = np.repeat(np.arange(nv), 4)
        self.D = sparse.csr_matrix((Dh.reshape(-1), (rows, np.arange(4 * nv))),
                                   shape=(nv, 4 * nv))
        DL = self.D[landmark_ids]
        self.DtD_blocks = np.einsum("vi,vj->vij", Dh, Dh)  # (V, 4, 4)
        block_rows = (4 * np.arange(nv))[:, None, None] + np.arange(4)[None, :, None]
        block_cols = (4 * np.arange(nv))[:, None, None] + np.arange(4)[None, None, :]
        self.block_rows = np.broadcast_to(block_rows, (nv, 4, 4)).reshape(-1)
        self.block_cols = np.broadcast_to(block_cols, (nv, 4, 4)).reshape(-1)
        self.LtL = (DL.T @ DL).tocsr()
        self.LtU = DL.T @ landmarks
        self.n = 4 * nv

    def normal_equations(self, alpha, beta, closest, w2):
        """``A X = rhs`` of eq (E) for stiffness ``alpha``, landmark weight ``beta``, the
        matches ``closest`` ``(V, 3)`` and their weights ``w2`` ``(V,)``."""
        A = (alpha**2 * self.stiff_base + sparse.coo_matrix(
            ((self.DtD_blocks * w2[:, None, None]).reshape(-1), (self.block_rows, self.block_cols)),
            shape=(self.n, self.n),
        ) + beta**2 * self.LtL).tocsr()
        rhs = self.D.T @ (closest * w2[:, None]) + beta**2 * self.LtU
        return A, rhs


class _Matcher:
    """The matches of one ICP iteration: closest points on the target, rim to rim where
    asked, those with disagreeing normals, on the target's border or too far dropped."""

    def __init__(self, query, target_faces, template_vertices, template_faces, target_n,
                 match_boundary, reject_boundary, cos_max, min_threshold, max_distance):
        self.query, self.gf, self.tf = query, target_faces, template_faces
        self.reject_boundary, self.cos_max = reject_boundary, cos_max
        self.min_threshold, self.max_distance = min_threshold, max_distance
        self.rim = np.zeros(0, np.int64)
        if match_boundary:
            self.rim = np.flatnonzero(MeshQuery(template_vertices, template_faces).boundary_vertex)
            segs = np.asarray(sorted(query.boundary_edges), np.int64).reshape(-1, 2)
            self.rim_a, self.rim_b = target_n[segs[:, 0]], target_n[segs[:, 1]]
            if not len(segs):
                self.rim = self.rim[:0]

    def __call__(self, cur):
        fid, bary, closest, dist = self.query.query(cur, k=3)
        nrm = vertex_normals(cur, self.tf)
        tn = np.einsum("qk,qkd->qd", bary, self.query.vertex_normals[self.gf[fid]])
        tn /= np.maximum(np.linalg.norm(tn, axis=1, keepdims=True), 1e-300)
        valid = (nrm * tn).sum(1) > self.cos_max
        if self.reject_boundary:
            valid &= ~self.query.on_boundary(fid, bary)
        if len(self.rim):
            # rim to rim: the template's border vertices follow the target's border
            closest = closest.copy()
            closest[self.rim], rim_d = closest_on_segments(cur[self.rim], self.rim_a, self.rim_b)
            dist = dist.copy()
            dist[self.rim] = rim_d
            valid[self.rim] = True
        if self.max_distance is None:
            thr = max(5.0 * float(np.median(dist)), self.min_threshold)
        else:
            thr = self.max_distance
        valid &= dist < thr
        return closest, dist, valid
