"""Mesh helpers written once: vertex-index sets, triangles, edges, normals, top-k picks.

The index checks come in a torch form (:func:`as_vertex_ids`, :func:`as_faces`, for the
rig and the solvers) and a numpy form (:func:`vertex_id_array`, for registration), with the
same messages. Edges go through ``trimesh.grouping``; normals are the area-weighted sums of
the face normals (the cross products of two edges, whose length is twice the area).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

__all__ = [
    "to_numpy",
    "as_faces",
    "as_vertex_ids",
    "boundary_edges",
    "edge_use_counts",
    "face_normals",
    "sorted_edges",
    "top_k",
    "unique_edges",
    "vertex_id_array",
    "vertex_normals",
]


def to_numpy(x, dtype=np.float64) -> np.ndarray:
    """A tensor (detached, on the CPU) or array-like as a numpy array of ``dtype``."""
    if isinstance(x, Tensor):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=dtype)


def as_vertex_ids(
    ids,
    num_vertices: int,
    *,
    name: str = "vertex_ids",
    device=None,
    allow_mask: bool = True,
) -> Tensor:
    """A set of vertex indices as a flat ``(K,)`` int64 tensor, checked.

    Args:
        ids: integer indices (any shape, flattened), or a ``(V,)`` bool mask.
        num_vertices: ``V``; indices must lie in ``0..V-1``.
        name: what to call ``ids`` in error messages.
        device: where the result goes (default: where ``ids`` is).
        allow_mask: accept a bool mask.

    Returns:
        ``(K,)`` int64 tensor, ``K > 0``.

    Raises:
        ValueError: empty, floating-point, a mask of the wrong length, indices outside
            ``0..V-1``.

    Example:
        >>> as_vertex_ids([3, 1], 5)
        tensor([3, 1])
        >>> as_vertex_ids(torch.tensor([True, False, True]), 3)
        tensor([0, 2])
    """
    t = ids if isinstance(ids, Tensor) else torch.as_tensor(np.asarray(ids))
    if device is not None:
        t = t.to(device)
    if t.dtype == torch.bool:
        if not allow_mask:
            raise ValueError(f"{name} must be integer vertex indices, got a bool mask")
        if t.shape != (num_vertices,):
            raise ValueError(f"a mask {name} must be ({num_vertices},), got {tuple(t.shape)}")
        t = t.nonzero().flatten()
    if t.numel() == 0:
        raise ValueError(f"{name} is empty")
    if t.is_floating_point() or t.is_complex():
        raise ValueError(f"{name} must be integer vertex indices, got dtype {t.dtype}")
    t = t.long().flatten()
    if t.min() < 0 or t.max() >= num_vertices:
        raise ValueError(f"{name} index vertices outside 0..{num_vertices - 1}")
    return t


def vertex_id_array(ids, num_vertices: int, *, name: str, mesh_name: str = "mesh") -> np.ndarray:
    """Numpy form of :func:`as_vertex_ids` for indices that may arrive as floats (a file).

    Returns ``(K,)`` int64; raises ``ValueError`` on NaN/Inf, non-integers, or indices out of
    range (naming the first few and the mesh's size).
    """
    if isinstance(ids, Tensor):
        ids = ids.detach().cpu().numpy()
    ids = np.asarray(ids, dtype=np.float64).reshape(-1)
    if not np.isfinite(ids).all():
        raise ValueError(f"{name} contain NaN or Inf")
    if (ids != np.round(ids)).any():
        raise ValueError(f"{name} must be integer vertex indices")
    ids = ids.astype(np.int64)
    bad = (ids < 0) | (ids >= num_vertices)
    if bad.any():
        raise ValueError(
            f"{name} out of range: {ids[bad][:5].tolist()} (the {mesh_name} has {num_vertices} "
            f"vertices, valid indices 0..{num_vertices - 1})"
        )
    return ids


def as_faces(faces, num_vertices: int, device=None) -> Tensor:
    """Triangles as an ``(F, 3)`` int64 tensor, checked (integer, in range).

    Example:
        >>> as_faces([[0, 1, 2]], 3)
        tensor([[0, 1, 2]])
    """
    faces = faces if isinstance(faces, Tensor) else torch.as_tensor(np.asarray(faces))
    if faces.is_floating_point() or faces.is_complex():
        raise ValueError(f"faces must be integer triangles, got dtype {faces.dtype}")
    faces = faces.to(device=device, dtype=torch.long)
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"faces must be (F, 3) triangles, got {tuple(faces.shape)}")
    if faces.numel() and (faces.min() < 0 or faces.max() >= num_vertices):
        raise ValueError(f"faces index vertices outside 0..{num_vertices - 1}")
    return faces


def sorted_edges(faces: np.ndarray) -> np.ndarray:
    """The ``(3F, 2)`` edges of every triangle, each pair sorted (an edge shared by two
    triangles appears twice)."""
    faces = np.asarray(faces)
    return np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)


def unique_edges(faces: np.ndarray) -> np.ndarray:
    """The ``(E, 2)`` distinct edges of a triangle mesh (sorted pairs, lexicographic order).

    Example:
        >>> unique_edges(np.array([[0, 1, 2], [1, 3, 2]])).tolist()
        [[0, 1], [0, 2], [1, 2], [1, 3], [2, 3]]
    """
    return np.unique(sorted_edges(faces), axis=0)


def edge_use_counts(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distinct edges ``(E, 2)`` and how many triangles use each ``(E,)`` (1: the border,
    2: inside, more: non-manifold)."""
    return np.unique(sorted_edges(faces), axis=0, return_counts=True)


def boundary_edges(faces: np.ndarray) -> np.ndarray:
    """The ``(B, 2)`` edges used by exactly one triangle (sorted pairs, lexicographic order).

    Example:
        >>> boundary_edges(np.array([[0, 1, 2], [1, 3, 2]])).tolist()
        [[0, 1], [0, 2], [1, 3], [2, 3]]
    """
    from trimesh.grouping import group_rows

    edges = sorted_edges(faces)
    once = edges[group_rows(edges, require_count=1)]
    return once[np.lexsort((once[:, 1], once[:, 0]))].reshape(-1, 2)


def face_normals(vertices: np.ndarray, faces: np.ndarray, *, unit: bool = True) -> np.ndarray:
    """``(F, 3)`` triangle normals ``(v1 - v0) x (v2 - v0)``: unit length (``unit=True``;
    degenerate triangles give zero) or twice the triangle's area long."""
    fn = np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]],
                  vertices[faces[:, 2]] - vertices[faces[:, 0]])
    if unit:
        fn = fn / np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-300)
    return fn


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """``(V, 3)`` unit vertex normals: the area-weighted sum of the adjacent face normals
    (zero for a vertex in no triangle).

    Example:
        >>> v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
        >>> vertex_normals(v, np.array([[0, 1, 2]])).tolist()
        [[0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0]]
    """
    fn = face_normals(vertices, faces, unit=False)
    vn = np.zeros_like(np.asarray(vertices, dtype=fn.dtype))
    np.add.at(vn, np.asarray(faces).reshape(-1), np.repeat(fn, 3, axis=0))
    return vn / np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-300)


def top_k(values, k: int | None = None, threshold: float | None = None) -> list[int]:
    """Indices of the ``k`` largest ``values`` (all with ``k=None``), largest first, ties in
    index order, keeping only those above ``threshold``.

    Args:
        values: ``(N,)`` numbers (a tensor or an array).
        k: how many at most.
        threshold: keep values strictly above it (``None``: keep all).

    Example:
        >>> top_k([0.1, 0.7, 0.0, 0.7], 2)
        [1, 3]
        >>> top_k(torch.tensor([0.1, 0.7, 0.0]), threshold=0.05)
        [1, 0]
    """
    if isinstance(values, Tensor):
        values = values.detach().cpu().double().numpy()
    w = np.asarray(values, dtype=np.float64).reshape(-1)
    order = np.argsort(-w, kind="stable")
    if threshold is not None:
        order = order[w[order] > threshold]
    return [int(i) for i in order[:k]]
