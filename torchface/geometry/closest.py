"""Closest points on a triangle mesh and on a set of segments.

The point-triangle test is trimesh's (``trimesh.triangles.closest_point``, Ericson's
Voronoi-region method); what is added here is the candidate search, which makes a query of
all of a mesh's vertices against another mesh cheap: a k-d tree over the mesh's vertices
picks the triangles around the ``k`` nearest vertices of each point, and only those are
tested.
"""

from __future__ import annotations

import numpy as np

from torchface.geometry.mesh import boundary_edges, to_numpy, vertex_normals

__all__ = ["MeshQuery", "closest_on_segments", "closest_points"]


class MeshQuery:
    """Closest-point queries against one triangle mesh.

    Args:
        vertices: ``(V, 3)`` float64; faces: ``(F, 3)`` int64 triangles.
        k: nearest mesh vertices whose triangles are searched (exact for points near a
            reasonably even mesh; raise it for long, thin triangles).

    Attributes:
        vertex_normals: ``(V, 3)`` unit normals;
        boundary_edges: set of sorted ``(a, b)`` border edges; boundary_vertex: ``(V,)``
        bool; vertex_faces: ``(V, W)`` the triangles of each vertex (-1 padded).
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, k: int = 6):
        from scipy.spatial import cKDTree

        self.vertices, self.faces, self.k = vertices, faces, min(k, len(vertices))
        self.tree = cKDTree(vertices)
        nv = len(vertices)
        order = np.argsort(faces.reshape(-1), kind="stable")
        vids = faces.reshape(-1)[order]
        counts = np.bincount(vids, minlength=nv)
        width = max(int(counts.max()), 1)
        start = np.concatenate([[0], np.cumsum(counts)[:-1]])
        rank = np.arange(len(vids)) - start[vids]
        vf = np.full((nv, width), -1, dtype=np.int64)
        vf[vids, rank] = order // 3
        self.vertex_faces = vf
        self.vertex_normals = vertex_normals(vertices, faces)
        border = boundary_edges(faces)
        self.boundary_edges = {tuple(e) for e in border.tolist()}
        self.boundary_vertex = np.zeros(nv, bool)
        self.boundary_vertex[border.reshape(-1)] = True

    def query(self, points: np.ndarray, k: int | None = None):
        """``face_ids (Q,)``, ``barycentric (Q, 3)``, ``closest (Q, 3)``, ``distance (Q,)``
        of ``points (Q, 3)`` on the mesh; the first candidate triangle wins a tie."""
        from trimesh.triangles import closest_point, points_to_barycentric

        k = self.k if k is None else min(k, len(self.vertices))
        _, nn = self.tree.query(points, k=k)
        nn = nn.reshape(len(points), -1)
        cand = self.vertex_faces[nn].reshape(len(points), -1)
        qi, ci = np.nonzero(cand >= 0)  # (query, candidate) pairs, grouped by query
        fi = cand[qi, ci]
        tri = self.vertices[self.faces[fi]]  # (P, 3, 3)
        p = points[qi]
        bary = points_to_barycentric(tri, closest_point(tri, p))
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

    Example:
        >>> v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
        >>> fid, bary, closest, dist = closest_points([[0.2, 0.2, 1.0]], v, [[0, 1, 2]])
        >>> closest.round(12).tolist(), dist.round(12).tolist()
        ([[0.2, 0.2, 0.0]], [1.0])
    """
    v, f = to_numpy(vertices), to_numpy(faces, np.int64).reshape(-1, 3)
    return MeshQuery(v, f, k=k).query(to_numpy(points).reshape(-1, 3))


def closest_on_segments(points, a, b, chunk: int = 256):
    """Closest point of each of ``points`` ``(Q, 3)`` on the union of the segments ``a-b``
    ``(S, 3)``: ``(closest (Q, 3), distance (Q,))``."""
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
