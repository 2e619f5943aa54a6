"""Pack the ICT FaceKit face rig into the package (``torchface/builtin/ict_face.npz``).

The tracking face of the video path: the kit's face region (9,409 vertices, 53 ARKit-named
shapes, centimetres) with its iBUG-68 landmarks and 20 identity modes. Neutral, triangles and
expression deltas are kept exactly (float32), so tracking on the shipped face gives the same
numbers as on the kit's own file; the identity modes (used only by ``--neutral-model
identity``) are stored as float16. The kit's MIT licence notice ships beside it.

    python tools/pack_ict_face.py ../shared/data/ict-facekit/ict_face.npz

prints the file's size and sha256, which go into ``torchface/builtin/ict.py``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shutil
from pathlib import Path

import numpy as np

OUT = Path(__file__).resolve().parents[1] / "torchface" / "builtin" / "ict_face.npz"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("source", type=Path, help="the kit's ict_face.npz (see its README)")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args()
    with np.load(args.source, allow_pickle=False) as z:
        src = {k: z[k] for k in z.files}
    meta = json.loads(str(src["meta_json"]))
    meta.update(units="cm", packed_by="tools/pack_ict_face.py",
                identity_modes="float16 (the rest exact float32)")
    arrays = {
        "neutral": src["neutral"].astype(np.float32),
        "deltas": src["deltas"].astype(np.float32),
        "names": src["names"],
        "faces": src["faces"].astype(np.int32),
        "landmarks_ibug68": src["landmarks_ibug68"].astype(np.int32),
        "identity_modes": src["identity_modes"].astype(np.float16),
        "units": np.array("cm"),
        "meta_json": np.array(json.dumps(meta)),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(args.out, **arrays)
    licence = args.source.parent / "LICENSE"
    if licence.is_file():
        shutil.copyfile(licence, args.out.with_name("ICT-FaceKit-LICENSE.txt"))
    data = args.out.read_bytes()
    print(f"{args.out}: {len(data)} bytes, sha256 {hashlib.sha256(data).hexdigest()}")


if __name__ == "__main__":
    main()
