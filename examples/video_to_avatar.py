"""A face video -> per-frame AU weights (CSV) and an animated avatar (glTF).

    python examples/video_to_avatar.py VIDEO [--rig ict|builtin|AVATAR.glb|RIG.npz] [--out DIR]
        [--max-frames N] [--smooth S] [--no-curves]

VIDEO is a video file, an image folder, or a landmark file (``.npz`` / OpenFace ``.csv``).
DIR (default ``./avatar``) gets ``weights.csv`` (a row per frame: frame, time, face found,
head pose, one column per shape of the avatar), ``animation.glb`` (the avatar with its shapes
as morph targets, animated by the weights and head pose; opens in Blender or any glTF viewer)
and
``curves.png`` (the main weights over time). Videos and images need the face models once:
``torchface models install``.

This is what ``torchface track`` does, in a few calls of the library: ``track_iter`` streams
the video chunk by chunk on the shipped tracking face (memory stays bounded however long it
is), an :class:`~torchface.retarget.drive.AvatarDriver` turns each chunk's weights into the
avatar's, and the rows go to the CSV as soon as they are done; ``torchface.track(source)``
does the tracking in one call and ``result.drive(avatar)`` the driving.
"""

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np
import torch

import torchface
from torchface.export.csv import WeightsCSVWriter
from torchface.export.gltf import write_animation_glb
from torchface.export.video import main_shapes, write_curves_png
from torchface.retarget.drive import plan_drive
from torchface.video import (
    ModelNotInstalledError,
    detect_landmarks,
    is_landmark_file,
    read_landmarks,
)
from torchface.video.tracking.tracker import track_iter


def first_frames(source, n):
    """The landmarks of the first ``n`` frames of a video, image folder or landmark file."""
    if is_landmark_file(source):
        t = read_landmarks(source)
        per_frame = ("landmarks", "valid", "scores", "times")
        return dataclasses.replace(t, **{k: getattr(t, k)[:n] for k in per_frame
                                         if getattr(t, k) is not None})
    return detect_landmarks(source, stop=n)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("video", metavar="VIDEO", help="video file, image folder or landmark file")
    p.add_argument("--rig", default="ict",
                   help="the avatar: 'ict' (default: the tracking face itself), 'builtin', a "
                        ".glb/.gltf, .npz or rig folder")
    p.add_argument("--out", default="avatar", help="output folder (default ./avatar)")
    p.add_argument("--max-frames", type=int, default=None, metavar="N",
                   help="track only the first N frames")
    p.add_argument("--smooth", type=float, default=1.0,
                   help="temporal smoothing time scale in frames, 0 = off (default 1)")
    p.add_argument("--no-curves", action="store_true", help="skip curves.png")
    args = p.parse_args(argv)
    if args.max_frames is not None and args.max_frames < 1:
        p.error("--max-frames must be >= 1")

    tracking = torchface.load_rig("ict")  # the face the video is solved on
    rig = tracking if args.rig == "ict" else torchface.load_rig(args.rig)
    driver = None if rig is tracking else plan_drive(tracking, rig)
    if driver is not None:
        print(f"driving {args.rig} by {driver.report.summary()}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    try:
        # a path streams frame by frame; with --max-frames, the first N frames' landmarks
        source = args.video if args.max_frames is None else first_frames(args.video,
                                                                          args.max_frames)
        info = {}  # filled by track_iter: fps, image size, scheme, the solver (camera)
        times, found, pose, weights = [], [], [], []
        with WeightsCSVWriter(out / "weights.csv", rig.names) as csv:
            for chunk in track_iter(source, tracking, smooth=args.smooth, progress=None,
                                    info=info):
                w, p_ = chunk.weights, chunk.pose
                if driver is not None:
                    w, p_ = driver(w), driver.pose(p_)
                csv.write(chunk.frames, chunk.times, chunk.face_found, p_, w)
                times.append(chunk.times)
                found.append(chunk.face_found)
                pose.append(p_)
                weights.append(w)
    except ModelNotInstalledError as e:
        p.exit(2, f"{p.prog}: error: {e} (run `torchface models install`)\n")
    except ValueError as e:  # unreadable video, no frames, a rig without landmarks, ...
        p.exit(2, f"{p.prog}: error: {e}\n")
    times, found = torch.cat(times), torch.cat(found)
    pose, weights = torch.cat(pose), torch.cat(weights)

    # the glTF camera gets the tracking camera's field of view, so the avatar moves as seen
    camera = info["solver"].camera
    yfov = 2.0 * float(np.arctan(info["image_size"][1] / (2.0 * float(camera[1, 1]))))
    write_animation_glb(out / "animation.glb", rig, weights, pose=pose, fps=info["fps"],
                        times=times, yfov=yfov)
    if not args.no_curves:
        write_curves_png(out / "curves.png", weights, rig.names, times, found)

    T = len(times)
    print(f"tracked {T} frames ({int(found.sum())} with a face, {info['scheme']} landmarks) "
          f"on {rig.num_shapes} shapes; read-out {info['readout']}, rotation "
          f"{info['rotation']}")
    for i in main_shapes(weights, rig.names, top=5):
        print(f"  {rig.names[i]:<20s} peak {float(weights[:, i].max()):.2f}")
    print(f"wrote {out / 'weights.csv'}")
    print(f"wrote {out / 'animation.glb'}")
    if not args.no_curves:
        print(f"wrote {out / 'curves.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
