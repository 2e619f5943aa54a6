"""Rig loaders and writers.

Formats read by :func:`load_rig`:

* our ``.npz`` (the keys of ``ict_face.npz``: ``neutral (V,3)``, ``deltas (N,V,3)``, ``names (N,)``,
  ``faces (F,3)``, optional ``landmarks_<scheme> (K,)``, optional ``units``);
* glTF 2.0 (``.glb`` / ``.gltf``): a mesh's morph targets (:mod:`torchface.io.gltf`);
* an ICT FaceKit ``FaceXModel`` folder in the kit's own layout (``generic_neutral_mesh.obj``,
  ``vertex_indices.json``, one OBJ per expression; a partial kit loads the expressions present);
* a folder of OBJ files: ``neutral.obj`` (any case: ``Neutral.obj``) plus one OBJ per shape,
  the file stem is the name; optional ``landmarks.json`` and ``units.txt``;
* ``"builtin"``: the rig the project makes itself (:mod:`torchface.builtin`).

``landmarks.json`` (OBJ folders) is either an object ``{"ibug68": [ids...], "eyes": [...]}``
(landmark set name -> 0-based vertex indices) or a plain list of 68 indices, the iBUG 68
points in iBUG order. ``units.txt`` holds one word, ``m``, ``cm`` or ``mm``.

Everything read is checked before it is used: declared array sizes against
:data:`MAX_RIG_BYTES` (before decompressing), dtypes (no pickled objects: every ``np.load``
runs with ``allow_pickle=False``), shapes, index ranges, NaN/Inf, magnitudes the requested
dtype can hold, shapes that are copies of the neutral, and shape files whose vertex order
differs from the neutral's. Each problem is one ``ValueError`` naming the file, the item and
what was expected.
"""

from __future__ import annotations

import json
import warnings
import zipfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from torchface.core.rig import BlendshapeRig
from torchface.io.npy import npy_header
from torchface.io.obj import read_obj

__all__ = ["load_rig", "save_rig", "ICT_FACE_VERTICES", "MAX_RIG_BYTES", "UNITS"]

#: vertices 0..9408 and polygons 0..9229 of the ICT FaceKit are its face region (the kit's
#: README, "Face" geometry)
ICT_FACE_VERTICES = 9409
ICT_FACE_POLYGONS = 9230

#: a rig whose arrays would take more memory than this is refused before they are read (the
#: ICT head with 53 shapes is 17 MB; 4 GB holds 1,000 shapes of a 300,000-vertex mesh)
MAX_RIG_BYTES = 4 << 30

#: length units a rig may declare
UNITS = ("m", "cm", "mm")


