"""Rig loaders and writers.

Formats read by :func:`load_rig`:

* our ``.npz`` (the keys of ``ict_face.npz``: ``neutral (V,3)``, ``deltas (N,V,3)``, ``names (N,)``,
  ``faces (F,3)``, optional ``landmarks_<scheme> (K,)``, optional ``units``);
* an ICT FaceKit ``FaceXModel`` folder in the kit's own layout (``generic_neutral_mesh.obj``,
  ``vertex_indices.json``, one OBJ per expression);
* a folder of OBJ files: ``neutral.obj`` plus one OBJ per shape, the file stem is the name;
* ``"builtin"``: the rig the project makes itself (:mod:`torchface.builtin`).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from torchface.core.rig import BlendshapeRig
from torchface.io.obj import read_obj

__all__ = ["load_rig", "save_rig", "ICT_FACE_VERTICES"]

#: vertices 0..9408 and polygons 0..9229 of the ICT FaceKit are its face region (the kit's
#: README, "Face" geometry)
ICT_FACE_VERTICES = 9409
ICT_FACE_POLYGONS = 9230


def load_rig(
    path,
    *,
    expressions: Sequence[str] | None = None,
    region: str | None = "face",
    dtype: torch.dtype = torch.float32,
    device=None,
) -> BlendshapeRig:
    """Load a blendshape rig.

    Args:
        path: a ``.npz`` file, an ICT FaceKit ``FaceXModel`` folder, a folder of OBJs, or
            ``"builtin"``.
        expressions: for folders, load only these shapes (in this order); default all (for the
            ICT kit, every expression its ``vertex_indices.json`` lists).
        region: for the ICT kit folder, ``"face"`` keeps the face region (vertices 0..9408,
            as in ``ict_face.npz``); ``None`` keeps the whole head. Ignored elsewhere.
        dtype, device: of the returned rig's buffers.

    Returns:
        :class:`~torchface.core.rig.BlendshapeRig`.

    Raises:
        FileNotFoundError: the path or a listed expression OBJ is missing (named).
        ValueError: topology mismatch, NaN/Inf, no shapes, duplicate names, wrong shapes (the
            message names the file and the problem).
    """
    if isinstance(path, str) and path == "builtin":
        from torchface.builtin import load_builtin_rig

        rig = load_builtin_rig()
    else:
        p = Path(path)
        if not p.exists():
            raise FileNotFoundError(f"{p}: no such rig file or folder")
        if p.is_dir():
            if (p / "vertex_indices.json").exists() and (p / "generic_neutral_mesh.obj").exists():
                rig = _load_ict_folder(p, expressions, region)
            elif (p / "neutral.obj").exists():
                rig = _load_obj_folder(p, expressions)
            else:
                raise ValueError(
                    f"{p}: not a rig folder (expected neutral.obj plus one OBJ per shape, or an "
                    "ICT FaceKit folder with generic_neutral_mesh.obj and vertex_indices.json)"
                )
        elif p.suffix.lower() == ".npz":
            rig = _load_npz(p)
        else:
            raise ValueError(f"{p}: unknown rig format (expected .npz, a folder, or 'builtin')")
    return rig.to(device=device, dtype=dtype)


def _load_npz(p: Path) -> BlendshapeRig:
    try:
        data = np.load(p, allow_pickle=False)
    except Exception as exc:  # zipfile / pickle errors
        raise ValueError(f"{p}: cannot read as .npz ({exc})") from None
    missing = [k for k in ("neutral", "deltas") if k not in data.files]
    if missing:
        raise ValueError(f"{p}: missing key(s) {missing} (a rig .npz needs neutral and deltas)")
    neutral, deltas = data["neutral"], data["deltas"]
    names = [str(n) for n in data["names"]] if "names" in data.files else None
    faces = data["faces"] if "faces" in data.files else None
    landmarks = {k[len("landmarks_") :]: data[k] for k in data.files if k.startswith("landmarks_")}
    units = str(data["units"]) if "units" in data.files else None
    if units is None and "meta_json" in data.files:
        try:
            meta = json.loads(str(data["meta_json"]))
            units = "cm" if "centimetre" in str(meta.get("units", "")) else meta.get("units")
        except (ValueError, TypeError):
            units = None
    return _build(p, neutral, deltas, faces, names, landmarks, units or "unknown")


def _build(p, neutral, deltas, faces, names, landmarks, units) -> BlendshapeRig:
    neutral = np.asarray(neutral)
    deltas = np.asarray(deltas)
    if neutral.ndim != 2 or neutral.shape[-1] != 3:
        raise ValueError(f"{p}: neutral must be (V, 3), got {neutral.shape}")
    if deltas.ndim != 3 or deltas.shape[1:] != neutral.shape:
        raise ValueError(
            f"{p}: deltas must be (N, V, 3) with V = {neutral.shape[0]}, got {deltas.shape} "
            "(topology mismatch between the neutral and the shapes?)"
        )
    try:
        return BlendshapeRig(
            torch.from_numpy(neutral.astype(np.float32)),
            torch.from_numpy(deltas.astype(np.float32)),
            None if faces is None else torch.from_numpy(np.asarray(faces).astype(np.int64)),
            names,
            {k: torch.from_numpy(np.asarray(v).astype(np.int64)) for k, v in landmarks.items()},
            units,
        )
    except ValueError as exc:
        raise ValueError(f"{p}: {exc}") from None


def _load_ict_folder(p: Path, expressions, region) -> BlendshapeRig:
    meta = json.loads((p / "vertex_indices.json").read_text())
    listed = list(meta.get("expressions", []))
    names = list(expressions) if expressions is not None else listed
    if not names:
        raise ValueError(f"{p}: vertex_indices.json lists no expressions")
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
        deltas.append(v - neutral)
    deltas = np.stack(deltas)
    landmarks = {}
    if "idx_to_landmark_verts" in meta:
        landmarks["ibug68"] = np.asarray(meta["idx_to_landmark_verts"], dtype=np.int64)
    if region == "face":
        n = ICT_FACE_VERTICES
        neutral, deltas = neutral[:n], deltas[:, :n]
        faces = faces[polys < ICT_FACE_POLYGONS]
        landmarks = {k: v for k, v in landmarks.items() if (v < n).all()}
    elif region is not None:
        raise ValueError(f"region must be 'face' or None, got {region!r}")
    return _build(p, neutral, deltas, faces, names, landmarks, "cm")


def _load_obj_folder(p: Path, expressions) -> BlendshapeRig:
    neutral, faces = read_obj(p / "neutral.obj")
    if expressions is None:
        files = sorted(f for f in p.glob("*.obj") if f.name != "neutral.obj")
    else:
        files = [p / f"{n}.obj" for n in expressions]
    if not files:
        raise ValueError(f"{p}: no shape OBJs beside neutral.obj (the rig would be empty)")
    deltas, names = [], []
    for f in files:
        if not f.exists():
            raise FileNotFoundError(f"{f}: shape OBJ is missing")
        v, fc = read_obj(f)
        if v.shape != neutral.shape:
            raise ValueError(
                f"{f}: {len(v)} vertices, but neutral.obj has {len(neutral)} (topology mismatch)"
            )
        if fc.shape != faces.shape or not np.array_equal(fc, faces):
            raise ValueError(f"{f}: faces differ from neutral.obj (topology mismatch)")
        deltas.append(v - neutral)
        names.append(f.stem)
    landmarks = {}
    lm = p / "landmarks.json"
    if lm.exists():
        landmarks = {
            k: np.asarray(v, dtype=np.int64) for k, v in json.loads(lm.read_text()).items()
        }
    return _build(p, neutral, np.stack(deltas), faces, names, landmarks, "unknown")


def save_rig(rig: BlendshapeRig, path) -> Path:
    """Write ``rig`` as our ``.npz`` (readable by :func:`load_rig` and ``numpy.load``).

    Keys: ``neutral`` ``(V,3)`` float32, ``deltas`` ``(N,V,3)`` float32, ``names``, ``faces``
    ``(F,3)`` int32, ``landmarks_<name>`` ``(K,)`` int32, ``units``. Returns the path.
    """
    path = Path(path)
    if path.suffix != ".npz":
        path = path.with_suffix(".npz")
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {
        "neutral": rig.neutral.detach().cpu().float().numpy(),
        "deltas": rig.deltas.detach().cpu().float().numpy(),
        "names": np.array(rig.names),
        "faces": rig.faces.detach().cpu().numpy().astype(np.int32),
        "units": np.array(rig.units),
    }
    for k, v in rig.landmarks.items():
        arrays[f"landmarks_{k}"] = v.detach().cpu().numpy().astype(np.int32)
    np.savez_compressed(path, **arrays)
    return path
