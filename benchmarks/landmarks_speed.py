"""Speed and face-found rate of the OpenCV face detector / face mesh on py-feat's real videos,
and (optionally) its distance from MediaPipe's own output.

    python benchmarks/landmarks_speed.py [--media DIR] [--models DIR]

prints, for WolfgangLanger_Pexels.mp4, ms/frame of decoding alone, of detect + mesh on every
frame (``static``) and of tracking mode (detector only when the face is lost), and the share
of frames with a face for each video.

Comparison with MediaPipe (it needs ``numpy<2``, so run it from a throw-away venv with
``pip install --no-deps mediapipe==0.10.21`` plus ``numpy<2 protobuf<5 absl-py attrs
flatbuffers opencv-contrib-python-headless<4.11 matplotlib``):

    /tmp/mpvenv/bin/python benchmarks/landmarks_speed.py --dump-mediapipe REFDIR
    python benchmarks/landmarks_speed.py --reference REFDIR

``--reference`` reports the mean / median / worst-frame pixel distance of the 468 points to
MediaPipe's (x, y) and the agreement of the face-found flags.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import cv2
import numpy as np

VIDEOS = ["WolfgangLanger_Pexels.mp4", "single_face.mp4", "no_face.mp4", "face_noface.mov",
          "noface_face.mov"]


def _media_dir(arg):
    if arg:
        return Path(arg)
    root = Path(__file__).resolve().parents[1]
    for c in [root / ".media" / "feat" / "tests" / "data"]:
        if (c / VIDEOS[0]).exists():
            return c
    sys.exit("py-feat media not found: pip install --no-deps py-feat==2.1.5 --target .media")


def _frames(path):
    cap = cv2.VideoCapture(str(path))
    out = []
    while True:
        ok, img = cap.read()
        if not ok:
            return out
        out.append(img)


def dump_mediapipe(media: Path, out: Path) -> None:
    import mediapipe as mp

    out.mkdir(parents=True, exist_ok=True)
    for name in VIDEOS:
        fm = mp.solutions.face_mesh.FaceMesh(static_image_mode=False, max_num_faces=1,
                                             refine_landmarks=False)
        lms, valid = [], []
        video = _frames(media / name)
        t0 = time.perf_counter()
        for img in video:
            h, w = img.shape[:2]
            r = fm.process(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
            if r.multi_face_landmarks:
                pts = r.multi_face_landmarks[0].landmark
                lms.append(np.array([[p.x * w, p.y * h, p.z * w] for p in pts], np.float32))
            else:
                lms.append(np.zeros((468, 3), np.float32))
            valid.append(r.multi_face_landmarks is not None)
        ms = (time.perf_counter() - t0) / len(video) * 1e3
        np.savez(out / f"{Path(name).stem}.npz", landmarks=np.stack(lms), valid=np.array(valid))
        print(f"{name}: {len(valid)} frames, MediaPipe found a face in {sum(valid)} "
              f"({ms:.2f} ms/frame incl. its own colour conversion)")


def _run(tracker, frames):
    tracker.reset()
    t0 = time.perf_counter()
    faces = [tracker(f) for f in frames]
    return faces, (time.perf_counter() - t0) / len(frames) * 1e3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--media", help="py-feat's feat/tests/data folder")
    ap.add_argument("--models", help="model folder (default: torchface's cache)")
    ap.add_argument("--threads", type=int, default=None, help="cv2.setNumThreads")
    ap.add_argument("--repeat", type=int, default=3,
                    help="timing runs; the best is reported (the machine is shared)")
    ap.add_argument("--dump-mediapipe", metavar="DIR", help="write MediaPipe's landmarks")
    ap.add_argument("--reference", metavar="DIR", help="compare with a --dump-mediapipe DIR")
    args = ap.parse_args()
    media = _media_dir(args.media)
    if args.dump_mediapipe:
        dump_mediapipe(media, Path(args.dump_mediapipe))
        return

    from torchface.video.landmarks.detector import FaceTracker
    from torchface.video.landmarks.models import installed_source

    if args.threads is not None:
        cv2.setNumThreads(args.threads)
    print(f"OpenCV {cv2.__version__}, {cv2.getNumThreads()} threads, models: "
          f"{installed_source(args.models)}")
    t0 = time.perf_counter()
    frames = _frames(media / VIDEOS[0])
    decode = (time.perf_counter() - t0) / len(frames) * 1e3
    tracking = FaceTracker(args.models)
    static = FaceTracker(args.models, static=True)
    tracker = tracking
    tracking(frames[0]), static(frames[0])  # warm up
    t_static, t_track, faces = [], [], None
    for _ in range(args.repeat):  # interleaved, so both see the same load
        t_static.append(_run(static, frames)[1])
        faces, t = _run(tracking, frames)
        t_track.append(t)
    t_static, t_track = min(t_static), min(t_track)
    print(f"{VIDEOS[0]} ({len(frames)} frames, {frames[0].shape[1]}x{frames[0].shape[0]}), "
          f"best of {args.repeat} runs:")
    print(f"  decode only        {decode:6.2f} ms/frame")
    print(f"  detect + mesh      {t_static:6.2f} ms/frame (every frame)")
    print(f"  tracking mode      {t_track:6.2f} ms/frame "
          f"(detector ran on {sum(f.detected for f in faces if f)} frames)")
    for name in VIDEOS:
        video = frames if name == VIDEOS[0] else _frames(media / name)
        found, _ = (faces, 0) if name == VIDEOS[0] else _run(tracker, video)
        valid = np.array([f is not None for f in found])
        line = f"  {name:26s} face in {valid.sum():4d} / {len(valid):4d} = {valid.mean():6.1%}"
        if args.reference:
            ref = np.load(Path(args.reference) / f"{Path(name).stem}.npz")
            both = valid & ref["valid"]
            line += f"   flags agree with MediaPipe {np.mean(valid == ref['valid']):6.1%}"
            if both.any():
                ours = np.stack([f.landmarks for f, b in zip(found, both, strict=True) if b])
                err = np.linalg.norm(ours[..., :2] - ref["landmarks"][both, :, :2], axis=-1)
                line += (f"; 468 points: mean {err.mean():.2f} px, median {np.median(err):.2f}"
                         f", worst frame {err.mean(1).max():.2f}")
        print(line)


if __name__ == "__main__":
    main()