def load_rig(
    path,
    *,
    expressions: Sequence[str] | None = None,
    region: str | None = "face",
    units: str | None = None,
    mesh: str | None = None,
    dtype: torch.dtype = torch.float32,
    device=None,
) -> BlendshapeRig:
    """Load a blendshape rig.

    Args:
        path: a ``.npz`` file, a ``.glb`` / ``.gltf`` file, an ICT FaceKit ``FaceXModel``
            folder, a folder of OBJs, or ``"builtin"``.
        expressions: for folders, load only these shapes (in this order; a missing one is an
            error); default all (for the ICT kit, every expression its ``vertex_indices.json``
            lists whose OBJ is present, with a warning naming the missing ones).
        region: for the ICT kit folder, ``"face"`` keeps the face region (vertices 0..9408,
            as in ``ict_face.npz``); ``None`` keeps the whole head. Ignored elsewhere.
        units: declare the rig's length units (``"m"``, ``"cm"``, ``"mm"``), overriding what the
            file says (an OBJ folder's ``units.txt``, the ``.npz``'s ``units``, glTF's metre).
            A label: positions are not rescaled.
        mesh: for glTF, the name of the mesh whose morph targets are the shapes (default the
            mesh with the most targets).
        dtype, device: of the returned rig's buffers.

    Returns:
        :class:`~torchface.core.rig.BlendshapeRig`.

    Raises:
        FileNotFoundError: the path or a listed expression OBJ is missing (named).
        ValueError: an unknown format, a damaged or oversized file, topology mismatch, NaN/Inf,
            no shapes, duplicate names or neutrals, shapes in another vertex order, magnitudes
            ``dtype`` cannot hold (the message names the file and the problem).

    Warns:
        UserWarning: shapes that do not move any vertex (all-zero deltas); expressions of a
        partial ICT kit that are missing.
    """
    if units is not None and units not in UNITS:
        raise ValueError(f"units must be one of {UNITS}, got {units!r}")
    if isinstance(path, str) and path == "builtin":
        from torchface.builtin import load_builtin_rig

        rig = load_builtin_rig()
        where = "builtin"
    else:
        p = Path(path)
        where = p
        if not p.exists():
            raise FileNotFoundError(f"{p}: no such rig file or folder")
        if p.is_dir():
            if (p / "vertex_indices.json").exists() and (p / "generic_neutral_mesh.obj").exists():
                rig = _load_ict_folder(p, expressions, region)
            else:
                neutral = _find_neutral(p)
                if neutral is None:
                    raise ValueError(
                        f"{p}: not a rig folder (expected neutral.obj plus one OBJ per shape, "
                        "or an ICT FaceKit folder with generic_neutral_mesh.obj and "
                        "vertex_indices.json)"
                    )
                rig = _load_obj_folder(p, neutral, expressions)
        elif p.suffix.lower() == ".npz":
            rig = _load_npz(p)
        elif p.suffix.lower() in (".glb", ".gltf"):
            from torchface.io.gltf import read_gltf_rig

            d = read_gltf_rig(p, mesh=mesh)
            rig = _build(p, d["neutral"], d["deltas"], d["faces"], d["names"], {}, "m")
        else:
            raise ValueError(
                f"{p}: unknown rig format {p.suffix!r} (expected .npz, .glb, .gltf, a folder "
                "of OBJs, an ICT FaceKit folder, or 'builtin')"
            )
    if units is not None:
        rig.units = units
    _check_range(where, rig, dtype)
    _warn_zero_shapes(where, rig)
    return rig.to(device=device, dtype=dtype)


# -- checks -----------------------------------------------------------------------------------
def _check_range(where, rig: BlendshapeRig, dtype) -> None:
    """Eq (9) divides by ``s^2``, the shapes' mean squared displacement, kept in the rig's
    dtype: where it overflows (float16 past about 37 units of motion, float32 past about
    1e19) or underflows to 0, every fit returns zeros. Say so here, naming the fix."""
    if not dtype.is_floating_point:
        raise ValueError(f"dtype must be a floating-point dtype, got {dtype}")
    info = torch.finfo(dtype)
    d = rig.deltas.detach().double()
    s2 = float(d.square().sum() / (rig.num_vertices * rig.num_shapes))
    big = max(float(rig.neutral.abs().max()), float(d.abs().max()))
    if big >= info.max / 16 or s2 * 16 >= info.max:
        raise ValueError(
            f"{where}: positions and motions up to {big:.3g} (mean squared motion {s2:.3g}) "
            f"are too large for {dtype} (largest {info.max:.3g}): rescale the rig (other "
            "units) or load it as torch.float32 / torch.float64"
        )
    if 0 < s2 and s2 < info.tiny * 16:
        raise ValueError(
            f"{where}: the shapes' mean squared motion {s2:.3g} underflows {dtype}: rescale "
            "the rig (other units) or load it as torch.float64"
        )


def _warn_zero_shapes(where, rig: BlendshapeRig) -> None:
    flat = rig.deltas.detach().reshape(rig.num_shapes, -1)
    scale = float(flat.abs().max()) or 1.0
    zero = [rig.names[i] for i in range(rig.num_shapes)
            if float(flat[i].abs().max()) <= 1e-7 * scale]
    if zero:
        shown = ", ".join(zero[:8]) + (f" and {len(zero) - 8} more" if len(zero) > 8 else "")
        warnings.warn(
            f"{where}: {len(zero)} shape(s) do not move any vertex ({shown}); they can never "
            "be told apart from the neutral and fit to 0", UserWarning, stacklevel=3)


