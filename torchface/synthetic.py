r"""Known-truth makers for tests, benchmarks and demos.

* :func:`random_weights`: a few random active shapes, as the known-AU benchmark draws them.
* :func:`known_au_sketches`: a batch of sketches made like the paper's first experiment (known
  shapes and weights, noise on every vertex, a few vertices twisted).
* :func:`synthetic_target` / :class:`SyntheticTarget`: a different person on a different mesh
  (identity modes, :func:`remesh`, units and a rigid motion), for the intermediate space.
* :func:`synthesize_landmarks`: the 68 landmarks a pinhole camera sees of a rig driven by known
  weights and head pose.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy import sparse

from torchface.geometry.mesh import to_numpy

__all__ = ["known_au_sketches", "random_weights", "remesh", "SyntheticTarget",
           "synthetic_target", "synthesize_landmarks"]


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
    vf, boundary, edges = _adjacency(F, nv)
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
            ring = _one_ring(F, u, fs)
            if ring is None:
                continue
            chosen = _choose_fan(P, u, ring, edges, min_cos, cos_lim)
            if chosen is None:
                continue
            _collapse(F, alive, vf, edges, u, fs, *chosen)
            removed[u] = True
            n_alive -= 1
    return _compact(F, alive, removed)


def _adjacency(F, nv):
    """Each vertex's triangles, the boundary vertices and the set of (sorted) edges."""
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
    return vf, boundary, set(ecount)


def _one_ring(F, u, fs):
    """The neighbours of ``u`` in order around it (from its triangles ``fs``), or None where
    they do not form one closed ring."""
    nx = {}
    for fi in fs:
        t = F[fi]
        i = t.index(u)
        nx[t[(i + 1) % 3]] = t[(i + 2) % 3]
    if len(nx) != len(fs) or len(fs) < 3:
        return None
    ring = [next(iter(nx))]
    while len(ring) <= len(fs):
        n = nx.get(ring[-1])
        if n is None or n == ring[0]:
            break
        ring.append(n)
    if len(ring) != len(fs) or nx.get(ring[-1]) != ring[0]:
        return None
    return ring


def _choose_fan(P, u, ring, edges, min_cos, cos_lim):
    """The nearest ring vertex whose fan over the ring adds no existing edge, keeps the
    orientation and the minimum angle: ``(v, ring from v, new edges)``, or None."""
    ref = np.cross(P[ring] - P[u], P[ring[1:] + ring[:1]] - P[u]).sum(0)
    ref /= max(float(np.linalg.norm(ref)), 1e-300)
    dist = np.linalg.norm(P[ring] - P[u], axis=1)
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
        return v, rr, new_edges
    return None


def _collapse(F, alive, vf, edges, u, fs, v, rr, new_edges):
    """Remove ``u``'s triangles ``fs`` and edges, and fan its ring ``rr`` from ``v``."""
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


def _compact(F, alive, removed):
    """The live triangles renumbered over the kept vertices, and the kept vertex ids."""
    out = np.asarray([t for t, a in zip(F, alive, strict=True) if a], np.int64)
    keep = np.flatnonzero(~removed)
    remap = -np.ones(len(removed), np.int64)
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
    v = to_numpy(vertices)
    f = to_numpy(faces, np.int64)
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
        x = to_numpy(rig_topology_vertices)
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
        D, w = to_numpy(deltas), to_numpy(weights).reshape(-1)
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
    x = to_numpy(neutral)
    modes = to_numpy(identity_modes)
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
    lm = to_numpy(landmarks, np.int64)
    ids = cKDTree(tv).query(truth[lm])[1]
    return SyntheticTarget(
        neutral=tv, faces=f, landmarks=np.asarray(ids, np.int64), identity=ident, truth=truth,
        remesh=S, scale=units_scale, rotation=R, translation=t, coefficients=c,
    )


