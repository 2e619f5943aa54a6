"""Wavefront OBJ: the little of it a blendshape rig needs (vertex positions and polygons).

Kept apart from geometry (the trimesh ``exchange`` split). Polygons are fan-triangulated
``(a, b, c), (a, c, d), ...``, the same rule the ICT FaceKit npz files used, so a quad mesh read
here has the triangle list of ``ict_face.npz``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["read_obj", "write_obj"]


def read_obj(path, *, return_polygons: bool = False):
    """Read an OBJ file's vertices and faces.

    Args:
        path: the ``.obj`` file.
        return_polygons: also return ``(F,)`` int64, the index of the polygon (``f`` line,
            0-based) each triangle came from.

    Returns:
        ``vertices`` ``(V, 3)`` float64 (the file's units) and ``faces`` ``(F, 3)`` int64,
        0-based, polygons fan-triangulated (and the polygon index, if asked). Texture and
        normal indices (``f 1/2/3``) are ignored.

    Raises:
        FileNotFoundError: no such file.
        ValueError: no vertices, malformed lines, face indices out of range, NaN/Inf.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such OBJ file")
    verts: list[str] = []
    faces: list[list[int]] = []
    polys: list[int] = []
    npoly = 0
    with open(path, encoding="utf-8", errors="replace") as fh:
        for lineno, line in enumerate(fh, 1):
            if line.startswith("v "):
                verts.append(line[2:])
            elif line.startswith("f "):
                try:
                    idx = [int(tok.split("/", 1)[0]) for tok in line[2:].split()]
                except ValueError:
                    raise ValueError(
                        f"{path}:{lineno}: malformed face line {line.strip()!r}"
                    ) from None
                if len(idx) < 3:
                    raise ValueError(f"{path}:{lineno}: a face needs 3 or more vertices")
                n = len(verts)
                # OBJ allows negative (relative) indices
                idx = [i - 1 if i > 0 else n + i for i in idx]
                for k in range(1, len(idx) - 1):
                    faces.append([idx[0], idx[k], idx[k + 1]])
                    polys.append(npoly)
                npoly += 1
    if not verts:
        raise ValueError(f"{path}: no vertices ('v' lines) in the OBJ file")
    try:
        v = np.array([s.split()[:3] for s in verts], dtype=np.float64)
    except ValueError:
        raise ValueError(f"{path}: malformed vertex line") from None
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"{path}: every 'v' line needs x y z")
    if not np.isfinite(v).all():
        raise ValueError(f"{path}: vertex positions contain NaN or Inf")
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        raise ValueError(f"{path}: face indices outside 1..{len(v)}")
    if return_polygons:
        return v, f, np.asarray(polys, dtype=np.int64)
    return v, f


def write_obj(path, vertices, faces=None, *, precision: int = 6) -> Path:
    """Write vertices ``(V, 3)`` and triangles ``(F, 3)`` (0-based) as an OBJ file.

    Accepts numpy arrays or tensors (moved to CPU). Returns the path written.
    """
    path = Path(path)
    v = np.asarray(vertices.detach().cpu() if hasattr(vertices, "detach") else vertices)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"vertices must be (V, 3), got {v.shape}")
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w") as fh:
        fh.write("# written by torchface\n")
        np.savetxt(fh, v, fmt=f"v %.{precision}f %.{precision}f %.{precision}f")
        if faces is not None:
            f = np.asarray(faces.detach().cpu() if hasattr(faces, "detach") else faces)
            if f.size:
                np.savetxt(fh, f.reshape(-1, 3).astype(np.int64) + 1, fmt="f %d %d %d")
    return path