def check_vertex_order(neutral, faces, vertices, *, name="shape") -> float:
    """How far ``vertices`` is from sharing the neutral's vertex order: the median, over the
    triangles' edges, of ``|length / neutral length - 1|`` (a blendshape leaves most edges
    as they are: below 0.1 on every ICT shape; noise of 1 % of the ICT face's size gives
    about 0.8, of 1.3 % about 3; a scrambled order gives about 30).

    Raises:
        ValueError: (``name`` in the message) when that median is above 5.
    """
    v0 = np.asarray(neutral, np.float64)
    v1 = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    if f.size == 0 or len(v0) != len(v1):
        return 0.0
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    rng = np.random.default_rng(0)
    if len(e) > 200_000:
        e = e[rng.choice(len(e), 200_000, replace=False)]
    l0 = np.linalg.norm(v0[e[:, 0]] - v0[e[:, 1]], axis=1)
    l1 = np.linalg.norm(v1[e[:, 0]] - v1[e[:, 1]], axis=1)
    ok = l0 > 0
    if not ok.any():
        return 0.0
    change = float(np.median(np.abs(l1[ok] / l0[ok] - 1.0)))
    if change > 5.0:
        raise ValueError(
            f"{name}: its vertices are in another order than the neutral's (the triangles' "
            f"edges change length by {change:.0%} at the median; a blendshape moves few of "
            "them): export it with the neutral's vertex order"
        )
    return change


# -- .npz ------------------------------------------------------------------------------------
def _npz_members(p: Path) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
    """Shape and dtype of each array of a ``.npz``, from the headers only (no decompression
    of the data), with the declared sizes checked against :data:`MAX_RIG_BYTES`."""
    with open(p, "rb") as fh:
        magic = fh.read(6)
    if magic == b"\x93NUMPY":
        raise ValueError(
            f"{p}: this is a single .npy array, not a .npz archive (expected numpy.savez "
            "output with neutral and deltas; was a .npy renamed?)"
        )
    if not zipfile.is_zipfile(p):
        raise ValueError(f"{p}: not a .npz archive (expected a zip file from numpy.savez)")
    out = {}
    total = 0
    with zipfile.ZipFile(p) as z:
        for info in z.infolist():
            if not info.filename.endswith(".npy"):
                continue
            key = info.filename[:-4]
            total += info.file_size
            if total > MAX_RIG_BYTES:
                raise ValueError(
                    f"{p}: its arrays declare {total / 2**20:.0f} MB uncompressed, more than "
                    f"the {MAX_RIG_BYTES / 2**20:.0f} MB a rig is read up to "
                    "(torchface.io.rigs.MAX_RIG_BYTES)"
                )
            with z.open(info) as fh:
                shape, _, dt = npy_header(fh)
            nbytes = int(np.prod(shape, dtype=np.float64)) * dt.itemsize
            if nbytes > info.file_size + 4096:
                raise ValueError(
                    f"{p}: array {key!r} declares shape {shape} ({nbytes} bytes) but holds "
                    f"{info.file_size} bytes"
                )
            if dt.hasobject:
                raise ValueError(f"{p}: array {key!r} holds Python objects (pickles are "
                                 "refused); save plain numeric or string arrays")
            out[key] = (tuple(shape), dt)
    return out


def _load_npz(p: Path) -> BlendshapeRig:
    try:
        members = _npz_members(p)
        missing = [k for k in ("neutral", "deltas") if k not in members]
        if missing:
            raise ValueError(
                f"{p}: missing key(s) {missing} (a rig .npz needs neutral and deltas)"
            )
        with np.load(p, allow_pickle=False) as data:
            arrays = {k: data[k] for k in members}
    except ValueError as exc:
        if str(exc).startswith(str(p)):
            raise
        raise ValueError(f"{p}: cannot read as .npz ({exc})") from None
    except Exception as exc:  # zipfile, zlib, EOF errors of a damaged archive
        raise ValueError(f"{p}: cannot read as .npz ({type(exc).__name__}: {exc})") from None
    neutral, deltas = arrays["neutral"], arrays["deltas"]
    names = None
    if "names" in arrays:
        nm = arrays["names"]
        if nm.ndim != 1 or nm.dtype.kind not in "US":
            raise ValueError(
                f"{p}: names must be a 1-D array of strings, one per shape, got shape "
                f"{nm.shape} dtype {nm.dtype}"
            )
        names = [n.decode("utf-8", "replace") if isinstance(n, bytes) else str(n) for n in nm]
    faces = arrays.get("faces")
    landmarks = {k[len("landmarks_"):]: v for k, v in arrays.items()
                 if k.startswith("landmarks_")}
    units = None
    if "units" in arrays:
        u = arrays["units"]
        if u.ndim != 0 or u.dtype.kind not in "US":
            raise ValueError(f"{p}: units must be a 0-d string (e.g. 'cm'), got shape "
                             f"{u.shape} dtype {u.dtype}")
        units = str(u)
    if units is None and "meta_json" in arrays:
        try:
            meta = json.loads(str(arrays["meta_json"]))
            units = "cm" if "centimetre" in str(meta.get("units", "")) else meta.get("units")
        except (ValueError, TypeError, AttributeError):
            units = None
    return _build(p, neutral, deltas, faces, names, landmarks, str(units or "unknown"))


