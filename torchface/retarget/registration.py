r"""Landmark-guided non-rigid registration of a template face onto a target face, and the
barycentric map that carries template-space results back to the target's own mesh.

This is the first half of the paper's intermediate model space (Yu & Liu 2014, section III):
a template with the source rig's topology is fitted to the target's neutral face, so that the
target gets a mesh in one-to-one correspondence with the rig.

* :func:`similarity_transform` -- Umeyama's closed-form rigid + scale alignment of two point
  sets (the pre-alignment from the landmarks).
* :func:`register` -- optimal-step non-rigid ICP (Amberg, Romdhani & Vetter, CVPR 2007):
  one affine transform ``X_v`` (4 x 3) per template vertex, energy

  .. math::
      E(X) = \alpha^2 \|(M \otimes G) X\|^2 + \|W (D X - U)\|^2 + \beta^2 \|D_L X - U_L\|^2

  (``M`` the node-arc incidence matrix of the template's edges, ``G = diag(1, 1, 1, g)``,
  ``D`` the template vertices in homogeneous form, ``U`` their closest points on the target,
  ``W`` the match weights -- 0 for rejected matches -- and ``D_L``, ``U_L`` the landmarks),
  minimised for a decreasing stiffness ``alpha``; each step is one sparse Cholesky solve.
* :func:`closest_points` -- closest points on a triangle mesh (triangle + barycentric).
* :func:`barycentric_map` / :class:`BarycentricMap` -- every target vertex as a point of the
  registered template's surface.

All of this works on plain arrays (numpy or torch, ``float64`` inside); results come back as
numpy arrays except :meth:`BarycentricMap.apply`, which follows its input's type, device and
dtype (and is differentiable for tensors).

Why our own NRICP and not ``trimesh.registration.nricp_amberg``: trimesh's version (the same
energy) solves the normal equations with SciPy's ``spsolve`` and finds matches with
``trimesh.proximity`` at every one of its up to 40 iterations. On a re-meshed new ICT identity
(``python benchmarks/transfer.py --compare-trimesh``, case 0) it took 21.6 s against 7.0 s here,
for about the same accuracy (correspondence error 1.63 / 3.22 mm mean / 95th percentile there,
1.56 / 3.81 mm here; surface distance 0.35 / 1.03 mm there, 0.09 / 0.20 mm here).
The speed comes from one sparse Cholesky factor per stiffness (``cholespy``; the later
iterations of a step reuse it as a conjugate-gradient preconditioner) and a k-d tree +
vectorised point-triangle search for the matches.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from scipy import sparse
from scipy.spatial import cKDTree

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


# ---------------------------------------------------------------------------------------------
# input handling
# ---------------------------------------------------------------------------------------------
def _np(x, dtype=np.float64) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=dtype)


def as_mesh_arrays(mesh, faces=None, *, name: str = "mesh") -> tuple[np.ndarray, np.ndarray]:
    """Vertices and triangles of a mesh given in any of the accepted forms.

    Args:
        mesh: a ``trimesh.Trimesh``; a path to a mesh file (``.obj`` through
            :func:`torchface.io.obj.read_obj`, other formats through ``trimesh.load``);
            a ``(vertices, faces)`` pair; or ``(V, 3)`` vertices with ``faces`` given.
        faces: ``(F, 3)`` triangles when ``mesh`` is a vertex array.
        name: what to call the mesh in error messages.

    Returns:
        ``vertices`` ``(V, 3)`` float64 and ``faces`` ``(F, 3)`` int64 (numpy).

    Raises:
        FileNotFoundError: a path that does not exist.
        ValueError: wrong shapes, no faces where needed.
    """
    if isinstance(mesh, (str, Path)):
        p = Path(mesh)
        if not p.is_file():
            raise FileNotFoundError(f"{name}: no such mesh file {p}")
        if p.suffix.lower() == ".obj":
            from torchface.io.obj import read_obj

            v, f = read_obj(p)
        else:
            import trimesh

            m = trimesh.load(p, force="mesh", process=False)
            v, f = np.asarray(m.vertices), np.asarray(m.faces)
    elif hasattr(mesh, "vertices") and hasattr(mesh, "faces") and faces is None:
        v, f = mesh.vertices, mesh.faces
    elif isinstance(mesh, (tuple, list)) and len(mesh) == 2 and faces is None:
        v, f = mesh
    else:
        v, f = mesh, faces
    if f is None:
        raise ValueError(f"{name}: triangles (faces) are needed, got vertices only")
    v = _np(v)
    f = _np(f, np.int64)
    if v.ndim != 2 or v.shape[-1] != 3:
        raise ValueError(f"{name}: vertices must be (V, 3), got {v.shape}")
    if f.size == 0:
        f = f.reshape(0, 3)
    if f.ndim != 2 or f.shape[-1] != 3:
        raise ValueError(f"{name}: faces must be (F, 3) triangles, got {f.shape}")
    return v, f


def check_mesh(vertices: np.ndarray, faces: np.ndarray, *, name: str = "mesh") -> None:
    """Raise a ``ValueError`` naming the problem if a mesh cannot be registered against.

    Checks: vertices and triangles present, finite coordinates, triangle indices in range,
    no degenerate (repeated-index) triangles, and edge-manifoldness (no edge shared by more
    than two triangles -- closest points and normals are ill-defined there).
    """
    if len(vertices) == 0 or len(faces) == 0:
        raise ValueError(
            f"{name} is empty: {len(vertices)} vertices and {len(faces)} triangles"
        )
    bad = ~np.isfinite(vertices).all(1)
    if bad.any():
        raise ValueError(
            f"{name} has NaN or Inf coordinates at {int(bad.sum())} vertices "
            f"(first: {np.flatnonzero(bad)[:5].tolist()})"
        )
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise ValueError(f"{name}: triangle indices outside 0..{len(vertices) - 1}")
    degenerate = (
        (faces[:, 0] == faces[:, 1]) | (faces[:, 1] == faces[:, 2]) | (faces[:, 0] == faces[:, 2])
    )
    if degenerate.any():
        raise ValueError(f"{name} has {int(degenerate.sum())} triangles with a repeated vertex")
    edges = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    if (counts > 2).any():
        raise ValueError(
            f"{name} is non-manifold: {int((counts > 2).sum())} edges are shared by more than "
            "two triangles"
        )


def _check_landmarks(ids, n: int, name: str, mesh_name: str) -> np.ndarray:
    ids = _np(ids, np.float64).reshape(-1)
    if not np.isfinite(ids).all():
        raise ValueError(f"{name} contain NaN or Inf")
    if (ids != np.round(ids)).any():
        raise ValueError(f"{name} must be integer vertex indices")
    ids = ids.astype(np.int64)
    bad = (ids < 0) | (ids >= n)
    if bad.any():
        raise ValueError(
            f"{name} out of range: {ids[bad][:5].tolist()} (the {mesh_name} has {n} vertices, "
            f"valid indices 0..{n - 1})"
        )
    return ids


# ---------------------------------------------------------------------------------------------
# similarity (Umeyama 1991)
# ---------------------------------------------------------------------------------------------
def similarity_transform(
    source: np.ndarray, target: np.ndarray, *, scale: bool = True, weights=None
) -> tuple[float, np.ndarray, np.ndarray]:
    r"""Least-squares similarity ``target ~ s R source + t`` (Umeyama 1991).

    Args:
        source: ``(K, 3)`` points.
        target: ``(K, 3)`` corresponding points (any units: ``s`` absorbs the ratio).
        scale: estimate ``s`` (else ``s = 1``).
        weights: optional ``(K,)`` non-negative point weights.

    Returns:
        ``(s, R, t)``: scale (float), rotation ``(3, 3)`` (``det = +1``), translation ``(3,)``;
        apply as ``s * source @ R.T + t``.

    Raises:
        ValueError: fewer than 3 points, or all points (nearly) coincident / collinear.
    """
    src, dst = _np(source), _np(target)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3:
        raise ValueError(f"source and target must both be (K, 3), got {src.shape}, {dst.shape}")
    if len(src) < 3:
        raise ValueError(f"a similarity needs 3 or more point pairs, got {len(src)}")
    w = np.ones(len(src)) if weights is None else _np(weights).reshape(-1)
    w = w / w.sum()
    mu_s, mu_d = w @ src, w @ dst
    xs, xd = src - mu_s, dst - mu_d
    cov = (xd * w[:, None]).T @ xs
    U, S, Vt = np.linalg.svd(cov)
    if S[1] < 1e-12 * max(S[0], 1e-300):
        raise ValueError("the points are collinear or coincident: no unique rotation")
    d = np.ones(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        d[2] = -1.0
    R = U @ np.diag(d) @ Vt
    var_s = float((w * (xs**2).sum(1)).sum())
    s = float((S * d).sum() / var_s) if scale else 1.0
    t = mu_d - s * R @ mu_s
    return s, R, t


# ---------------------------------------------------------------------------------------------
# closest points on a triangle mesh
# ---------------------------------------------------------------------------------------------
def _closest_on_triangles(p, a, b, c):
    """Closest points of ``p`` on triangles ``(a, b, c)`` (all ``(..., 3)``), Ericson's
    Voronoi-region test, vectorised. Returns barycentric coordinates ``(..., 3)``."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = (ab * ap).sum(-1), (ac * ap).sum(-1)
    bp = p - b
    d3, d4 = (ab * bp).sum(-1), (ac * bp).sum(-1)
    cp = p - c
    d5, d6 = (ab * cp).sum(-1), (ac * cp).sum(-1)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    tiny = 1e-300
    # (v, w) with the point a + v ab + w ac; regions overwrite from the interior outwards
    den = va + vb + vc
    den = np.where(np.abs(den) > tiny, den, tiny)
    v, w = vb / den, vc / den
    e43, e56 = d4 - d3, d5 - d6
    m = (va <= 0) & (e43 >= 0) & (e56 >= 0)
    t = e43 / np.where(np.abs(e43 + e56) > tiny, e43 + e56, tiny)
    v, w = np.where(m, 1 - t, v), np.where(m, t, w)
    m = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
    t = d2 / np.where(np.abs(d2 - d6) > tiny, d2 - d6, tiny)
    v, w = np.where(m, 0.0, v), np.where(m, t, w)
    m = (d6 >= 0) & (d5 <= d6)
    v, w = np.where(m, 0.0, v), np.where(m, 1.0, w)
    m = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
    t = d1 / np.where(np.abs(d1 - d3) > tiny, d1 - d3, tiny)
    v, w = np.where(m, t, v), np.where(m, 0.0, w)
    m = (d3 >= 0) & (d4 <= d3)
    v, w = np.where(m, 1.0, v), np.where(m, 0.0, w)
    m = (d1 <= 0) & (d2 <= 0)
    v, w = np.where(m, 0.0, v), np.where(m, 0.0, w)
    return np.stack([1 - v - w, v, w], -1)


