"""Our rig ``.npz``: the keys of ``ict_face.npz`` (``neutral (V,3)``, ``deltas (N,V,3)``,
``names (N,)``, ``faces (F,3)``, optional ``landmarks_<scheme> (K,)``, optional ``units``,
optional ``identity_modes (C,V,3)``: the rig's identity modes, kept on the rig).

The archive's members are sized from their headers before anything is decompressed
(:data:`~torchface.io.rig_checks.MAX_RIG_BYTES`), and nothing is unpickled.
"""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import numpy as np

from torchface.core.rig import BlendshapeRig
from torchface.io.npy import npy_header
from torchface.io.rig_checks import MAX_RIG_BYTES, build_rig

__all__ = ["load_npz_rig", "npz_members"]


def npz_members(p: Path) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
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


def load_npz_rig(p: Path) -> BlendshapeRig:
    """The rig of our ``.npz`` at ``p`` (sized first, never unpickled)."""
    try:
        members = npz_members(p)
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
    return build_rig(p, neutral, deltas, faces, names, landmarks, str(units or "unknown"),
                     arrays.get("identity_modes"))