def _numeric(p, item, a, kinds="fiu") -> np.ndarray:
    a = np.asarray(a)
    if a.dtype.kind not in kinds:
        raise ValueError(f"{p}: {item} must be numeric, got dtype {a.dtype}")
    return a


def _indices(p, item, a) -> np.ndarray:
    a = _numeric(p, item, a)
    if a.dtype.kind == "f":
        if not np.isfinite(a).all() or not np.array_equal(a, np.round(a)):
            raise ValueError(f"{p}: {item} must be integer vertex indices")
    if a.size and (a.min() < 0 or a.max() > np.iinfo(np.int64).max // 2):
        raise ValueError(f"{p}: {item} must be vertex indices >= 0")
    return a.astype(np.int64)


def _build(p, neutral, deltas, faces, names, landmarks, units) -> BlendshapeRig:
    neutral = _numeric(p, "neutral", neutral)
    deltas = _numeric(p, "deltas", deltas)
    if neutral.ndim != 2 or neutral.shape[-1] != 3:
        raise ValueError(f"{p}: neutral must be (V, 3), got {neutral.shape}")
    if deltas.ndim != 3 or deltas.shape[1:] != neutral.shape:
        raise ValueError(
            f"{p}: deltas must be (N, V, 3) with V = {neutral.shape[0]}, got {deltas.shape} "
            "(topology mismatch between the neutral and the shapes?)"
        )
    if faces is not None:
        faces = _indices(p, "faces", faces)
        if faces.ndim != 2 or faces.shape[-1] != 3:
            raise ValueError(f"{p}: faces must be (F, 3) triangles, got {faces.shape}")
    lms = {}
    for k, v in landmarks.items():
        v = _indices(p, f"landmarks {k!r}", v)
        if v.ndim != 1:
            raise ValueError(f"{p}: landmarks {k!r} must be a 1-D list of vertex indices, "
                             f"got shape {v.shape}")
        lms[k] = torch.from_numpy(v)
    # float64 while checking: float16 and float32 files are checked for what they hold, not
    # for what a cast would make of them (load_rig casts to the dtype asked for)
    try:
        return BlendshapeRig(
            torch.from_numpy(neutral.astype(np.float64)),
            torch.from_numpy(deltas.astype(np.float64)),
            None if faces is None else torch.from_numpy(faces),
            names,
            lms,
            units,
        )
    except ValueError as exc:
        raise ValueError(f"{p}: {exc}") from None


# -- folders ----------------------------------------------------------------------------------
def _obj_files(p: Path) -> list[Path]:
    return sorted(f for f in p.iterdir() if f.suffix.lower() == ".obj" and f.is_file())


def _find_neutral(p: Path) -> Path | None:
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


def _load_ict_folder(p: Path, expressions, region) -> BlendshapeRig:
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
        landmarks["ibug68"] = _indices(vi, "idx_to_landmark_verts",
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
    return _build(p, neutral, deltas, faces, names, landmarks, "cm")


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


def _load_obj_folder(p: Path, neutral_file: Path, expressions) -> BlendshapeRig:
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
    return _build(p, neutral, np.stack(deltas), faces, names, landmarks, units)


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