class _MeshQuery:
    """Closest-point queries against one triangle mesh: a k-d tree over its vertices picks
    candidate triangles (those around the ``k`` nearest vertices, widened where the nearest
    vertex is far compared with the local edge length) and an exact vectorised
    point-triangle test picks the closest of them."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, k: int = 6):
        self.vertices, self.faces, self.k = vertices, faces, min(k, len(vertices))
        self.tree = cKDTree(vertices)
        nv, nf = len(vertices), len(faces)
        order = np.argsort(faces.reshape(-1), kind="stable")
        vids = faces.reshape(-1)[order]
        counts = np.bincount(vids, minlength=nv)
        width = max(int(counts.max()), 1)
        start = np.concatenate([[0], np.cumsum(counts)[:-1]])
        rank = np.arange(len(vids)) - start[vids]
        vf = np.full((nv, width), -1, dtype=np.int64)
        vf[vids, rank] = order // 3
        self.vertex_faces = vf
        e = np.linalg.norm(vertices[faces] - vertices[np.roll(faces, 1, axis=1)], axis=-1)
        self.max_edge = float(e.max()) if nf else 0.0
        fn = np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]],
                      vertices[faces[:, 2]] - vertices[faces[:, 0]])
        self.face_normals = fn / np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-300)
        vn = np.zeros_like(vertices)
        np.add.at(vn, faces.reshape(-1), np.repeat(fn, 3, axis=0))
        self.vertex_normals = vn / np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-300)
        # boundary edges (used by exactly one triangle) and boundary vertices
        edges = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
        uniq, counts = np.unique(edges, axis=0, return_counts=True)
        self.boundary_edges = {tuple(e) for e in uniq[counts == 1].tolist()}
        self.boundary_vertex = np.zeros(nv, bool)
        self.boundary_vertex[uniq[counts == 1].reshape(-1)] = True

    def query(self, points: np.ndarray, k: int | None = None):
        k = self.k if k is None else min(k, len(self.vertices))
        _, nn = self.tree.query(points, k=k)
        nn = nn.reshape(len(points), -1)
        cand = self.vertex_faces[nn].reshape(len(points), -1)
        qi, ci = np.nonzero(cand >= 0)  # (query, candidate) pairs, grouped by query
        fi = cand[qi, ci]
        tri = self.vertices[self.faces[fi]]  # (P, 3, 3)
        p = points[qi]
        bary = _closest_on_triangles(p, tri[:, 0], tri[:, 1], tri[:, 2])
        closest = np.einsum("pk,pkd->pd", bary, tri)
        d2 = ((closest - p) ** 2).sum(-1)
        starts = np.flatnonzero(np.r_[True, qi[1:] != qi[:-1]])
        best_d2 = np.minimum.reduceat(d2, starts)
        # first pair per query reaching its minimum
        hit = d2 <= best_d2[np.searchsorted(starts, np.arange(len(qi)), side="right") - 1]
        hq = qi[hit]
        first = np.flatnonzero(hit)[np.r_[True, hq[1:] != hq[:-1]]]
        return fi[first], bary[first], closest[first], np.sqrt(d2[first])

    def on_boundary(self, face_ids: np.ndarray, bary: np.ndarray, tol: float = 1e-6):
        """Whether closest points lie on the mesh's border (a boundary edge or vertex)."""
        out = np.zeros(len(face_ids), bool)
        tri = self.faces[face_ids]
        small = bary < tol
        nz = small.sum(1)
        # at a vertex
        at_v = nz >= 2
        if at_v.any():
            vid = tri[at_v, np.argmax(bary[at_v], axis=1)]
            out[at_v] = self.boundary_vertex[vid]
        on_e = np.flatnonzero(nz == 1)
        if len(on_e) and self.boundary_edges:
            opp = np.argmax(small[on_e], axis=1)
            a = tri[on_e, (opp + 1) % 3]
            b = tri[on_e, (opp + 2) % 3]
            lo, hi = np.minimum(a, b), np.maximum(a, b)
            be = self.boundary_edges
            out[on_e] = [(x, y) in be for x, y in zip(lo.tolist(), hi.tolist(), strict=True)]
        return out


