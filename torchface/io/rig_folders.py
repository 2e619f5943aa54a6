"""Rigs as folders of OBJ files: the ICT FaceKit's ``FaceXModel`` layout, and ours.

* The ICT kit: ``generic_neutral_mesh.obj``, ``vertex_indices.json`` (the expressions and the
  iBUG 68 landmark vertices), one OBJ per expression; a partial kit loads the expressions
  present. ``region="face"`` keeps the face region (:data:`ICT_FACE_VERTICES`).
* Ours: ``neutral.obj`` (any case) plus one OBJ per shape, the file stem is the name; optional
  ``landmarks.json`` (:func:`read_landmarks_json`) and ``units.txt`` (one word: ``m``, ``cm``
  or ``mm``).
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np

from torchface.core.rig import BlendshapeRig
from torchface.io.obj import read_obj
from torchface.io.rig_checks import UNITS, build_rig, check_vertex_order, vertex_index_array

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


def _read_json(f: Path):
    try:
        return json.loads(f.read_text(encoding="utf-8"))
    except (ValueError, UnicodeDecodeError) as exc:
        raise ValueError(f"{f}: not valid JSON ({exc})") from None


def load_ict_folder(p: Path, expressions, region) -> BlendshapeRig:
    """The rig of an ICT FaceKit folder (see :func:`torchface.io.rigs.load_rig`)."""
    vi = p / "vertex_indices.json"
    meta = _read_json(vi)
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
    neutral, faces, polys = read_obj(p / "generic_neutral_mesh.obj", return_polygons=True)
    deltas = []
    for name in names:
        f = p / f"{name}.obj"
        if not f.exists():
            raise FileNotFoundError(
                f"{f}: expression {name!r} is listed but its OBJ is missing "
                "(pass expressions=[...] to load a subset)"
            )
        v, fc = read_obj(f)
        if v.shape != neutral.shape or not np.array_equal(fc, faces):
            raise ValueError(f"{f}: topology differs from generic_neutral_mesh.obj")
        check_vertex_order(neutral, faces, v, name=str(f))
        deltas.append(v - neutral)
    deltas = np.stack(deltas)
    landmarks = {}
    if "idx_to_landmark_verts" in meta:
        landmarks["ibug68"] = vertex_index_array(vi, "idx_to_landmark_verts",
                                       np.asarray(meta["idx_to_landmark_verts"]))
    if region == "face":
        n = ICT_FACE_VERTICES
        if len(neutral) < n:
            raise ValueError(f"{p}: the neutral has {len(neutral)} vertices, fewer than the "
                             f"kit's {n}-vertex face region (pass region=None)")
        neutral, deltas = neutral[:n], deltas[:, :n]
        faces = faces[polys < ICT_FACE_POLYGONS]
        landmarks = {k: v for k, v in landmarks.items() if v.size and (v < n).all()}
    elif region is not None:
        raise ValueError(f"region must be 'face' or None, got {region!r}")
    return build_rig(p, neutral, deltas, faces, names, landmarks, "cm")


def read_landmarks_json(f: Path) -> dict[str, np.ndarray]:
    """A ``landmarks.json``: ``{"set": [ids]}`` or a plain list of the 68 iBUG points."""
    data = _read_json(f)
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


def load_obj_folder(p: Path, neutral_file: Path, expressions) -> BlendshapeRig:
    """The rig of a folder of OBJs: ``neutral_file`` and one OBJ per shape."""
    neutral, faces = read_obj(neutral_file)
    if expressions is None:
        files = [f for f in _obj_files(p) if f != neutral_file]
    else:
        by_stem = {f.stem: f for f in _obj_files(p)}
        files = [by_stem.get(n, p / f"{n}.obj") for n in expressions]
    if not files:
        raise ValueError(f"{p}: no shape OBJs beside {neutral_file.name} (the rig would be empty)")
    deltas, names = [], []
    for f in files:
        if not f.exists():
            raise FileNotFoundError(f"{f}: shape OBJ is missing")
        v, fc = read_obj(f)
        if v.shape != neutral.shape:
            raise ValueError(
                f"{f}: {len(v)} vertices, but {neutral_file.name} has {len(neutral)} "
                "(topology mismatch)"
            )
        if fc.shape != faces.shape or not np.array_equal(fc, faces):
            raise ValueError(f"{f}: faces differ from {neutral_file.name} (topology mismatch)")
        check_vertex_order(neutral, faces, v, name=str(f))
        deltas.append(v - neutral)
        names.append(f.stem)
    landmarks = {}
    lm = p / "landmarks.json"
    if lm.exists():
        landmarks = read_landmarks_json(lm)
    units = _read_units(p / "units.txt") if (p / "units.txt").exists() else "unknown"
    return build_rig(p, neutral, np.stack(deltas), faces, names, landmarks, units)
