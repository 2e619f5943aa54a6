"""Meshes as arrays: the accepted input forms, and the checks a mesh must pass before
registration or deformation transfer."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from torchface.geometry.mesh import edge_use_counts, to_numpy

__all__ = ["as_mesh_arrays", "check_mesh"]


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
    v = to_numpy(v)
    f = to_numpy(f, np.int64)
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
    _, counts = edge_use_counts(faces)
    if (counts > 2).any():
        raise ValueError(
            f"{name} is non-manifold: {int((counts > 2).sum())} edges are shared by more than "
            "two triangles"
        )