def closest_points(points, vertices, faces, *, k: int = 8):
    """Closest points of ``points`` on the triangle mesh ``(vertices, faces)``.

    Candidates are the triangles around the ``k`` nearest mesh vertices of each point, which
    is exact for points near a reasonably even mesh (the case of registration); raise ``k``
    for meshes with long, thin triangles.

    Args:
        points: ``(Q, 3)``.
        vertices: ``(V, 3)``; faces: ``(F, 3)`` triangles.
        k: nearest vertices whose triangles are searched.

    Returns:
        ``face_ids`` ``(Q,)`` int64, ``barycentric`` ``(Q, 3)``, ``closest`` ``(Q, 3)`` and
        ``distance`` ``(Q,)`` (numpy, float64, units of ``vertices``).
    """
    v, f = as_mesh_arrays(vertices, faces)
    return _MeshQuery(v, f, k=k).query(_np(points).reshape(-1, 3))


# ---------------------------------------------------------------------------------------------
# non-rigid ICP (Amberg et al. 2007)
# ---------------------------------------------------------------------------------------------
DEFAULT_STIFFNESS = (50.0, 10.0, 3.0, 1.0, 0.5)


@dataclass
class RegistrationResult:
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
        iterations: ICP iterations run; seconds: wall time.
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


def _factor(A: sparse.spmatrix):
    import cholespy

    A = sparse.csc_matrix(A)
    A.sum_duplicates()
    A.sort_indices()
    return cholespy.CholeskySolverD(
        A.shape[0],
        A.indptr.astype(np.int32),
        A.indices.astype(np.int32),
        A.data.astype(np.float64),
        cholespy.MatrixType.CSC,
    )


