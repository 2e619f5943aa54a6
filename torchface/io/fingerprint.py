"""What identifies a rig: one content hash, the same whatever file or copy it came from."""

from __future__ import annotations

import hashlib

import numpy as np

__all__ = ["rig_fingerprint"]


def rig_fingerprint(rig) -> str:
    """sha256 of what a rig computes with: names, neutral, deltas, faces, landmark sets (the
    same rig from a ``.npz``, a folder or another copy hashes the same; its float arrays as
    float32, so a float64 copy of a float32 rig is the same rig)."""
    h = hashlib.sha256()
    h.update("\0".join(rig.names).encode())
    for t in (rig.neutral, rig.deltas, rig.faces):
        a = t.detach().cpu().numpy()
        a = np.ascontiguousarray(a.astype(np.float32) if a.dtype.kind == "f" else a)
        h.update(str(a.dtype).encode() + str(a.shape).encode())
        h.update(a.tobytes())
    for k in sorted(rig.landmarks):
        h.update(k.encode())
        h.update(np.ascontiguousarray(rig.landmarks[k].cpu().numpy(), np.int64).tobytes())
    return h.hexdigest()
