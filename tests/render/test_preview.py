"""The fast preview renderer and the preview video: it shows blinks and open mouths, it is
not blank, it agrees with the reference rasteriser, and long steps report progress in logs."""

from __future__ import annotations

import io
import warnings

import numpy as np
import pytest
import torch

from torchface.geometry.camera import PinholeCamera, fit_camera
from torchface.render.preview import (
    EYE_CONTOURS,
    INNER_MOUTH,
    MOUTH,
    PUPIL,
    SCLERA,
    PreviewRenderer,
)
from torchface.render.raster import rasterize
from torchface.render.zbuffer import shade_faces, zbuffer

SIZE = (192, 192)


@pytest.fixture(scope="module")
def builtin_rig():
    from torchface.builtin import load_builtin_rig

    return load_builtin_rig()


def _weights(rig, **active):
    w = torch.zeros(rig.num_shapes)
    for name, value in active.items():
        w[rig.index(name)] = value
    return w


def _box(screen, ids, pad=3):
    """Pixel box (y0, y1, x0, x1) around projected landmarks."""
    p = screen[list(ids), :2]
    x0, y0 = np.floor(p.min(0)).astype(int) - pad
    x1, y1 = np.ceil(p.max(0)).astype(int) + pad
    return max(y0, 0), y1, max(x0, 0), x1


def _eye_boxes(rig, cam, size):
    scr = cam.screen(rig.neutral, size).numpy()[rig.landmarks["ibug68"].numpy()]
    return [_box(scr, c) for c in EYE_CONTOURS], _box(scr, INNER_MOUTH, pad=6)


def _near(img, color, tol=14):
    """How many pixels of ``img`` have about the colour ``color``."""
    return int((np.abs(img - np.asarray(color, np.float64)).max(-1) < tol).sum())


def _crop(img, box):
    y0, y1, x0, x1 = box
    return img[y0:y1, x0:x1].astype(np.float64)


@pytest.mark.parametrize("which", ["builtin", "ict"])
def test_blink_and_open_mouth_show(which, builtin_rig, request):
    if which == "ict":
        rig = request.getfixturevalue("ict_rig")
        blink, jaw = ("eyeBlink_L", "eyeBlink_R"), "jawOpen"
    else:
        rig = builtin_rig
        blink, jaw = ("AU45L", "AU45R"), "AU26"
    r = PreviewRenderer(rig)
    cam = fit_camera(rig.neutral, SIZE, margin=0.08)
    eyes, _ = _eye_boxes(rig, cam, SIZE)
    open_img, open_mask = r.render(rig(_weights(rig)), cam, SIZE)
    shut_img, _ = r.render(rig(_weights(rig, **dict.fromkeys(blink, 1.0))), cam, SIZE)
    jaw_img, _ = r.render(rig(_weights(rig, **{jaw: 1.0})), cam, SIZE)
    # not blank: a face fills a good part of the image and is shaded (not one flat colour)
    assert 0.25 < open_mask.mean() < 0.9
    assert open_img[open_mask].std() > 10
    for box in eyes:
        a, b = _crop(open_img, box), _crop(shut_img, box)
        # an open eye shows a dark pupil and a light sclera; a shut one neither
        assert _near(a, PUPIL) >= 2 and _near(a, SCLERA) >= 2
        assert _near(b, PUPIL) == 0 and _near(b, SCLERA) == 0
        assert np.abs(a - b).mean() > 8  # visibly different, in 0..255 levels
    # the open mouth is dark inside, never the white background
    import cv2

    v = rig(_weights(rig, **{jaw: 1.0}))
    lips = cam.screen(v, SIZE).numpy()[rig.landmarks["ibug68"].numpy()[list(INNER_MOUTH)]]
    inner = np.zeros(SIZE, np.uint8)
    cv2.fillPoly(inner, [np.round(lips[:, :2]).astype(np.int32)], 1)
    inner = inner.astype(bool)
    assert inner.sum() > 100
    inside = jaw_img[inner].astype(np.float64)
    assert (inside.min(-1) > 245).sum() == 0
    assert (np.abs(inside - np.asarray(MOUTH)).max(-1) < 14).mean() > 0.7
    assert _near(open_img.astype(np.float64), MOUTH) < 0.25 * inner.sum()  # lips barely apart


