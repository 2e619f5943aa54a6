"""The OpenCV face detector / face mesh on real video and photos, and the 468-point
correspondence on real rigs. Needs the models (`python -m torchface models install`)."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch

from torchface.video.landmarks import models as tfm
from torchface.video.landmarks.detect import detect_landmarks
from torchface.video.landmarks.detector import BlazeFace, FaceMeshModel, FaceTracker, Roi
from torchface.video.landmarks.haar import HaarFaceDetector
from torchface.video.landmarks.schemes import MEDIAPIPE_TO_IBUG68, mediapipe_correspondence
from torchface.video.landmarks.sources import open_frames


@pytest.fixture(scope="module")
def tracker(models_dir):
    return FaceTracker(models_dir)


def _iod(lm):
    """Inter-ocular distance (outer eye corners 33 and 263), pixels."""
    return float(np.linalg.norm(lm[263, :2] - lm[33, :2]))


def _sane_face(lm, size):
    """Geometry every upright face has (image y down, the subject's right on the image left)."""
    w, h = size
    assert lm.shape in ((468, 3), (478, 3)) and lm.dtype == np.float32
    assert np.isfinite(lm).all()
    assert (lm[:, 0] > -0.1 * w).all() and (lm[:, 0] < 1.1 * w).all()
    ib = lm[MEDIAPIPE_TO_IBUG68]
    right_eye, left_eye = ib[36:42, :2].mean(0), ib[42:48, :2].mean(0)
    mouth, nose_tip, chin = ib[48:60, :2].mean(0), ib[30, :2], ib[8, :2]
    assert right_eye[0] < nose_tip[0] < left_eye[0]
    assert max(right_eye[1], left_eye[1]) < nose_tip[1] < mouth[1] < chin[1]
    iod = _iod(lm)
    assert 20 < iod < w
    # mouth width about 0.5-0.9 of the outer eye-corner distance on real faces
    assert 0.35 < np.linalg.norm(ib[54, :2] - ib[48, :2]) / iod < 1.0
    # the nose tip is nearer the camera (smaller z) than the eye corners, by a face-like amount
    dz = lm[[33, 263], 2].mean() - lm[4, 2]
    assert 0.1 * iod < dz < 1.0 * iod


@pytest.mark.slow
def test_tracks_wolfgang_subset(feat_media, tracker):
    """Face found in >= 95 % of frames of a real, expressive video (a hand passes over the face);
    a subset of frames keeps it fast: the first 160 tracked, then every 8th from a fresh start."""
    src = open_frames(feat_media / "WolfgangLanger_Pexels.mp4")
    tracker.reset()
    faces = [tracker(img) for _, _, img in src.frames(0, 160)]
    found = [f is not None for f in faces]
    assert np.mean(found) >= 0.95
    assert faces[0].detected  # the first frame runs the detector
    assert sum(f.detected for f in faces if f) <= 5  # then it tracks
    for f in faces[::20]:
        if f is not None:
            _sane_face(f.landmarks, src.size)
            assert 0.5 <= f.score <= 1.0
    # steadiness: the rigid eye-corner / nose points move little between consecutive frames
    lm = np.stack([f.landmarks for f in faces[:40] if f is not None])
    rigid = [33, 133, 362, 263, 4, 168]
    step = np.linalg.norm(np.diff(lm[:, rigid, :2], axis=0), axis=-1).mean()
    assert step < 0.05 * _iod(lm[0])

    sampled = [img for i, _, img in src.frames(160) if i % 8 == 0]
    fresh = FaceTracker(static=True)
    hits = [fresh(img) is not None for img in sampled]
    assert np.mean(hits) >= 0.95


def test_no_face_video(feat_media, tracker):
    tracker.reset()
    src = open_frames(feat_media / "no_face.mp4")
    assert all(tracker(img) is None for i, _, img in src.frames(0, 60))


@pytest.mark.slow
def test_face_then_no_face(feat_media, models_dir):
    """face_noface.mov: a face for the first 72 frames, then none (MediaPipe itself flags the
    same frames); the tracker must let go of the face, not keep inventing it."""
    track = detect_landmarks(feat_media / "face_noface.mov", models_dir=models_dir,
                             progress=False)
    assert len(track) == 169 and track.scheme in ("mediapipe468", "mediapipe478")
    assert track.valid[:70].all()
    assert not track.valid[75:].any()
    assert (track.landmarks[~track.valid] == 0).all()
    assert track.image_size == open_frames(feat_media / "face_noface.mov").size


def test_photos(feat_media, models_dir):
    static = FaceTracker(models_dir, static=True)
    img = cv2.imread(str(feat_media / "single_face.jpg"))
    face = static(img)
    assert face is not None and face.detected
    _sane_face(face.landmarks, (img.shape[1], img.shape[0]))
    # 5 faces in the photo: BlazeFace finds several, the tracker returns the best one
    multi = cv2.imread(str(feat_media / "multi_face.jpg"))
    dets = BlazeFace(models_dir).detect(multi)
    assert len(dets) >= 3
    assert all(0.5 <= d.score <= 1 for d in dets)
    assert static(multi) is not None
    # a landscape has no face
    assert static(cv2.imread(str(feat_media / "free-mountain-vector-01.jpg"))) is None


def test_rotated_face_follows(feat_media, models_dir):
    """The crop rotation (eye line 33 -> 263): a photo turned by 35 degrees gives the same
    landmarks, turned."""
    img = cv2.imread(str(feat_media / "single_face.jpg"))
    static = FaceTracker(models_dir, static=True)
    first = static(img)
    upright = first.landmarks
    h, w = img.shape[:2]
    rot = cv2.getRotationMatrix2D((w / 2, h / 2), 35, 1.0)
    turned = static(cv2.warpAffine(img, rot, (w, h), borderMode=cv2.BORDER_REFLECT))
    assert turned is not None
    expected = upright[:, :2] @ rot[:, :2].T + rot[:, 2]
    err = np.linalg.norm(turned.landmarks[:, :2] - expected, axis=1).mean()
    assert err < 0.06 * _iod(upright)
    assert math.degrees(turned.roi.angle - first.roi.angle) == pytest.approx(-35, abs=5)


def test_mesh_on_roi_and_bad_input(feat_media, models_dir):
    mesh = FaceMeshModel(models_dir)
    img = cv2.imread(str(feat_media / "single_face.jpg"))
    det = BlazeFace(models_dir).detect(img)[0]
    roi = Roi.from_points(det.box.reshape(2, 2), det.keypoints[0], det.keypoints[1])
    lm, score = mesh.run(img, roi)
    assert score > 0.9 and lm.shape == (468, 3)
    # the landmarks lie inside the crop
    m = roi.crop_to_image(192)
    inv = cv2.invertAffineTransform(m)
    crop_xy = lm[:, :2] @ inv[:, :2].T + inv[:, 2]
    assert (crop_xy > -5).all() and (crop_xy < 197).all()
    with pytest.raises(ValueError, match="uint8"):
        mesh.run(img.astype(np.float32), roi)
    with pytest.raises(ValueError, match=r"\(H, W, 3\)"):
        FaceTracker(models_dir)(img[..., 0])


def test_haar_fallback(feat_media, models_dir):
    img = cv2.imread(str(feat_media / "single_face.jpg"))
    boxes = HaarFaceDetector().detect(img)
    assert boxes.shape[1] == 4 and len(boxes) >= 1
    face = FaceTracker(models_dir, static=True)(img)
    x, y, bw, bh = boxes[0]
    nose = face.landmarks[4, :2]
    assert x < nose[0] < x + bw and y < nose[1] < y + bh
    assert HaarFaceDetector().detect(np.zeros((240, 320, 3), np.uint8)).shape == (0, 4)
    # with BlazeFace forced to find nothing, the Haar boxes still lead the mesh to the face
    fallback = FaceTracker(models_dir, static=True, haar_fallback=True, min_detection_score=1.1)
    got = fallback(img)
    assert got is not None
    assert np.linalg.norm(got.landmarks[:, :2] - face.landmarks[:, :2], axis=1).mean() < (
        0.1 * _iod(face.landmarks))


def test_missing_models_message(tmp_path):
    with pytest.raises(tfm.ModelNotInstalledError, match="torchface models install"):
        FaceTracker(tmp_path)


@pytest.mark.parametrize("rig_name", ["ict", "builtin"])
def test_mediapipe468_correspondence(rig_name, models_dir, request, tmp_path, monkeypatch):
    """The face mesh run on a render of the rig's neutral places its 468 points on the rig:
    the points of the 68 iBUG equivalents land near the rig's own iBUG vertices."""
    monkeypatch.setenv("TORCHFACE_HOME", str(tmp_path))  # a fresh disk cache
    from torchface.video.landmarks import schemes

    # and a fresh memory cache: tests run before this one may have tracked the same rig
    monkeypatch.setattr(schemes, "_MEMORY_CACHE", {})
    if rig_name == "ict":
        rig = request.getfixturevalue("ict_rig")
    else:
        from torchface.io.rigs import load_rig

        try:
            rig = load_rig("builtin")
        except (ImportError, FileNotFoundError, ValueError) as exc:
            pytest.skip(f"built-in rig not available: {exc}")
    corr = mediapipe_correspondence(rig, models_dir)
    assert corr["score"] > 0.9
    pts, verts = corr["point_ids"], corr["vertex_ids"]
    assert len(pts) >= 440 and len(np.unique(pts)) == len(pts)
    assert verts.min() >= 0 and verts.max() < rig.num_vertices
    neutral = rig.neutral.double().numpy()
    ibug = rig.landmarks["ibug68"].numpy()
    iod = np.linalg.norm(neutral[ibug[45]] - neutral[ibug[36]])
    where = dict(zip(pts.tolist(), verts.tolist(), strict=True))
    d = np.array([np.linalg.norm(neutral[where[p]] - neutral[ibug[i]])
                  for i, p in enumerate(MEDIAPIPE_TO_IBUG68) if i >= 27 and p in where])
    # eyes, nose and lips (not the brows and jaw line, which 2D schemes trace differently)
    assert np.median(d) < 0.12 * iod
    # left / right: points on the subject's left eye (263 side) map to +x vertices
    assert neutral[where[263], 0] > neutral[where[33], 0]
    # the disk cache is filled, and a second call is served from it
    cached = list((tmp_path / "cache").glob("mediapipe468_*.npz"))
    assert len(cached) == 1
    schemes._MEMORY_CACHE.clear()
    again = mediapipe_correspondence(rig, models_dir)
    np.testing.assert_array_equal(again["vertex_ids"], verts)
    p2, v2 = schemes.scheme_vertices(rig, "mediapipe468", models_dir=models_dir)
    assert torch.equal(v2, torch.as_tensor(verts)) and v2.dtype == torch.long


def test_detect_landmarks_folder_roundtrip(feat_media, models_dir, tmp_path):
    from torchface.video.landmarks.files import read_landmarks, write_landmarks

    folder = tmp_path / "frames"
    folder.mkdir()
    video = open_frames(feat_media / "single_face.mp4")
    for i, _, img in video.frames(0, 10):
        cv2.imwrite(str(folder / f"frame{i}.png"), img)
    track = detect_landmarks(folder, models_dir=models_dir, progress=False)
    assert len(track) == 10 and track.valid.all() and track.image_size == (640, 360)
    assert track.landmarks.shape[0] == 10 and track.landmarks.shape[2] == 3
    assert (track.scores > 0.5).all()
    # the same frames straight from the video give the same points (png is lossless)
    direct = detect_landmarks(video, models_dir=models_dir, progress=False, stop=10)
    np.testing.assert_allclose(track.landmarks, direct.landmarks, atol=1e-3)
    back = read_landmarks(write_landmarks(tmp_path / "lm.npz", track))
    np.testing.assert_array_equal(back.landmarks, track.landmarks)
    assert back.to_ibug68().landmarks.shape == (10, 68, 3)


def test_prefetched_order_errors_and_early_stop():
    """The landmark thread delivers the same items in order, hands its errors over where they
    happened, and stops (closing its source) when the consumer stops."""
    import threading
    import time

    from torchface.video.landmarks.streams import prefetched

    assert list(prefetched(iter(range(500)), 8)) == list(range(500))
    assert list(prefetched(iter(range(5)), 0)) == list(range(5))

    def failing():
        yield from range(3)
        raise RuntimeError("decoder broke")

    got = []
    with pytest.raises(RuntimeError, match="decoder broke"):
        for x in prefetched(failing(), 4):
            got.append(x)
    assert got == [0, 1, 2]

    made, closed = [], threading.Event()

    def endless():
        try:
            i = 0
            while True:
                made.append(i)
                yield i
                i += 1
        finally:
            closed.set()

    it = prefetched(endless(), 4)
    assert [next(it) for _ in range(3)] == [0, 1, 2]
    it.close()
    assert closed.wait(2.0)
    n = len(made)
    time.sleep(0.1)
    assert len(made) == n <= 3 + 4 + 2  # stopped: at most the queue's depth ahead


@pytest.mark.slow
def test_prefetched_video_track_is_the_same(feat_media, models_dir):
    """Tracking a real clip with the landmark thread gives what tracking it in one thread
    gives."""
    from torchface import load_builtin_rig
    from torchface.video.landmarks.streams import LandmarkStream
    from torchface.video.tracking.tracker import track

    clip = feat_media / "face_noface.mov"
    rig = load_builtin_rig()
    res = track(str(clip), rig)
    old = LandmarkStream.prefetch
    try:
        LandmarkStream.prefetch = 0
        ref = track(str(clip), rig)
    finally:
        LandmarkStream.prefetch = old
    assert torch.equal(res.face_found, ref.face_found)
    assert torch.allclose(res.weights, ref.weights, atol=1e-6)
    assert torch.allclose(res.landmarks.nan_to_num(), ref.landmarks.nan_to_num())


def test_mediapipe_blendshape_head(feat_media, models_dir, ict_rig):
    """MediaPipe's own blendshape head (the reference the known-truth benchmark scores beside
    torchface): eyes shut in the crying of WolfgangLanger (frames 20-60) read as a blink,
    open eyes later on do not; its names map onto the ICT rig's."""
    from torchface.video.landmarks.mediapipe_blendshapes import (
        BLENDSHAPE_NAMES,
        MediaPipeBlendshapes,
        to_rig,
    )

    head = MediaPipeBlendshapes(models_dir)
    clip = feat_media / "WolfgangLanger_Pexels.mp4"
    shut = detect_landmarks(clip, models_dir=models_dir, progress=False, start=25, stop=45)
    if shut.scheme != "mediapipe478":
        pytest.skip("the 478-point network is not installed")
    opened = detect_landmarks(clip, models_dir=models_dir, progress=False, start=220, stop=240)
    blink = [BLENDSHAPE_NAMES.index("eyeBlinkLeft"), BLENDSHAPE_NAMES.index("eyeBlinkRight")]
    s_shut, s_open = head(shut.landmarks), head(opened.landmarks)
    assert s_shut.shape == (20, 52) and ((s_shut >= 0) & (s_shut <= 1)).all()
    assert s_shut[:, blink].mean() > 0.5 > s_open[:, blink].mean() + 0.2, (
        s_shut[:, blink].mean(), s_open[:, blink].mean())
    one = head(shut.landmarks[0])
    assert one.shape == (52,) and np.allclose(one, s_shut[0], atol=1e-5)
    holed = shut.landmarks[:2].copy()
    holed[0, 33] = np.nan
    assert np.isnan(head(holed)[0]).all() and np.isfinite(head(holed)[1]).all()
    w = to_rig(s_shut, list(ict_rig.names))
    names = list(ict_rig.names)
    assert np.allclose(w[:, names.index("eyeBlink_L")], s_shut[:, blink[0]])
    assert np.allclose(w[:, names.index("cheekPuff_L")], w[:, names.index("cheekPuff_R")])
    with pytest.raises(ValueError, match="478"):
        head(np.zeros((3, 468, 2)))


def test_blendshape_head_missing_says_what_to_install(tmp_path):
    from torchface.video.landmarks.mediapipe_blendshapes import MediaPipeBlendshapes

    with pytest.raises(tfm.ModelNotInstalledError, match="torchface models install"):
        MediaPipeBlendshapes(tmp_path)
