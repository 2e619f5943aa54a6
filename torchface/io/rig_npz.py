"""Our rig ``.npz``: the keys of ``ict_face.npz`` (``neutral (V,3)``, ``deltas (N,V,3)``,
``names (N,)``, ``faces (F,3)``, optional ``landmarks_<scheme> (K,)``, optional ``units``,
optional ``identity_modes (C,V,3)``: the rig's identity modes, kept on the rig).

The archive's members are sized from the zip directory and their ``.npy`` headers before
anything is decompressed, against the cap (:func:`~torchface.io.rig_checks.rig_byte_cap`:
:data:`~torchface.io.rig_checks.MAX_RIG_BYTES`, 1 GiB, ``$TORCHFACE_MAX_RIG_MB`` or
``load_rig(max_mb=...)``), so a decompression bomb is refused from its directory; nothing is
unpickled. The arrays are read once each, in their own dtype.
"""

from __future__ import annotations

import json
import warnings
import zipfile
from pathlib import Path

import numpy as np

from torchface.core.rig import BlendshapeRig
from torchface.io.npy import npy_header
from torchface.io.rig_checks import MAX_RIG_BYTES, build_rig, rig_byte_cap, too_large

__all__ = ["load_npz_rig", "npz_members"]


def npz_members(p: Path, max_bytes: int | None = None
                ) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
    """Shape and dtype of each array of a ``.npz``, from the headers only (no decompression
    of the data), with the sizes the zip directory declares checked against ``max_bytes``
    (default :func:`~torchface.io.rig_checks.rig_byte_cap`) before any member is opened."""
    with open(p, "rb") as fh:
        magic = fh.read(6)
    if magic == b"\x93NUMPY":
        raise ValueError(
            f"{p}: this is a single .npy array, not a .npz archive (expected numpy.savez "
            "output with neutral and deltas; was a .npy renamed?)"
        )
    if not zipfile.is_zipfile(p):
        raise ValueError(f"{p}: not a .npz archive (expected a zip file from numpy.savez)")
    cap = rig_byte_cap(max_bytes, MAX_RIG_BYTES)
    out = {}
    with zipfile.ZipFile(p) as z:
        infos = [i for i in z.infolist() if i.filename.endswith(".npy")]
        total = sum(i.file_size for i in infos)
        if total > cap:
            raise too_large(p, "its arrays declare", total, cap, " uncompressed")
        for info in infos:
            key = info.filename[:-4]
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


def load_npz_rig(p: Path, max_bytes: int | None = None) -> BlendshapeRig:
    """The rig of our ``.npz`` at ``p`` (sized first against ``max_bytes``, default
    :func:`~torchface.io.rig_checks.rig_byte_cap`; never unpickled)."""
    cap = rig_byte_cap(max_bytes, MAX_RIG_BYTES)
    try:
        members = npz_members(p, cap)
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
    meta = _meta(p, arrays["meta_json"]) if "meta_json" in arrays else None
    if units is None and meta is not None:
        units = "cm" if "centimetre" in str(meta.get("units", "")) else meta.get("units")
    return build_rig(p, neutral, deltas, faces, names, landmarks, str(units or "unknown"),
                     arrays.get("identity_modes"))


def _meta(p: Path, a: np.ndarray) -> dict | None:
    """The ``meta_json`` member: a JSON object, else one warning naming ``p`` and ``None``."""
    why = None
    if a.ndim != 0 or a.dtype.kind not in "US":
        why = f"not a 0-d string (shape {a.shape}, dtype {a.dtype})"
    else:
        text = a.item()
        text = text.decode("utf-8", "replace") if isinstance(text, bytes) else str(text)
        try:
            meta = json.loads(text)
        except ValueError as exc:
            why = f"not valid JSON ({exc})"
        else:
            if isinstance(meta, dict):
                return meta
            why = f"a JSON {type(meta).__name__}, not an object"
    warnings.warn(f"{p}: meta_json is {why}; ignored", UserWarning, stacklevel=4)
    return None
