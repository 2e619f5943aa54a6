"""Wavefront OBJ: the little of it a blendshape rig needs (vertex positions and polygons).

Kept apart from geometry (the trimesh ``exchange`` split). Polygons are fan-triangulated
``(a, b, c), (a, c, d), ...``, the same rule the ICT FaceKit npz files used, so a quad mesh read
here has the triangle list of ``ict_face.npz``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["ObjLimitError", "read_obj", "write_obj"]


#: OBJ files larger than this are refused before reading (a face rig's OBJ is a few MB; the
#: ICT head, 26,719 vertices, is 2 MB). Raise it for a larger scan; the rig folder loaders
#: read files up to the larger of this and the rig's cap (``TORCHFACE_MAX_RIG_MB``).
MAX_OBJ_BYTES = 1 << 30
#: a longer line is not an OBJ line (the longest real ones, faces of big polygons, are < 1 KB)
MAX_LINE_BYTES = 1 << 16


class ObjLimitError(ValueError):
    """:func:`read_obj` met more vertices than ``max_vertices`` (``what == "vertices"``) or
    more triangles than ``max_triangles`` (``"triangles"``), and stopped reading there."""

    def __init__(self, message: str, what: str):
        super().__init__(message)
        self.what = what


def read_obj(path, *, return_polygons: bool = False, max_vertices: int | None = None,
             max_triangles: int | None = None, max_bytes: int | None = None):
    """Read an OBJ file's vertices and faces.

    Args:
        path: the ``.obj`` file.
        return_polygons: also return ``(F,)`` int64, the index of the polygon (``f`` line,
            0-based) each triangle came from.
        max_vertices, max_triangles: stop with :class:`ObjLimitError` at the first vertex
            (triangle) past this many (a rig loader's bound: the neutral's counts, or what
            its memory cap allows), so a file that cannot fit is not read to its end.
        max_bytes: the largest file read (default :data:`MAX_OBJ_BYTES`; the rig loaders pass
            the rig's cap where that is larger).

    Returns:
        ``vertices`` ``(V, 3)`` float64 (the file's units) and ``faces`` ``(F, 3)`` int64,
        0-based, polygons fan-triangulated (and the polygon index, if asked). Texture and
        normal indices (``f 1/2/3``) are ignored; tokens may be separated by spaces or tabs.

    Raises:
        FileNotFoundError: no such file.
        ValueError: the file is larger than ``max_bytes`` (:data:`MAX_OBJ_BYTES`) or has a
            line longer than :data:`MAX_LINE_BYTES` (checked before the data is held in
            memory); more vertices or triangles than ``max_vertices`` / ``max_triangles``
            (:class:`ObjLimitError`); no vertices, malformed lines, face indices out of range,
            NaN/Inf. The message names the file (and the line).
    """
    path = Path(path)
    _check_size(path, max_bytes)
    coords, faces, polys, nverts = _parse(path, max_vertices, max_triangles)
    if not nverts:
        raise ValueError(f"{path}: no vertices ('v' lines) in the OBJ file")
    v, f = _checked_arrays(path, coords, faces)
    if return_polygons:
        return v, f, np.frombuffer(polys, dtype=np.int64)
    return v, f


def _check_size(path: Path, max_bytes: int | None) -> None:
    """Refuse a missing file, or one larger than ``max_bytes``, before it is read."""
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such OBJ file")
    size = path.stat().st_size
    limit = MAX_OBJ_BYTES if max_bytes is None else int(max_bytes)
    if size > limit:
        raise ValueError(
            f"{path}: {size / 2**20:.0f} MB is larger than the {limit / 2**20:.0f} MB "
            "an OBJ face mesh is read up to (raise torchface.io.obj.MAX_OBJ_BYTES for a bigger "
            "mesh; for a rig folder, TORCHFACE_MAX_RIG_MB or --max-rig-mb)"
        )


def _parse(path: Path, max_vertices: int | None, max_triangles: int | None):
    """The ``v`` and ``f`` lines as flat typed arrays: coordinates, triangles, polygon ids."""
    from array import array

    # flat typed arrays: 8 bytes a number, where lists of Python floats take 4 times that
    coords = array("d")
    faces = array("q")
    polys = array("q")
    npoly = 0
    nverts = 0
    with open(path, "rb") as fh:
        for lineno, raw in _vf_lines(fh, path):
            toks = raw.split()
            if toks[0] == b"v":
                _add_vertex(coords, toks, raw, path, lineno)
                nverts += 1
                if max_vertices is not None and nverts > max_vertices:
                    raise ObjLimitError(f"{path}:{lineno}: more than {max_vertices} vertices",
                                        "vertices")
            elif toks[0] == b"f":
                _add_face(faces, polys, npoly, nverts, toks, raw, path, lineno)
                npoly += 1
                if max_triangles is not None and len(polys) > max_triangles:
                    raise ObjLimitError(f"{path}:{lineno}: more than {max_triangles} triangles",
                                        "triangles")
    return coords, faces, polys, nverts


def _vf_lines(fh, path: Path):
    """``(line number, raw line)`` of each ``v`` and ``f`` line of ``fh``, lengths checked."""
    lineno = 0
    while True:
        raw = fh.readline(MAX_LINE_BYTES + 1)
        if not raw:
            break
        lineno += 1
        if len(raw) > MAX_LINE_BYTES:
            raise ValueError(
                f"{path}:{lineno}: a line longer than {MAX_LINE_BYTES} bytes (not an OBJ "
                "file?)"
            )
        head = raw[:2]
        if head not in (b"v ", b"v\t", b"f ", b"f\t"):
            continue
        yield lineno, raw


def _add_vertex(coords, toks, raw: bytes, path: Path, lineno: int) -> None:
    """Append a ``v`` line's x y z to ``coords``."""
    if len(toks) < 4:
        raise ValueError(f"{path}:{lineno}: a 'v' line needs x y z")
    try:
        coords.extend((float(toks[1]), float(toks[2]), float(toks[3])))
    except ValueError:
        raise ValueError(
            f"{path}:{lineno}: malformed vertex line {_show(raw)}"
        ) from None


def _add_face(faces, polys, npoly: int, nverts: int, toks, raw: bytes, path: Path,
              lineno: int) -> None:
    """Append an ``f`` line's fan triangles (0-based) to ``faces``, ``npoly`` to ``polys``."""
    try:
        idx = [int(tok.split(b"/", 1)[0]) for tok in toks[1:]]
    except ValueError:
        raise ValueError(
            f"{path}:{lineno}: malformed face line {_show(raw)}"
        ) from None
    if len(idx) < 3:
        raise ValueError(f"{path}:{lineno}: a face needs 3 or more vertices")
    # OBJ allows negative (relative) indices; 0 is never valid
    if 0 in idx:
        raise ValueError(f"{path}:{lineno}: face index 0 (OBJ indices start at 1)")
    idx = [i - 1 if i > 0 else nverts + i for i in idx]
    for k in range(1, len(idx) - 1):
        faces.extend((idx[0], idx[k], idx[k + 1]))
        polys.append(npoly)


def _checked_arrays(path: Path, coords, faces):
    """``(V, 3)`` vertices and ``(F, 3)`` faces viewing the typed arrays, checked."""
    # views of the typed arrays (writable, they own the memory): no second copy of the mesh
    v = np.frombuffer(coords, dtype=np.float64).reshape(-1, 3)
    if not np.isfinite(v).all():
        raise ValueError(f"{path}: vertex positions contain NaN or Inf")
    f = np.frombuffer(faces, dtype=np.int64).reshape(-1, 3)
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        raise ValueError(f"{path}: face indices outside 1..{len(v)}")
    return v, f


def _show(raw: bytes) -> str:
    text = raw.decode("utf-8", "replace").strip()
    return repr(text if len(text) <= 80 else text[:77] + "...")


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
