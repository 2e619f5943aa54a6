"""The tracking face: the ICT FaceKit face rig, shipped in the package.

``load_ict_rig()`` (what ``torchface.load_rig("ict")`` calls) returns the kit's face region as
a :class:`~torchface.core.rig.BlendshapeRig`: 9,409 vertices, 18,460 triangles, the 53
ARKit-style shapes (``browDown_L`` ... ``jawOpen``; ``_L`` moves the subject's left, ``+x``),
centimetres, ``landmarks["ibug68"]`` and 20 identity modes (``rig.identity_modes``). It is the
face the video path tracks on by default, and the one its learned read-out was trained for;
an avatar given to ``torchface track --rig`` is driven from its solve
(:mod:`torchface.retarget.drive`).

The data is the ICT FaceKit "Light" model (USC Institute for Creative Technologies, MIT
licence; the notice is ``ICT-FaceKit-LICENSE.txt`` beside the data), packed by
``tools/pack_ict_face.py``: neutral, triangles and deltas exactly as in the kit, the identity
modes in float16. The file is checked like a model before it is read (size and sha256).

Example:
    >>> from torchface.builtin.ict import load_ict_rig
    >>> rig = load_ict_rig()
    >>> rig.num_vertices, rig.num_shapes, rig.units
    (9409, 53, 'cm')
"""

from __future__ import annotations

import functools
import hashlib
from pathlib import Path

import torch

__all__ = ["ICT_LICENSE", "ICT_PATH", "ICT_SHA256", "ICT_SIZE", "TRACKING_FACE", "load_ict_rig"]

#: the name ``load_rig`` and the command line know the tracking face by
TRACKING_FACE = "ict"
ICT_PATH = Path(__file__).with_name("ict_face.npz")
ICT_LICENSE = Path(__file__).with_name("ICT-FaceKit-LICENSE.txt")
#: what ``tools/pack_ict_face.py`` wrote: a different file is a damaged install
ICT_SIZE = 3389932
ICT_SHA256 = "5ea22429ce7ceb4d220b491752cf6dcc77b3a4a6115efa6be4959848348ccfb0"


@functools.lru_cache(maxsize=1)
def _checked_rig():
    from torchface.io.rig_npz import load_npz_rig

    if not ICT_PATH.is_file():
        raise FileNotFoundError(f"{ICT_PATH}: the shipped tracking face is missing; reinstall "
                                "torchface (pip install --force-reinstall torchface)")
    size = ICT_PATH.stat().st_size
    digest = hashlib.sha256(ICT_PATH.read_bytes()).hexdigest() if size == ICT_SIZE else ""
    if digest != ICT_SHA256:
        raise ValueError(f"{ICT_PATH}: the shipped tracking face is damaged ({size} bytes, "
                         f"expected {ICT_SIZE} with sha256 {ICT_SHA256[:12]}...); reinstall "
                         "torchface")
    return load_npz_rig(ICT_PATH, max_bytes=1 << 40)  # its size is checked above, not capped


def load_ict_rig(*, dtype: torch.dtype = torch.float32, device=None):
    """The tracking face as a :class:`~torchface.core.rig.BlendshapeRig` (a new copy each
    call; read and checked once per process).

    Args:
        dtype, device: of the rig's buffers.

    Raises:
        FileNotFoundError: the package's data file is missing.
        ValueError: the file's size or sha256 is not the packed one's.
    """
    import copy

    return copy.deepcopy(_checked_rig()).to(device=device, dtype=dtype)
