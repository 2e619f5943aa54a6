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
    parser.add_argument("--smooth", type=number(float, min=0, max=1000,
                                                why="frames; the smoothing window grows with it"),
                        default=1.0,
                        help="temporal smoothing time scale in frames, 0 = off (default 1)")
    parser.add_argument("--neutral-frame", type=number(int, min=0), default=None, metavar="K",
                        help="frame K shows the neutral face (default: estimated)")
    parser.add_argument("--lam", type=number(float, min=0, max=1e6,
                                             why="far past the point where every weight is 0"),
                        default=None, help="lambda of eq (9)")
    parser.add_argument("--gamma", type=number(float, min=0, max=1e6,
                                               why="far past the point where every weight is 0"),
                        default=0.0, help="gamma of eq (9) (default 0)")
    parser.add_argument("--solver", choices=("exact", "lbfgs"), default="exact")
    parser.add_argument("--iterations", type=number(int, min=1, max=100), default=3,
                        help="pose/expression alternations per frame (default 3; 2 is about "
                             "20%% faster, a little less accurate)")
    parser.add_argument("--focal", type=number(float, min=0, min_open=True, max=1e7,
                                               why="pixels"),
                        default=None, help="focal length in pixels (default: the landmark "
                                           "file's intrinsics, else estimated)")
    parser.add_argument("--fov", type=number(float, min=1, max=179, why="degrees"),
                        default=None, metavar="DEG",
                        help="horizontal field of view in degrees (instead of --focal; "
                             "default: the landmark file's intrinsics, else estimated)")
    parser.add_argument("--no-focal-estimate", action="store_true",
                        help="with no --focal/--fov, assume max(W, H) instead of estimating")
    parser.add_argument("--neutral-frames", default=None, metavar="A:B",
                        help="frames A..B-1 show the neutral face")
    parser.add_argument("--neutral", default=None, metavar="FILE",
                        help="the person's neutral from an earlier run (its track_state.npz)")
    parser.add_argument("--neutral-model", choices=("free", "identity"), default="free",
                        help="the person's neutral: each landmark free (default), or within "
                             "the rig's identity modes (rigs that have them, e.g. ICT's)")
    parser.add_argument("--readout", default="auto", metavar="auto|off|FILE",
                        help="the learned read-out of the brows, lids, pucker and funnel (default "
                             "auto: the shipped one, for the ICT face rig with the 478-point "
                             "network; off: the fit's weights; or a read-out file)")
    parser.add_argument("--readout-shapes", default=None, metavar="PREFIXES",
                        help="the shapes the read-out gives, comma-separated names or "
                             "prefixes (default: the file's, the brows, lids, pucker and "
                             "funnel; e.g. brow,eyeBlink,cheekPuff,mouthPucker,mouthFunnel)")
    parser.add_argument("--readout-pose", choices=("on", "off"), default="on",
                        help="take the read-out's dependence on the head's pitch and yaw out, "
                             "fitted per clip on its calibration frames (default on)")
    parser.add_argument("--rotation", choices=("fused", "fit"), default="fused",
                        help="head rotation: the fit's averaged with the one the network's 3D "
                             "points give (default, MediaPipe networks), or the fit's alone")
    parser.add_argument("--model", choices=("auto", "478", "468"), default="auto",
                        help="landmark network for videos/images (default: 478 points where "
                             "installed, else 468)")
    parser.add_argument("--fit", choices=("joint", "blocks", "alternate"), default="joint",
                        help="joint: pose and weights in one Gauss-Newton step (default); "
                             "blocks: the weights' box-QP and the pose in turn; alternate: the "
                             "older fixed alternation of PnP and a 3-D fit")
    parser.add_argument("--no-refit", action="store_true",
                        help="plain eq (9): keep the L1 penalty's shrinkage")
    parser.add_argument("--scheme", choices=("ibug68", "mediapipe468", "mediapipe478"),
                        default=None,
                        help="landmark scheme to fit (default: the source's / automatic)")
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
    parser.add_argument("--chunk", type=number(int, min=1, max=65536,
                                               why="frames held in memory per batch"),
                        default=256, help="frames per batch (default 256)")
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


