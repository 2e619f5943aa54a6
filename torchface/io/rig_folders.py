"""Rigs as folders of OBJ files: the ICT FaceKit's ``FaceXModel`` layout, and ours.

* The ICT kit: ``generic_neutral_mesh.obj``, ``vertex_indices.json`` (the expressions and the
  iBUG 68 landmark vertices), one OBJ per expression; a partial kit loads the expressions
  present. ``region="face"`` keeps the face region (:data:`ICT_FACE_VERTICES`).
* Ours: ``neutral.obj`` (any case) plus one OBJ per shape, the file stem is the name; optional
  ``landmarks.json`` (:func:`read_landmarks_json`) and ``units.txt`` (one word: ``m``, ``cm``
  or ``mm``).

Memory: the rig's size is known from the neutral's vertex count and the number of shape files
before any shape file is parsed, and a rig larger than the cap
(:func:`~torchface.io.rig_checks.rig_byte_cap`: 1 GiB, ``$TORCHFACE_MAX_RIG_MB`` or
``load_rig(max_mb=...)``) is refused then (the neutral is read only up to the vertex count
the cap allows; a shape file only up to the neutral's vertex and triangle counts). The shapes
are filled one by one into one float32 array (float64 when that is the dtype asked for), and
JSON files are read up to an eighth of the cap.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import torch

import torchface.io.obj as _obj
from torchface.core.rig import BlendshapeRig
from torchface.io.obj import ObjLimitError, read_obj
from torchface.io.rig_checks import (
    RAISE_HINT,
    UNITS,
    ShapeStack,
    build_rig,
    check_landmarks,
    check_vertex_order,
    mb_text,
    rig_byte_cap,
    storage_dtype,
    too_large,
    vertex_index_array,
)

__all__ = [
    "ICT_FACE_POLYGONS",
    "ICT_FACE_VERTICES",
    "find_neutral_obj",
    "is_ict_folder",
    "load_ict_folder",
    "load_obj_folder",
    "read_landmarks_json",
]

#: vertices 0..9408 and polygons 0..9229 of the ICT FaceKit are its face region (the kit's
#: README, "Face" geometry)
ICT_FACE_VERTICES = 9409
ICT_FACE_POLYGONS = 9230


def is_ict_folder(p: Path) -> bool:
    """``True`` for a folder in the ICT FaceKit's layout."""
    return (p / "vertex_indices.json").exists() and (p / "generic_neutral_mesh.obj").exists()


def _obj_files(p: Path) -> list[Path]:
    return sorted(f for f in p.iterdir() if f.suffix.lower() == ".obj" and f.is_file())


def find_neutral_obj(p: Path) -> Path | None:
    """``neutral.obj`` (any case) of the folder ``p``, or ``None``; two of them are an error."""
    hits = [f for f in _obj_files(p) if f.stem.lower() == "neutral"]
    if len(hits) > 1:
        raise ValueError(
            f"{p}: {len(hits)} neutral meshes ({', '.join(f.name for f in hits)}); keep one"
        )
    return hits[0] if hits else None


