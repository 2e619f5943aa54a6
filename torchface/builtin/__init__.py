"""The built-in FACS rig: a procedural face with muscle-model Action-Unit blendshapes.

``load_builtin_rig()`` (what ``torchface.load_rig("builtin")`` calls) returns a
:class:`~torchface.core.rig.BlendshapeRig` of about 4,900 vertices and 42 Action Units, in
centimetres, with ``landmarks["ibug68"]``. It is made by :mod:`torchface.builtin.generate`
(the project's own code, no third-party data) and shipped as ``builtin_face.npz`` next to this
file; where that file is missing (or from an older generator) the rig is generated in about a
second instead. It is a *synthetic* rig: good for demos, tests and as a default, not a
recorded face (see ``docs/builtin.md``).

Example:
    >>> from torchface.builtin import load_builtin_rig
    >>> rig = load_builtin_rig()
    >>> rig.units, rig.landmarks["ibug68"].shape
    ('cm', torch.Size([68]))
"""

from __future__ import annotations

import functools
import json
from pathlib import Path

import numpy as np
import torch

__all__ = [
    "BUILTIN_PATH",
    "builtin_arrays",
    "load_builtin_rig",
    "builtin_vertex_colors",
    "builtin_regions",
    "facs_name",
    "FACS",
    "AU_NAMES",
]

BUILTIN_PATH = Path(__file__).with_name("builtin_face.npz")

from torchface.builtin.generate import AU_NAMES, FACS, VERSION  # noqa: E402


@functools.lru_cache(maxsize=1)
def _data() -> dict:
    if BUILTIN_PATH.exists():
        with np.load(BUILTIN_PATH, allow_pickle=False) as f:
            data = {k: f[k] for k in f.files}
        meta = json.loads(str(data["meta_json"]))
        if meta.get("version") == VERSION and list(data["names"]) == AU_NAMES:
            return data
    from torchface.builtin.generate import generate

    return generate()


def builtin_arrays() -> dict:
    """The built-in rig's arrays (``neutral``, ``deltas``, ``faces``, ``names``, ...), as
    numpy, read once (or generated when the stored file is missing or stale)."""
    return _data()


def load_builtin_rig(*, dtype: torch.dtype = torch.float32, device=None):
    """The built-in rig as a :class:`~torchface.core.rig.BlendshapeRig`.

    Args:
        dtype, device: of the rig's buffers.

    Returns:
        A new rig each call (``V`` about 4,900 vertices: skin, two eyeball caps and a mouth
        cavity; ``N = 42`` shapes named by FACS code, e.g. ``AU12L``; ``units="cm"``;
        ``landmarks["ibug68"]``; and ``landmarks["skin"]``, the skin vertices).
    """
    from torchface.core.rig import BlendshapeRig

    d = _data()
    rig = BlendshapeRig(
        torch.from_numpy(d["neutral"].astype(np.float32)),
        torch.from_numpy(d["deltas"].astype(np.float32)),
        torch.from_numpy(d["faces"].astype(np.int64)),
        [str(n) for n in d["names"]],
        {"ibug68": torch.from_numpy(d["landmarks_ibug68"].astype(np.int64))},
        units="cm",
    )
    return rig.to(device=device, dtype=dtype)


def builtin_vertex_colors(dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """``(V, 3)`` RGB 0..1 vertex colours of the built-in rig (skin, lips, brows, eyes)."""
    return torch.from_numpy(_data()["vertex_colors"].astype(np.float32)).to(dtype)


def builtin_regions() -> dict[str, torch.Tensor]:
    """Vertex index sets: ``skin``, ``eyeballs``, ``mouth_cavity``."""
    d = _data()
    return {
        k[len("region_"):]: torch.from_numpy(d[k].astype(np.int64))
        for k in d
        if k.startswith("region_")
    }


def facs_name(shape: str) -> str:
    """FACS name of a built-in shape name, e.g. ``"AU12L"`` -> ``"Lip Corner Puller (left)"``."""
    side = ""
    code = shape
    if shape[-1:] in ("L", "R"):
        code, side = shape[:-1], {"L": " (left)", "R": " (right)"}[shape[-1]]
    if code not in FACS:
        raise KeyError(f"{shape!r} is not a built-in Action Unit; they are {AU_NAMES}")
    return FACS[code][0] + side
