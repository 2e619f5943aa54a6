"""``torchface track``: a face video (or landmark file) -> per-frame weights and an avatar.

The command's options, the source and the locked output folder; the run itself is
:mod:`torchface.cli.track_run`, what it builds at the end :mod:`torchface.cli.track_exports`
(``--live`` and ``--faces all`` hand over to ``track_live`` and ``track_faces``).
"""

from __future__ import annotations

import argparse

from torchface.cli._safety import add_max_rig_mb, image_size, number

HELP = "track a face video, images or a landmark file: weights per frame, glTF, preview"
DESCRIPTION = """\
Track the face in SOURCE (a video, an image, a folder of images, or a landmark file .npz /
OpenFace .csv) and reproduce it frame by frame on the shipped tracking face (the ICT FaceKit
face rig); --rig AVATAR drives your avatar from it (--drive picks how).

Writes into OUT: weights.csv (frame,time_s,face_found,rx,ry,rz,tx,ty,tz, then one column per
shape of the avatar; written as frames finish), face_weights.csv (the tracking face's, when an
avatar is driven), live_link.csv (Live Link Face layout, the tracking face's 52 curves),
animation.glb (glTF 2.0: mesh, morph targets, weights and head-pose animation), preview.mp4
(video with landmarks and the fitted face beside the animated avatar), curves.png (main weights),
track_state.npz (the calibration, for --resume), run.json (what identifies the run: source and
rig content hashes, the options), confidence.csv (per frame: face-mesh score, reprojection
error). OUT is locked while a run writes into it; an earlier run's outputs in OUT are removed
first (--resume keeps the rows of the same run and refuses another source, rig or options).
--faces all: one folder per face and faces.csv; --live: a camera, stream or file in real time,
tracked causally (see docs/video-guide.md).
"""



def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("source", help="video file, image, folder of images, or landmark file")
    parser.add_argument("--rig", default="ict", metavar="AVATAR",
                        help="the avatar to drive: .npz, .glb/.gltf, ICT FaceKit folder, folder "
                             "of OBJs or 'builtin'; the face is tracked on the shipped tracking "
                             "face (default 'ict': that face itself) and the avatar driven "
                             "from it (--drive)")
    parser.add_argument("--drive", choices=("auto", "names", "facs", "transfer", "direct"),
                        default="auto",
                        help="how --rig is driven: by its ARKit shape names, by FACS Action "
                             "Units, by transfer (registered onto the tracking face, its own "
                             "shapes fitted per frame), or direct (the avatar itself fitted "
                             "to the landmarks, without the tracking face's read-out); auto "
                             "(default) picks names, facs or transfer from its shape names")
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--neutral", default=None, metavar="FILE",
                        help="the person's neutral from an earlier run (its track_state.npz)")
    parser.add_argument("--model", choices=("auto", "478", "468"), default="auto",
                        help="landmark network for videos/images (default: 478 points where "
                             "installed, else 468)")
    add_track_options(parser)
    parser.add_argument("--units", choices=("m", "cm", "mm"), default=None,
                        help="the rig's length units, where its files do not say")
    parser.add_argument("--mesh", default=None,
                        help="glTF rig: the mesh whose morph targets are the shapes")
    add_max_rig_mb(parser)
    parser.add_argument("--names", choices=("arkit", "facs"), default=None,
                        help="also write weights_arkit.csv / weights_facs.csv: the weights in "
                             "ARKit or FACS AU names (torchface.names)")
    parser.add_argument("--image-size", type=image_size, default=None, metavar="WxH",
                        help="frame size in pixels of a landmark file that does not record it "
                             "(OpenFace CSV), e.g. 1280x720")
    parser.add_argument("--no-preview", action="store_true", help="skip preview.mp4")
    parser.add_argument("--resume", action="store_true",
                        help="continue an interrupted run in OUT from its last written frame")
    parser.add_argument("--live", action="store_true",
                        help="SOURCE is a camera index, a stream URL or a video file played in "
                             "real time: track causally, print each frame's latency")
    parser.add_argument("--latency", type=float, default=33.0, metavar="MS",
                        help="--live: lag budget of the causal (One-Euro) filter in ms, 0 = "
                             "off (default 33)")
    parser.add_argument("--max-frames", type=int, default=None, metavar="N",
                        help="--live: stop after N frames")
    parser.add_argument("--faces", default="largest", metavar="largest|all|N",
                        help="which faces: the largest (default), all (one folder per face, "
                             "ids kept across frames, faces.csv), or the face with id N")


