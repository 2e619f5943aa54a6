"""``torchface track --faces all``: every face of the source, each in its own folder.

Not a command of its own: :mod:`torchface.cli.track` hands ``--faces all`` here. The frames are
read once to find and follow every face (:func:`torchface.video.tracking.faces.face_tracks`); each
face's
landmarks are then tracked like a landmark file into ``OUT/face_<id>/`` (the same outputs as a
single face, the preview drawn over the source's frames), and ``OUT/faces.csv`` lists
``frame,face,x0,y0,x1,y1,score`` for every face in every frame.
"""

from __future__ import annotations

import copy
import sys
from pathlib import Path


def run_all_faces(args, run_one) -> int:
    """Track every face; ``run_one(args)`` is the single-face ``track`` run."""
    from torchface.cli import CommandError
    from torchface.video import open_frames
    from torchface.video.landmarks.files import is_landmark_file, write_landmarks
    from torchface.video.tracking.faces import face_tracks

    if is_landmark_file(args.source):
        raise CommandError(f"{args.source}: --faces all needs a video or images (a landmark "
                           "file holds one face)")
    if getattr(args, "resume", False):
        raise CommandError("--resume is not supported with --faces all")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise CommandError(f"--out {out} is a file, not a folder")
    tracks, boxes = face_tracks(args.source, progress=None)
    if not tracks:
        raise CommandError(f"{args.source}: no face found in any frame")
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "faces.csv", "w", newline="") as f:
        f.write("frame,face,x0,y0,x1,y1,score\n")
        for frame, fid, x0, y0, x1, y1, score in boxes:
            f.write(f"{frame},{fid},{x0:.1f},{y0:.1f},{x1:.1f},{y1:.1f},{score:.4f}\n")
    for fid, lt in tracks.items():
        sub = out / f"face_{fid}"
        sub.mkdir(parents=True, exist_ok=True)
        lm_path = write_landmarks(sub / "landmarks.npz", lt)
        one = copy.copy(args)
        one.source, one.out, one.faces = str(lm_path), str(sub), "largest"
        if not getattr(args, "no_preview", False):
            one._preview_frames = open_frames(args.source)
        print(f"torchface track: face {fid} ({int(lt.valid.sum())} of {len(lt.valid)} frames)",
              file=sys.stderr)
        code = run_one(one)
        if code:
            return code
    ids = sorted(tracks)
    print(f"tracked {len(ids)} faces (ids {', '.join(map(str, ids))}) -> "
          f"{out}/face_<id>/, {out}/faces.csv")
    return 0