def _read_json(f: Path, max_bytes: int | None = None):
    """The JSON of ``f``, read when it is at most an eighth of the cap (parsed JSON takes
    several times its text)."""
    limit = max(1 << 20, rig_byte_cap(max_bytes) // 8)
    size = f.stat().st_size
    if size > limit:
        raise ValueError(f"{f}: {mb_text(size)} MB of JSON, more than the {mb_text(limit)} MB "
                         f"a rig's JSON file is read up to (an eighth of the rig's cap; "
                         f"{RAISE_HINT})")
    try:
        return json.loads(f.read_text(encoding="utf-8"))
    except (ValueError, UnicodeDecodeError) as exc:
        raise ValueError(f"{f}: not valid JSON ({exc})") from None


def _read_neutral(p: Path, f: Path, n_shapes: int, itemsize: int, cap: int, **kw):
    """The neutral OBJ ``f`` of a rig of ``n_shapes`` shapes, read only up to the vertex count
    the cap allows (neutral and shapes in ``itemsize``-byte floats)."""
    per_vertex = (max(n_shapes, 1) + 1) * 3 * itemsize
    vmax = cap // per_vertex
    try:
        return read_obj(f, max_vertices=vmax, max_bytes=max(_obj.MAX_OBJ_BYTES, cap), **kw)
    except ObjLimitError:
        raise ValueError(
            f"{p}: {n_shapes} shapes of {f.name}'s vertices (more than {vmax}) take more than "
            f"the {mb_text(cap)} MB a rig is read up to as float{itemsize * 8} ({RAISE_HINT})"
        ) from None


def _check_size(p: Path, n_shapes: int, n_vertices: int, itemsize: int, cap: int) -> None:
    nbytes = (n_shapes + 1) * n_vertices * 3 * itemsize
    if nbytes > cap:
        raise too_large(p, f"{n_shapes} shapes of {n_vertices} vertices take", nbytes, cap,
                        f" as float{itemsize * 8}")


def _read_shape(f: Path, neutral: np.ndarray, faces: np.ndarray, mismatch: str, cap: int):
    """A shape OBJ, read only up to the neutral's vertex and triangle counts."""
    try:
        return read_obj(f, max_vertices=len(neutral), max_triangles=len(faces),
                        max_bytes=max(_obj.MAX_OBJ_BYTES, cap))
    except ObjLimitError as exc:
        if exc.what == "vertices":
            raise ValueError(f"{f}: more than the {len(neutral)} vertices of {mismatch}") \
                from None
        raise ValueError(f"{f}: more than the {len(faces)} triangles of {mismatch}") from None


def load_ict_folder(p: Path, expressions, region, *, max_bytes: int | None = None,
                    dtype=torch.float32) -> BlendshapeRig:
    """The rig of an ICT FaceKit folder (see :func:`torchface.io.rigs.load_rig`; ``max_bytes``:
    the cap, default :func:`~torchface.io.rig_checks.rig_byte_cap`; ``dtype``: the one asked
    for, float64 keeps the shapes in float64, else float32)."""
    cap = rig_byte_cap(max_bytes)
    st = storage_dtype(dtype)
    if region not in ("face", None):
        raise ValueError(f"region must be 'face' or None, got {region!r}")
    vi = p / "vertex_indices.json"
    meta = _read_json(vi, cap)
    if not isinstance(meta, dict):
        raise ValueError(
            f"{vi}: expected a JSON object with 'expressions' (a list of names) and "
            f"'idx_to_landmark_verts', got a {type(meta).__name__}"
        )
    listed = meta.get("expressions", [])
    if not isinstance(listed, list) or not all(isinstance(n, str) for n in listed):
        raise ValueError(f"{vi}: 'expressions' must be a list of expression names")
    if expressions is not None:
        names = list(expressions)
    else:
        names = [n for n in listed if (p / f"{n}.obj").exists()]
        missing = [n for n in listed if n not in names]
        if missing and names:
            warnings.warn(
                f"{p}: a partial kit: {len(missing)} of the {len(listed)} listed expressions "
                f"have no OBJ ({', '.join(missing[:5])}{', ...' if len(missing) > 5 else ''}); "
                f"loading the {len(names)} present", UserWarning, stacklevel=3)
        elif missing:
            raise FileNotFoundError(
                f"{p}: none of the {len(listed)} expressions vertex_indices.json lists has an "
                f"OBJ (e.g. {missing[0]}.obj)"
            )
    if not names:
        raise ValueError(f"{vi}: lists no expressions")
    neutral_file = p / "generic_neutral_mesh.obj"
    if region is None:
        neutral, faces, polys = _read_neutral(p, neutral_file, len(names), st.itemsize, cap,
                                              return_polygons=True)
        keep = len(neutral)
    else:
        neutral, faces, polys = read_obj(neutral_file, return_polygons=True,
                                         max_bytes=max(_obj.MAX_OBJ_BYTES, cap))
        keep = ICT_FACE_VERTICES
        if len(neutral) < keep:
            raise ValueError(f"{p}: the neutral has {len(neutral)} vertices, fewer than the "
                             f"kit's {keep}-vertex face region (pass region=None)")
    _check_size(p, len(names), keep, st.itemsize, cap)
    stack = ShapeStack(len(names), keep, st)
    for i, name in enumerate(names):
        f = p / f"{name}.obj"
        if not f.exists():
            raise FileNotFoundError(
                f"{f}: expression {name!r} is listed but its OBJ is missing "
                "(pass expressions=[...] to load a subset)"
            )
        v, fc = _read_shape(f, neutral, faces,
                            "generic_neutral_mesh.obj (the topology differs)", cap)
        if v.shape != neutral.shape or not np.array_equal(fc, faces):
            raise ValueError(f"{f}: topology differs from generic_neutral_mesh.obj")
        check_vertex_order(neutral, faces, v, name=str(f))
        stack.put(i, (v - neutral)[:keep])
    landmarks = {}
    if "idx_to_landmark_verts" in meta:
        ids = vertex_index_array(vi, "idx_to_landmark_verts",
                                 np.asarray(meta["idx_to_landmark_verts"]))
        # checked on the whole head: ids past it (or an ibug68 of other than 68) are an error
        landmarks = check_landmarks(vi, {"ibug68": ids}, len(neutral))
    if region == "face":
        faces = faces[polys < ICT_FACE_POLYGONS]
        for k, v in list(landmarks.items()):
            if v.size and (v >= keep).any():
                j = int(np.flatnonzero(v >= keep)[0])
                warnings.warn(
                    f"{vi}: landmarks {k!r} leave the kit's face region (entry {j} is vertex "
                    f"{int(v[j])}, the region is 0..{keep - 1}): dropped; pass region=None "
                    "to keep them", UserWarning, stacklevel=3)
                del landmarks[k]
    return build_rig(p, stack.cast(neutral[:keep]), stack.array, faces, names, landmarks, "cm")


def read_landmarks_json(f: Path, max_bytes: int | None = None) -> dict[str, np.ndarray]:
    """A ``landmarks.json``: ``{"set": [ids]}`` or a plain list of the 68 iBUG points (ranges
    and counts are checked with the rig: :func:`~torchface.io.rig_checks.check_landmarks`)."""
    data = _read_json(f, max_bytes)
    if isinstance(data, list):
        if len(data) != 68:
            raise ValueError(
                f"{f}: a plain list means the 68 iBUG landmarks, got {len(data)} entries; "
                'for another set write {"name": [vertex ids]}'
            )
        data = {"ibug68": data}
    if not isinstance(data, dict):
        raise ValueError(f'{f}: expected {{"ibug68": [vertex ids], ...}} or a list of 68 '
                         f"vertex ids, got a {type(data).__name__}")
    out = {}
    for k, v in data.items():
        if not isinstance(v, list) or not all(
            isinstance(x, int) and not isinstance(x, bool) for x in v
        ):
            raise ValueError(f"{f}: landmark set {k!r} must be a list of integer vertex ids")
        out[str(k)] = np.asarray(v, dtype=np.int64)
    return out


def _read_units(f: Path) -> str:
    try:
        text = f.read_text(encoding="utf-8").strip()
    except UnicodeDecodeError:
        text = "?"
    if text not in UNITS:
        raise ValueError(f"{f}: expected one of {', '.join(UNITS)} (the rig's length unit), "
                         f"got {text[:20]!r}")
    return text


def load_obj_folder(p: Path, neutral_file: Path, expressions, *, max_bytes: int | None = None,
                    dtype=torch.float32) -> BlendshapeRig:
    """The rig of a folder of OBJs: ``neutral_file`` and one OBJ per shape (``max_bytes``,
    ``dtype``: as for :func:`load_ict_folder`)."""
    cap = rig_byte_cap(max_bytes)
    st = storage_dtype(dtype)
    if expressions is None:
        files = [f for f in _obj_files(p) if f != neutral_file]
    else:
        by_stem = {f.stem: f for f in _obj_files(p)}
        files = [by_stem.get(n, p / f"{n}.obj") for n in expressions]
    neutral, faces = _read_neutral(p, neutral_file, len(files), st.itemsize, cap)
    if not files:
        raise ValueError(f"{p}: no shape OBJs beside {neutral_file.name} (the rig would be empty)")
    _check_size(p, len(files), len(neutral), st.itemsize, cap)
    stack = ShapeStack(len(files), len(neutral), st)
    names = []
    for i, f in enumerate(files):
        if not f.exists():
            raise FileNotFoundError(f"{f}: shape OBJ is missing")
        v, fc = _read_shape(f, neutral, faces, f"{neutral_file.name} (topology mismatch)", cap)
        if v.shape != neutral.shape:
            raise ValueError(
                f"{f}: {len(v)} vertices, but {neutral_file.name} has {len(neutral)} "
                "(topology mismatch)"
            )
        if fc.shape != faces.shape or not np.array_equal(fc, faces):
            raise ValueError(f"{f}: faces differ from {neutral_file.name} (topology mismatch)")
        check_vertex_order(neutral, faces, v, name=str(f))
        stack.put(i, v - neutral)
        names.append(f.stem)
    landmarks = {}
    lm = p / "landmarks.json"
    if lm.exists():
        landmarks = read_landmarks_json(lm, cap)
    units = _read_units(p / "units.txt") if (p / "units.txt").exists() else "unknown"
    return build_rig(p, stack.cast(neutral), stack.array, faces, names, landmarks, units)