def test_compiled_rasteriser_matches_reference(builtin_rig):
    rig = builtin_rig
    v = rig(_weights(rig, AU26=0.7, AU12L=0.5))
    cam = fit_camera(v, SIZE)
    scr = cam.screen(v, SIZE)
    ref = rasterize(scr, rig.faces, SIZE)
    ids, depth = zbuffer(scr, rig.faces, SIZE)
    same = ids == ref.face_ids[0].numpy()
    assert same.mean() > 0.998  # edge pixels shared by two triangles may go either way
    cov = ids >= 0
    np.testing.assert_allclose(depth[cov & same], ref.depth[0].numpy()[cov & same], atol=1e-3)
    # perspective, and a face far larger than the image (big triangles, clipping)
    pc = PinholeCamera(focal=900.0, translation=(0.0, 0.0, -25.0))
    scr = pc.screen(v, SIZE)
    ref = rasterize(scr, rig.faces, SIZE, perspective=True)
    ids, depth = zbuffer(scr, rig.faces, SIZE, perspective=True)
    same = ids == ref.face_ids[0].numpy()
    assert same.mean() > 0.998 and (ids >= 0).mean() > 0.5
    ok = same & (ids >= 0)
    np.testing.assert_allclose(depth[ok], ref.depth[0].numpy()[ok], rtol=1e-4)
    empty, d = zbuffer(scr, rig.faces[:0], SIZE)
    assert (empty == -1).all() and np.isinf(d).all()
    with pytest.raises(ValueError):
        zbuffer(scr[:, :2], rig.faces, SIZE)
    with pytest.raises(ValueError, match="outside"):
        zbuffer(scr, rig.faces + rig.num_vertices, SIZE)


def test_shading_is_lit_from_the_light(builtin_rig):
    """A triangle facing the light is brighter than one turned away; back faces are lit as
    front faces (two-sided); per-vertex colours come through."""
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 0], [0, 1, 0], [1, 0, 0.0]])
    f = np.array([[0, 1, 2], [3, 4, 5]])
    lit = shade_faces(v, f, (0.5, 0.5, 0.5), (0.0, 0.0, 1.0))
    assert (lit[0] == lit[1]).all() and lit[0, 0] > 140  # 0.5 (0.22 + 0.72) + 0.12
    side = shade_faces(v, f[:1], (0.5, 0.5, 0.5), (1.0, 0.0, 0.2))
    assert side[0, 0] < lit[0, 0] - 50
    red = shade_faces(v, f[:1], np.tile([1.0, 0.0, 0.0], (6, 1)), (0.0, 0.0, 1.0))
    assert red[0, 0] > 200 and red[0, 1] < 40


def test_preview_video_shows_the_blink(tmp_path, builtin_rig):
    cv2 = pytest.importorskip("cv2")
    from torchface.export.video import write_preview
    from torchface.geometry.camera import camera_matrix, project

    rig = builtin_rig
    T = 6
    w = np.zeros((T, rig.num_shapes))
    w[1::2, rig.index("AU45L")] = 1.0  # odd frames blink
    w[1::2, rig.index("AU45R")] = 1.0
    pose = np.tile([0, 0, 0, 0, 0, -45.0], (T, 1))
    K = camera_matrix((320, 240), dtype=torch.float64)
    ids = rig.landmarks["ibug68"]
    lm = project(rig.neutral[ids].double(), torch.from_numpy(pose), K).numpy()
    log = io.StringIO()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a failed render warns: that fails here
        out = write_preview(tmp_path / "p.mp4", rig, w, pose, K, (320, 240), fps=10.0,
                            landmarks=lm, fitted=lm, progress=True, workers=2,
                            progress_stream=log)
    assert "preview: 6 frames in" in log.getvalue()
    cap = cv2.VideoCapture(str(out))
    frames = []
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        frames.append(frame.astype(np.float64))
    assert len(frames) == T
    panel = fit_camera(rig.neutral, (240, 240), margin=0.08)
    eyes, _ = _eye_boxes(rig, panel, (240, 240))
    for f in frames:
        right = f[:, 320:]
        # the rig panel is a face, not a blank (white) or broken (flat) image
        face = (right.min(-1) < 235).mean()
        assert 0.2 < face < 0.9 and right.std() > 20
        # the overlay: the face drawn over the grey frame
        left = f[:, :320]
        assert (np.abs(left - 96).max(-1) > 30).mean() > 0.05
    for box in eyes:
        diff = np.abs(_crop(frames[0][:, 320:], box) - _crop(frames[1][:, 320:], box)).mean()
        same = np.abs(_crop(frames[0][:, 320:], box) - _crop(frames[2][:, 320:], box)).mean()
        assert diff > 8 and diff > 4 * same