def _open_source(args, source):
    """A landmark file as a stream (memory independent of its length), else the path."""
    from torchface.cli import CommandError
    from torchface.video.landmarks.files import is_landmark_file

    if source.is_file() and is_landmark_file(source):
        from torchface.video.landmarks.file_stream import open_landmark_stream

        stream = open_landmark_stream(source, image_size=args.image_size)
        if args.neutral_frame is not None:
            k = args.neutral_frame
            if k >= len(stream):
                raise CommandError(f"--neutral-frame {k}: {source} has {len(stream)} frames "
                                   f"(0..{len(stream) - 1})")
            if not stream.valid[k]:
                raise CommandError(f"--neutral-frame {k}: {source} has no face in frame {k}")
        return stream
    if args.image_size is not None:
        raise CommandError("--image-size is for landmark files (a video's or image's frames "
                           "have their own size)")
    return str(source)


def run(args) -> int:
    if getattr(args, "live", False):
        from torchface.cli.track_live import run_live

        return run_live(args)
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
    track_clip(args, tracker=face_tracker)
    seen = getattr(face_tracker, "max_faces", 0)
    if seen > 1:
        import sys
        which = "the largest" if faces == "largest" else f"face {faces}"
        print(f"torchface track: note: up to {seen} faces in a frame; tracked {which} "
              "(--faces all tracks each)", file=sys.stderr)
    return 0


def load_rigs(args):
    """``(tracking rig, driver or None)`` of ``--rig`` / ``--drive`` / ``--units`` /
    ``--mesh`` (:func:`torchface.retarget.drive.tracking_rigs`), with the driver's one-line
    summary on stderr."""
    import sys

    from torchface.retarget.drive import tracking_rigs

    rig, driver = tracking_rigs(args.rig, drive=getattr(args, "drive", "auto"),
                                units=args.units, mesh=args.mesh,
                                max_mb=getattr(args, "max_rig_mb", None))
    if driver is not None:
        print(f"torchface track: driving {args.rig} by {driver.report.summary()}",
              file=sys.stderr)
    return rig, driver


def track_clip(args, *, rig=None, driver=None, tracker=None) -> dict:
    """Everything ``torchface track`` does for one clip, from its parsed arguments.

    ``torchface batch`` calls this for each clip so that a batch gives the same weights as
    single runs. ``rig`` (a loaded :class:`~torchface.core.rig.BlendshapeRig`, the rig
    tracked), ``driver`` (its :class:`~torchface.retarget.drive.AvatarDriver`, or ``None``) and
    ``tracker`` (a :class:`~torchface.video.FaceTracker`, reset by the caller) let a worker
    reuse what it loaded for earlier clips; by default they are made from ``args``
    (:func:`load_rigs`).

    Returns:
        dict with ``frames`` (rows in ``weights.csv``), ``faces`` (rows with a face) and
        ``out`` (the output folder).

    Raises:
        CommandError, ValueError, FileNotFoundError: a user error (one line).
    """
    from pathlib import Path

    from torchface.cli import CommandError
    from torchface.cli._safety import OutputLock, check_output_files, prepare_out
    from torchface.cli.track_run import OUTPUTS, run_locked

    source = Path(args.source)
    if not source.exists():
        raise CommandError(f"{source}: no such file or folder")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise CommandError(f"--out {out} is a file, not a folder")
    if rig is None:
        rig, driver = load_rigs(args)
    src = _open_source(args, source)
    created = not out.exists()
    prepare_out(out)
    lock = OutputLock(out, getattr(args, "_command_line", "torchface track"))
    try:
        lock.acquire()
    except BaseException:
        if created:
            _rmdir_quietly(out)
        raise
    try:
        check_output_files(out, OUTPUTS)
        return run_locked(args, rig, source, src, out, tracker, lock.took_over, driver=driver)
    finally:
        lock.release()
        if created:
            _rmdir_quietly(out)  # only when the run left nothing in it (rmdir of an empty one)


def _rmdir_quietly(path) -> None:
    import contextlib

    with contextlib.suppress(OSError):
        path.rmdir()
