"""Rig loaders and writers.

Formats read by :func:`load_rig`:

* our ``.npz`` (the keys of ``ict_face.npz``: ``neutral (V,3)``, ``deltas (N,V,3)``, ``names (N,)``,
  ``faces (F,3)``, optional ``landmarks_<scheme> (K,)``, optional ``units``, optional
  ``identity_modes (C,V,3)``, kept as ``rig.identity_modes``);
* glTF 2.0 (``.glb`` / ``.gltf``): a mesh's morph targets (:mod:`torchface.io.gltf`);
* an ICT FaceKit ``FaceXModel`` folder in the kit's own layout (``generic_neutral_mesh.obj``,
  ``vertex_indices.json``, one OBJ per expression; a partial kit loads the expressions present);
* a folder of OBJ files: ``neutral.obj`` (any case: ``Neutral.obj``) plus one OBJ per shape,
  the file stem is the name; optional ``landmarks.json`` and ``units.txt``;
* ``"builtin"``: the rig the project makes itself (:mod:`torchface.builtin`);
* ``"ict"``: the tracking face, the ICT FaceKit face rig shipped in the package
  (:mod:`torchface.builtin.ict`).

``landmarks.json`` (OBJ folders) is either an object ``{"ibug68": [ids...], "eyes": [...]}``
(landmark set name -> 0-based vertex indices) or a plain list of 68 indices, the iBUG 68
points in iBUG order. ``units.txt`` holds one word, ``m``, ``cm`` or ``mm``.

Everything read is checked before it is used: the sizes a file declares (``.npz`` member
headers, glTF accessor counts and buffer lengths, OBJ vertex counts) against the cap, before
anything is decompressed or parsed (:data:`MAX_RIG_BYTES`, 1 GiB; ``$TORCHFACE_MAX_RIG_MB``
or ``load_rig(max_mb=...)`` raise it), dtypes (no pickled objects: every ``np.load``
runs with ``allow_pickle=False``), shapes, index ranges, NaN/Inf, magnitudes the requested
dtype can hold, shapes that are copies of the neutral, and shape files whose vertex order
differs from the neutral's, landmark sets (ids in range; ``ibug68`` with the 68 points
``track`` and ``fit`` need). Each problem is one ``ValueError`` naming the file, the item and
what was expected. A rig loads in about its own size plus a fraction: the arrays are checked
shape by shape in the dtype they were read in, then cast once to the dtype asked for.

This module is the front door (:func:`load_rig`, :func:`save_rig`); the readers are
:mod:`torchface.io.rig_npz`, :mod:`torchface.io.rig_folders` and :mod:`torchface.io.gltf`,
the checks they share :mod:`torchface.io.rig_checks`.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from torchface.core.rig import BlendshapeRig
from torchface.io.rig_checks import (
    MAX_RIG_BYTES,
    MAX_RIG_ENV,
    UNITS,
    build_rig,
    check_range,
    check_units,
    check_vertex_order,
    mb_to_bytes,
    storage_dtype,
    warn_zero_shapes,
)
from torchface.io.rig_folders import (
    ICT_FACE_VERTICES,
    find_neutral_obj,
    is_ict_folder,
    load_ict_folder,
    load_obj_folder,
    read_landmarks_json,
)
from torchface.io.rig_npz import load_npz_rig

__all__ = [
    "ICT_FACE_VERTICES",
    "MAX_RIG_BYTES",
    "MAX_RIG_ENV",
    "UNITS",
    "check_vertex_order",
    "load_rig",
    "read_landmarks_json",
    "save_rig",
]


def load_rig(
    path,
    *,
    expressions: Sequence[str] | None = None,
    region: str | None = "face",
    units: str | None = None,
    mesh: str | None = None,
    dtype: torch.dtype = torch.float32,
    device=None,
    max_mb: float | None = None,
) -> BlendshapeRig:
    """Load a blendshape rig.

    Args:
        path: a ``.npz`` file, a ``.glb`` / ``.gltf`` file, an ICT FaceKit ``FaceXModel``
            folder, a folder of OBJs, ``"builtin"`` or ``"ict"`` (the shipped tracking face).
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
        max_mb: the most MB (2**20 bytes) of arrays a rig file may declare, checked before
            anything is decompressed or parsed (the CLI's ``--max-rig-mb``). Default
            ``$TORCHFACE_MAX_RIG_MB`` where set, else :data:`MAX_RIG_BYTES` (1 GiB: a
            300,000-vertex mesh with 300 shapes in float32; the ICT head is 17 MB). Overrides
            both; not applied to the shipped ``"builtin"`` and ``"ict"``.

    Returns:
        :class:`~torchface.core.rig.BlendshapeRig`.

    Raises:
        FileNotFoundError: the path or a listed expression OBJ is missing (named).
        ValueError: an unknown format, a damaged file, one that declares more than the cap
            (``max_mb``; the message names the size, the cap and how to raise it), topology
            mismatch, NaN/Inf, no shapes, duplicate names or neutrals, shapes in another vertex
            order, landmark ids out of range, an ``ibug68`` set of other than 68 points,
            magnitudes ``dtype`` cannot hold (the message names the file and the problem); a
            ``max_mb`` or ``$TORCHFACE_MAX_RIG_MB`` that is not a positive number.

    Warns:
        UserWarning: shapes that do not move any vertex (all-zero deltas); expressions of a
        partial ICT kit that are missing; a face whose size is far from a human face's in
        its declared units (naming the likely unit and ``units=``; see
        :func:`~torchface.io.rig_checks.check_units`); landmark sets an ICT kit's face
        region cuts; a ``.npz``'s ``meta_json`` that is not a JSON object (ignored).
    """
    if units is not None and units not in UNITS:
        raise ValueError(f"units must be one of {UNITS}, got {units!r}")
    cap = None if max_mb is None else mb_to_bytes(max_mb, "max_mb")
    if isinstance(path, str) and path == "builtin":
        from torchface.builtin import load_builtin_rig

        rig = load_builtin_rig()
        where = "builtin"
    elif isinstance(path, str) and path == "ict":
        from torchface.builtin.ict import load_ict_rig

        rig = load_ict_rig()
        where = "ict"
    else:
        p = Path(path)
        where = p
        if not p.exists():
            raise FileNotFoundError(f"{p}: no such rig file or folder")
        if p.is_dir():
            if is_ict_folder(p):
                rig = load_ict_folder(p, expressions, region, max_bytes=cap, dtype=dtype)
            else:
                neutral = find_neutral_obj(p)
                if neutral is None:
                    raise ValueError(
                        f"{p}: not a rig folder (expected neutral.obj plus one OBJ per shape, "
                        "or an ICT FaceKit folder with generic_neutral_mesh.obj and "
                        "vertex_indices.json)"
                    )
                rig = load_obj_folder(p, neutral, expressions, max_bytes=cap, dtype=dtype)
        elif p.suffix.lower() == ".npz":
            rig = load_npz_rig(p, max_bytes=cap)
        elif p.suffix.lower() in (".glb", ".gltf"):
            from torchface.io.gltf import read_gltf_rig

            d = read_gltf_rig(p, mesh=mesh, max_bytes=cap, dtype=storage_dtype(dtype))
            rig = build_rig(p, d["neutral"], d["deltas"], d["faces"], d["names"], {}, "m")
        else:
            raise ValueError(
                f"{p}: unknown rig format {p.suffix!r} (expected .npz, .glb, .gltf, a folder "
                "of OBJs, an ICT FaceKit folder, 'builtin' or 'ict')"
            )
    if units is not None:
        rig.units = units
    check_units(where, rig)
    check_range(where, rig, dtype)
    warn_zero_shapes(where, rig)
    return rig.to(device=device, dtype=dtype)


def save_rig(rig: BlendshapeRig, path) -> Path:
    """Write ``rig`` as our ``.npz`` (readable by :func:`load_rig` and ``numpy.load``).

    Keys: ``neutral`` ``(V,3)`` float32, ``deltas`` ``(N,V,3)`` float32, ``names``, ``faces``
    ``(F,3)`` int32, ``landmarks_<name>`` ``(K,)`` int32, ``units``, ``identity_modes``
    ``(C,V,3)`` float32 where the rig has them. Returns the path.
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
    if rig.identity_modes is not None:
        arrays["identity_modes"] = rig.identity_modes.detach().cpu().float().numpy()
    np.savez_compressed(path, **arrays)
    return path