def add_track_options(parser: argparse.ArgumentParser) -> None:
    """One flag per :class:`~torchface.video.tracking.options.TrackOptions` field, made from
    the field (its help, default, range or choices); the parsed value lands under the field's
    name, so ``TrackOptions(**{f: getattr(args, f)})`` is the run's options."""
    import dataclasses

    from torchface.video.tracking.options import TrackOptions, parse_span

    for f in dataclasses.fields(TrackOptions):
        m, default = f.metadata, f.default
        shown = "" if default is None or m["store_false"] else f" (default {default!r})"
        kw = {"dest": f.name, "help": m["help"] + shown}
        if m["store_false"]:
            kw.update(action="store_false", default=default)
        elif m["on_off"]:
            kw.update(type=_on_off, choices=(True, False), default=default, metavar="on|off")
            kw["help"] = m["help"] + f" (default {'on' if default else 'off'})"
        else:
            kw["default"] = default
            if m["metavar"]:
                kw["metavar"] = m["metavar"]
            if m["choices"]:
                kw["choices"] = m["choices"]
            elif m["range"]:
                lo, hi, why = m["range"]
                kw["type"] = number(int if str(f.type).startswith("int") else float, min=lo,
                                    max=hi, min_open=m["min_open"], why=why)
            elif f.name == "neutral_frames":
                kw["type"] = _span(parse_span)
        parser.add_argument(m["flag"], **kw)


def _on_off(text: str) -> bool:
    if text not in ("on", "off"):
        raise argparse.ArgumentTypeError(f"expected on or off, got {text!r}")
    return text == "on"


def _span(parse):
    def span(text):
        try:
            return parse(text)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc).replace("neutral_frames", "")) from None
    span.__name__ = "A:B"
    return span


def track_job(args):
    """The :class:`~torchface.jobs.job.TrackJob` of parsed arguments."""
    from torchface.jobs.job import TrackJob

    return TrackJob.from_mapping(vars(args))


def run(args) -> int:
    if getattr(args, "live", False):
        from torchface.cli.track_live import run_live

        return run_live(args)
    from torchface.jobs.job import run_track_job
    from torchface.video.landmarks.files import is_landmark_file
    from torchface.video.tracking.faces import parse_faces

    faces = parse_faces(getattr(args, "faces", "largest"))
    if faces == "all":
        from torchface.cli.track_faces import run_all_faces

        return run_all_faces(args, run)
    face_tracker = None
    if faces != "largest" and is_landmark_file(args.source):
        from torchface.cli import CommandError

        raise CommandError(f"{args.source}: --faces {faces} needs a video or images (a "
                           "landmark file holds one face)")
    if not is_landmark_file(args.source):
        from torchface.video.tracking.faces import SelectedFaceTracker, largest_face_tracker

        face_tracker = largest_face_tracker(model=getattr(args, "model", "auto")) \
            if faces == "largest" else SelectedFaceTracker(faces)
    run_track_job(track_job(args), tracker=face_tracker)
    seen = getattr(face_tracker, "max_faces", 0)
    if seen > 1:
        import sys
        which = "the largest" if faces == "largest" else f"face {faces}"
        print(f"torchface track: note: up to {seen} faces in a frame; tracked {which} "
              "(--faces all tracks each)", file=sys.stderr)
    return 0