def synthesize_landmarks(
    rig,
    weights,
    pose,
    *,
    image_size=(1280, 720),
    focal: float | None = None,
    noise_px: float = 0.0,
    neutral=None,
    fps: float = 30.0,
    seed: int = 0,
    scheme: str = "ibug68",
    depth: bool = False,
):
    r"""The 2D landmarks a pinhole camera sees of a rig driven by known weights and pose.

    For tests and demos with known truth: ``u = proj(R (S0 + D w)_k + t) + noise`` at the
    scheme's rig vertices ``k``.

    Args:
        rig: a rig with ``ibug68`` landmarks.
        weights: ``(T, N)``; pose: ``(T, 6)`` (:mod:`torchface.geometry.camera` convention).
        image_size: ``(W, H)``; focal: pixels (default ``max(W, H)``).
        noise_px: standard deviation of Gaussian pixel noise.
        neutral: ``(V, 3)`` (or at the scheme's vertices) the person's neutral (default the
            rig's): a different identity, so that tracking has to find the person's own
            neutral.
        fps: frame rate recorded in the track; seed: noise seed.
        scheme: ``"ibug68"`` or a MediaPipe scheme (its points without a rig vertex, and
            ``z``, are NaN: 2D landmarks of a 3D scheme).
        depth: for a MediaPipe scheme, also a relative depth as the networks report it: each
            point's distance from the camera minus the frame's mean, in pixels at that mean
            distance (larger: farther).

    Returns:
        :class:`torchface.video.LandmarkTrack` (``scheme``, ``x, y`` (and ``z`` with
        ``depth``), all frames valid).

    Raises:
        ValueError: an unknown scheme, or a rig without its landmarks.
    """
    from torchface.geometry.camera import camera_matrix, project
    from torchface.video.landmarks.files import LandmarkTrack
    from torchface.video.landmarks.schemes import SCHEMES, scheme_vertices

    if scheme not in SCHEMES:
        raise ValueError(f"unknown landmark scheme {scheme!r}; expected one of {sorted(SCHEMES)}")
    if depth and not scheme.startswith("mediapipe"):
        raise ValueError(f"depth is for the MediaPipe schemes, not {scheme!r}")
    pts, ids = scheme_vertices(rig, scheme)
    ids = ids.to(rig.device)
    W = torch.as_tensor(weights, dtype=torch.float64)
    P = torch.as_tensor(pose, dtype=torch.float64)
    base = rig.neutral.double() if neutral is None else torch.as_tensor(neutral).double()
    base = base[ids] if base.shape[0] != ids.numel() else base
    X = base + torch.einsum("tn,nkc->tkc", W, rig.deltas.double()[:, ids])
    K = camera_matrix(image_size, focal, dtype=torch.float64)
    uvd = project(X, P, K, depth=True)
    uv = uvd[..., :2]
    if noise_px > 0:
        g = torch.Generator().manual_seed(int(seed))
        uv = uv + noise_px * torch.randn(uv.shape, generator=g, dtype=torch.float64)
    out = np.full((uv.shape[0], SCHEMES[scheme], 3 if depth else 2), np.nan, np.float32)
    out[:, np.asarray(pts.cpu()), :2] = uv.numpy()
    if depth:
        d = uvd[..., 2]
        mean = d.mean(-1, keepdim=True)
        out[:, np.asarray(pts.cpu()), 2] = ((d - mean) * K[0, 0] / mean).numpy()
    return LandmarkTrack(out, scheme, fps, tuple(image_size), np.ones(uv.shape[0], bool))


def known_au_sketches(
    rig,
    count,
    *,
    seed=0,
    noise=0.05,
    twist_fraction=0.05,
    twist=0.3,
    max_shapes=6,
    low=0.2,
    high=1.0,
):
    """``count`` random expressions of 1..max_shapes shapes with weights in [low, high],
    Gaussian noise ``noise`` (rig units) on every vertex, and ``twist_fraction`` of the
    vertices offset by ``twist`` in random directions. Returns ``(weights (B,N), sketch (B,V,3))``.
    """
    g = torch.Generator().manual_seed(seed)
    N, V = rig.num_shapes, rig.num_vertices
    W = torch.zeros(count, N, dtype=rig.dtype)
    for b in range(count):
        k = int(torch.randint(1, max_shapes + 1, (1,), generator=g))
        idx = torch.randperm(N, generator=g)[:k]
        W[b, idx] = (torch.rand(k, generator=g) * (high - low) + low).to(rig.dtype)
    S = rig(W) + noise * torch.randn(count, V, 3, generator=g, dtype=rig.dtype)
    n_tw = int(round(twist_fraction * V))
    for b in range(count):
        ids = torch.randperm(V, generator=g)[:n_tw]
        d = torch.randn(n_tw, 3, generator=g, dtype=rig.dtype)
        S[b, ids] += twist * d / d.norm(dim=-1, keepdim=True)
    return W, S