def test_progress_lines_without_a_terminal():
    from torchface.video.tracking.progress import Progress

    log = io.StringIO()
    with Progress(10, "tracking", stream=log, interval=0) as p:
        for _ in range(10):
            p.update(1)
    lines = log.getvalue().splitlines()
    assert lines[0].startswith("torchface: tracking: 1/10 frames (10%)")
    assert lines[-1].startswith("torchface: tracking: 10 frames in")
    silent = io.StringIO()
    with Progress(10, "x", stream=silent, enabled=False) as p:
        p.update(10)
    assert silent.getvalue() == ""


@pytest.mark.slow
def test_track_prints_progress_to_a_log(tmp_path, capsys, builtin_rig):
    """`torchface track` on a landmark file with stderr captured (not a terminal)."""
    from torchface.cli import main
    from torchface.synthetic import synthesize_landmarks
    from torchface.video import write_landmarks

    rig = builtin_rig
    T = 40
    w = np.zeros((T, rig.num_shapes))
    w[:, rig.index("AU26")] = np.linspace(0, 0.8, T)
    pose = np.tile([0.05, -0.1, 0.0, 0.3, -0.2, -45.0], (T, 1))
    lt = synthesize_landmarks(rig, w, pose, image_size=(320, 240), noise_px=0.5, seed=1)
    path = write_landmarks(tmp_path / "lm.npz", lt)
    assert main(["track", str(path), "--rig", "builtin", "--out", str(tmp_path / "o")]) == 0
    err = capsys.readouterr().err
    assert "torchface: tracking: 40 frames in" in err
    assert "torchface: preview: 40 frames in" in err
    rows = (tmp_path / "o" / "confidence.csv").read_text().splitlines()
    assert len(rows) == 41 and rows[1].split(",")[2] == ""  # a landmark file has no scores
    res = np.array([float(r.split(",")[3]) for r in rows[1:]])
    assert (res > 0).all() and np.median(res) < 2.0  # pixels, with 0.5 px landmark noise


def test_bgr_and_in_place_give_the_same_picture(builtin_rig):
    """``channels="bgr"`` is the RGB render with its channels reversed, and drawing in place
    into a view of a larger image gives the same pixels as drawing on a copy."""
    rig = builtin_rig
    v = rig(_weights(rig, AU26=0.6))
    cam = fit_camera(v, SIZE, margin=0.08)
    rgb, m1 = PreviewRenderer(rig).render(v, cam, SIZE, background=(30, 60, 90))
    big = np.zeros((SIZE[1], SIZE[0] + 10, 3), np.uint8)
    big[:, 10:] = (90, 60, 30)
    bgr = PreviewRenderer(rig, channels="bgr")
    out, m2 = bgr.render(v, cam, SIZE, background=big[:, 10:], inplace=True)
    assert np.shares_memory(out, big)
    np.testing.assert_array_equal(big[:, 10:, ::-1], rgb)
    assert (m1 == m2).all() and (big[:, :10] == 0).all()
    with pytest.raises(ValueError, match="inplace"):
        bgr.render(v, cam, SIZE, background=(1, 2, 3), inplace=True)
    with pytest.raises(ValueError, match="channels"):
        PreviewRenderer(rig, channels="rgba")


def test_preview_scales_large_frames_and_draws_over_them(tmp_path, builtin_rig):
    """Frames taller than ``max_height`` are scaled down; the face is drawn over the frame
    (not over grey) and the frame shows where there is no face."""
    cv2 = pytest.importorskip("cv2")
    from torchface.export.video import write_preview
    from torchface.geometry.camera import camera_matrix, project

    rig = builtin_rig
    T, size = 3, (400, 300)
    w = np.zeros((T, rig.num_shapes))
    pose = np.tile([0, 0, 0, 0, 0, -45.0], (T, 1))
    K = camera_matrix(size, dtype=torch.float64)
    lm = project(rig.neutral[rig.landmarks["ibug68"]].double(), torch.from_numpy(pose),
                 K).numpy()
    g = np.random.default_rng(0)
    frames = [(k, k / 10, g.integers(0, 60, (size[1], size[0], 3), dtype=np.uint8))
              for k in range(T)]
    out = write_preview(tmp_path / "p.mp4", rig, w, pose, K, size, fps=10.0, frames=frames,
                        landmarks=lm, fitted=lm, max_height=150)
    cap = cv2.VideoCapture(str(out))
    ok, f = cap.read()
    assert ok and f.shape == (150, 200 + 150, 3)
    left = f[:, :200].astype(np.float64)
    face = left.max(-1) > 100  # the frames are dark noise; the shaded face is light
    assert 0.05 < face.mean() < 0.8
    assert left[~face].mean() < 50  # the frame itself around the face