def _solve(solver, rhs: np.ndarray) -> np.ndarray:
    b = np.ascontiguousarray(rhs, dtype=np.float64)
    x = np.zeros_like(b)
    solver.solve(b, x)
    return x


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
    gamma: float = 1.0,
    max_normal_angle: float = 60.0,
    max_distance: float | None = None,
    min_threshold: float = 0.1,
    reject_boundary: bool = True,
    match_boundary: bool = False,
    reuse_factor: bool = True,
    progress: bool | None = None,
) -> RegistrationResult:
    r"""Landmark-guided non-rigid ICP of a template onto a target mesh (Amberg et al. 2007).

    First a similarity (rotation, translation, scale; Umeyama) from the template landmarks to
    the target landmarks brings the template into the target's frame and units; then, for
    each stiffness ``alpha`` of the schedule (high to low), a few ICP iterations: closest
    points on the target for every template vertex, matches on the target's border, with
    normals more than ``max_normal_angle`` apart, or farther than ``max_distance`` dropped,
    and the per-vertex affine transforms solved in one sparse Cholesky solve.

    Args:
        template_vertices: ``(V, 3)`` template (e.g. a rig's neutral), any units.
        template_faces: ``(F, 3)`` its triangles.
        target_mesh: the target face: a ``trimesh.Trimesh``, a ``(vertices, faces)`` pair or
            a mesh file path; any units, frame and topology. Must be edge-manifold.
        template_landmarks: ``(K,)`` template vertex indices, ``K >= 5``.
        target_landmarks: ``(K,)`` target vertex indices matching ``template_landmarks`` one
            for one, or ``(K, 3)`` target-frame positions.
        stiffness: decreasing ``alpha`` schedule (dimensionless: the template is scaled to
            unit size inside).
        landmark_weight: ``beta`` at the first step; it falls with ``alpha`` (down to a tenth)
            so that the last steps follow the surface more than (noisy) landmarks.
        iterations_per_step: ICP iterations per stiffness.
        gamma: weight of the translation against the linear part of each affine (``G``).
        max_normal_angle: degrees; matches whose normals differ more are dropped.
        max_distance: matches farther than this (target units) are dropped; default: five
            times the median match distance of the iteration, at least ``min_threshold``.
        min_threshold: the smallest default distance threshold, as a fraction of the aligned
            template's RMS radius (0.1: about 8 mm on a face). Smaller values drop parts that
            lag behind (the underside of the chin, say) for good.
        reject_boundary: drop matches on the target's border (open meshes: the template's
            rim would otherwise be pulled onto the target's rim).
        match_boundary: match the template's border vertices to the closest points of the
            target's border (for targets that cover the same region as the template, e.g. a
            face cut like the rig's: without it the rim is held only by the stiffness and
            lags a few mm behind the target's rim). Leave off when the target covers more or
            less than the template.
        reuse_factor: factor the sparse system once per stiffness and solve the step's
            later iterations by conjugate gradients preconditioned with it (same result to
            1e-8, about twice as fast).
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
    import time

    from tqdm.auto import tqdm

    t0 = time.perf_counter()
    tv, tf = as_mesh_arrays(template_vertices, template_faces, name="template")
    check_mesh(tv, tf, name="template")
    gv, gf = as_mesh_arrays(target_mesh, name="target mesh")
    check_mesh(gv, gf, name="target mesh")
    t_ids = _check_landmarks(template_landmarks, len(tv), "template_landmarks", "template")
    tl = _np(target_landmarks)
    if tl.ndim == 2 and tl.shape[1] == 3 and tl.dtype.kind == "f" and not np.all(
        tl == np.round(tl)
    ):
        if not np.isfinite(tl).all():
            raise ValueError("target_landmarks contain NaN or Inf")
        target_lm = tl
    else:
        g_ids = _check_landmarks(target_landmarks, len(gv), "target_landmarks", "target mesh")
        target_lm = gv[g_ids]
    if len(t_ids) != len(target_lm):
        raise ValueError(
            f"{len(t_ids)} template landmarks but {len(target_lm)} target landmarks: they must "
            "match one for one"
        )
    if len(t_ids) < 5:
        raise ValueError(f"registration needs at least 5 landmarks, got {len(t_ids)}")

    # -- similarity pre-alignment; everything below runs in the target's frame, with lengths
    # divided by the aligned template's size so that the stiffness schedule is unit-free
    s, R, t = similarity_transform(tv[t_ids], target_lm)
    x0 = s * tv @ R.T + t
    center = x0.mean(0)
    size = float(np.sqrt(((x0 - center) ** 2).sum(1).mean()))
    x0n = (x0 - center) / size
    target_n = (gv - center) / size
    lm_n = (target_lm - center) / size
    query = _MeshQuery(target_n, gf)

    nv = len(x0n)
    edges = np.sort(tf[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    edges = np.unique(edges, axis=0)
    ne = len(edges)
    M = sparse.coo_matrix(
        (np.r_[np.ones(ne), -np.ones(ne)], (np.r_[np.arange(ne), np.arange(ne)],
                                           np.r_[edges[:, 0], edges[:, 1]])),
        shape=(ne, nv),
    ).tocsr()
    MtM = (M.T @ M).tocsr()
    G2 = sparse.diags([1.0, 1.0, 1.0, gamma**2])
    stiff_base = sparse.kron(MtM, G2, format="csr")
    Dh = np.concatenate([x0n, np.ones((nv, 1))], 1)  # homogeneous template
    rows = np.repeat(np.arange(nv), 4)
    D = sparse.csr_matrix((Dh.reshape(-1), (rows, np.arange(4 * nv))), shape=(nv, 4 * nv))
    DL = D[t_ids]
    DtD_blocks = np.einsum("vi,vj->vij", Dh, Dh)  # (V, 4, 4)
    block_rows = (4 * np.arange(nv))[:, None, None] + np.arange(4)[None, :, None]
    block_cols = (4 * np.arange(nv))[:, None, None] + np.arange(4)[None, None, :]
    block_rows = np.broadcast_to(block_rows, (nv, 4, 4)).reshape(-1)
    block_cols = np.broadcast_to(block_cols, (nv, 4, 4)).reshape(-1)
    LtL = (DL.T @ DL).tocsr()
    LtU = DL.T @ lm_n

    if match_boundary:
        t_rim = np.flatnonzero(_MeshQuery(tv, tf).boundary_vertex)
        segs = np.asarray(sorted(query.boundary_edges), np.int64).reshape(-1, 2)
        rim_a, rim_b = target_n[segs[:, 0]], target_n[segs[:, 1]]
        if not len(segs):
            t_rim = t_rim[:0]
    else:
        t_rim = np.zeros(0, np.int64)
    X = np.tile(np.vstack([np.eye(3), np.zeros((1, 3))]), (nv, 1))
    cur = x0n.copy()
    cos_max = math.cos(math.radians(max_normal_angle))
    alphas = list(stiffness)
    betas = landmark_weight * np.geomspace(1.0, 0.1, len(alphas)) if alphas else []
    total = len(alphas) * iterations_per_step
    history = []
    it = 0
    bar = tqdm(total=total, desc="register", disable=None if progress is None else not progress,
               leave=False)
    valid = np.ones(nv, bool)
    for alpha, beta in zip(alphas, betas, strict=True):
        solver = None
        for _ in range(iterations_per_step):
            fid, bary, closest, dist = query.query(cur, k=3)
            nrm = _vertex_normals(cur, tf)
            tn = np.einsum("qk,qkd->qd", bary, query.vertex_normals[gf[fid]])
            tn /= np.maximum(np.linalg.norm(tn, axis=1, keepdims=True), 1e-300)
            valid = (nrm * tn).sum(1) > cos_max
            if reject_boundary:
                valid &= ~query.on_boundary(fid, bary)
            if match_boundary and len(t_rim):
                # rim to rim: the template's border vertices follow the target's border
                closest = closest.copy()
                closest[t_rim], rim_d = _closest_on_segments(cur[t_rim], rim_a, rim_b)
                dist = dist.copy()
                dist[t_rim] = rim_d
                valid[t_rim] = True
            if max_distance is None:
                thr = max(5.0 * float(np.median(dist)), min_threshold)
            else:
                thr = max_distance / size
            valid &= dist < thr
            w2 = valid.astype(np.float64)
            A = (alpha**2 * stiff_base + sparse.coo_matrix(
                ((DtD_blocks * w2[:, None, None]).reshape(-1), (block_rows, block_cols)),
                shape=(4 * nv, 4 * nv),
            ) + beta**2 * LtL).tocsr()
            rhs = D.T @ (closest * w2[:, None]) + beta**2 * LtU
            if solver is None or not reuse_factor:
                solver = _factor(A)
                X = _solve(solver, rhs)
            else:
                # same stiffness, a few matches changed: the factor of this step's first
                # matrix preconditions conjugate gradients, warm-started from the last X
                X = _pcg(A, rhs, X, lambda r, s=solver: _solve(s, r))
            new = D @ X
            step = float(np.sqrt(((new - cur) ** 2).sum(1).mean())) * size
            cur = new
            it += 1
            history.append({"alpha": alpha, "beta": float(beta), "step": step,
                            "valid": float(valid.mean()),
                            "distance": float(dist[valid].mean()) * size if valid.any() else 0.0})
            bar.update(1)
    bar.close()
    fid, bary, closest, dist = query.query(cur, k=8)
    verts = cur * size + center
    lm_err = np.linalg.norm(verts[t_ids] - target_lm, axis=1)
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
        landmark_error=lm_err,
        iterations=it,
        seconds=time.perf_counter() - t0,
        history=history,
    )


def _closest_on_segments(points, a, b, chunk: int = 256):
    """Closest point of each of ``points`` (Q, 3) on the union of segments ``a-b`` (S, 3)."""
    ab = b - a
    ll = np.maximum((ab * ab).sum(1), 1e-300)
    out, dist = np.empty_like(points), np.empty(len(points))
    for i in range(0, len(points), chunk):
        p = points[i : i + chunk, None, :]
        t = np.clip(((p - a) * ab).sum(-1) / ll, 0.0, 1.0)
        c = a + t[..., None] * ab
        d2 = ((c - p) ** 2).sum(-1)
        j = d2.argmin(1)
        rows = np.arange(len(j))
        out[i : i + chunk] = c[rows, j]
        dist[i : i + chunk] = np.sqrt(d2[rows, j])
    return out, dist


def _pcg(A, b, x, precond, tol: float = 1e-8, max_iter: int = 50):
    """Preconditioned conjugate gradients on the columns of ``b`` at once."""
    r = b - A @ x
    bn = np.maximum(np.linalg.norm(b, axis=0), 1e-300)
    z = precond(r)
    p = z.copy()
    rz = (r * z).sum(0)
    for _ in range(max_iter):
        if (np.linalg.norm(r, axis=0) / bn).max() < tol:
            break
        Ap = A @ p
        step = rz / np.maximum((p * Ap).sum(0), 1e-300)
        x = x + step * p
        r = r - step * Ap
        z = precond(r)
        rz_new = (r * z).sum(0)
        p = z + (rz_new / np.maximum(rz, 1e-300)) * p
        rz = rz_new
    return x


def _vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    fn = np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]],
                  vertices[faces[:, 2]] - vertices[faces[:, 0]])
    vn = np.zeros_like(vertices)
    np.add.at(vn, faces.reshape(-1), np.repeat(fn, 3, axis=0))
    return vn / np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-300)


# ---------------------------------------------------------------------------------------------
# barycentric map back to the target
# ---------------------------------------------------------------------------------------------
class BarycentricMap:
    r"""Every target vertex as a point on the registered template's surface.

    Target vertex ``j`` is ``sum_k b_jk x_{f_j,k} + o_j``: triangle ``f_j`` of the template,
    barycentric coordinates ``b_j`` and the small offset ``o_j`` from the template surface
    to the target vertex (kept so that :meth:`apply` on the registered template gives the
    target mesh back exactly).

    Attributes:
        face_ids: ``(V_target,)`` template triangles; barycentric: ``(V_target, 3)``;
        offsets: ``(V_target, 3)`` (target units); template_faces: ``(F, 3)``;
        distance: ``(V_target,)`` target vertex to template surface distance.
    """

    def __init__(self, face_ids, barycentric, template_faces, offsets=None, distance=None):
        self.face_ids = np.asarray(face_ids, np.int64)
        self.barycentric = np.asarray(barycentric, np.float64)
        self.template_faces = np.asarray(template_faces, np.int64)
        n = len(self.face_ids)
        self.offsets = np.zeros((n, 3)) if offsets is None else np.asarray(offsets, np.float64)
        self.distance = np.zeros(n) if distance is None else np.asarray(distance, np.float64)
        self.corners = self.template_faces[self.face_ids]  # (V_target, 3) template vertex ids

    @property
    def num_target_vertices(self) -> int:
        return len(self.face_ids)

    def apply(self, template_vertices, *, offsets: bool = True):
        """Template-space vertex positions -> positions of the target's own vertices.

        Args:
            template_vertices: ``(..., V, 3)`` numpy array or tensor (template topology, in
                the frame the map was built in).
            offsets: add the template-surface-to-target offsets (``False``: points exactly
                on the template surface).

        Returns:
            ``(..., V_target, 3)``, the input's type (tensor: same device and dtype,
            differentiable).
        """
        x = template_vertices
        if isinstance(x, torch.Tensor):
            corners = torch.as_tensor(self.corners, device=x.device)
            bary = torch.as_tensor(self.barycentric, device=x.device, dtype=x.dtype)
            out = (x[..., corners, :] * bary[..., None]).sum(-2)
            if offsets:
                out = out + torch.as_tensor(self.offsets, device=x.device, dtype=x.dtype)
            return out
        x = np.asarray(x)
        if x.shape[-1] != 3 or x.ndim < 2:
            raise ValueError(f"template_vertices must be (..., V, 3), got {x.shape}")
        out = (x[..., self.corners, :] * self.barycentric[..., None]).sum(-2)
        if offsets:
            out = out + self.offsets.astype(out.dtype)
        return out

    __call__ = apply


def barycentric_map(
    target_vertices, template_vertices, template_faces, *, k: int = 8
) -> BarycentricMap:
    """For every target vertex, the closest point on the registered template.

    Args:
        target_vertices: ``(V_target, 3)`` vertices of the target's own mesh (or a mesh with
            ``.vertices``).
        template_vertices: ``(V, 3)`` the template registered onto the target (same frame).
        template_faces: ``(F, 3)`` its triangles.
        k: nearest template vertices whose triangles are searched.

    Returns:
        A :class:`BarycentricMap`; ``map.apply(template_vertices)`` gives the target vertices
        back.

    Example:
        >>> bmap = barycentric_map(target.vertices, res.vertices, res.faces)  # doctest: +SKIP
        >>> expr_on_target = bmap.apply(template_expression)  # doctest: +SKIP
    """
    if hasattr(target_vertices, "vertices"):
        target_vertices = target_vertices.vertices
    tv = _np(target_vertices)
    if tv.ndim != 2 or tv.shape[1] != 3:
        raise ValueError(f"target_vertices must be (V_target, 3), got {tv.shape}")
    if not np.isfinite(tv).all():
        raise ValueError("target_vertices contain NaN or Inf")
    v, f = as_mesh_arrays(template_vertices, template_faces, name="template")
    check_mesh(v, f, name="template")
    fid, bary, closest, dist = _MeshQuery(v, f, k=k).query(tv)
    return BarycentricMap(fid, bary, f, offsets=tv - closest, distance=dist)
