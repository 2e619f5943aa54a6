"""Live input: the causal filter, causal tracking on a real clip (later frames never change
earlier results), a video file played in real time, and ``track --live``."""

from __future__ import annotations

import time

import cv2
import numpy as np
import pytest

from torchface.video.smoothing import OneEuroFilter, one_euro_filter


@pytest.fixture(scope="module")
def builtin_rig():
    from torchface.builtin import load_builtin_rig

    return load_builtin_rig()


def test_one_euro_is_causal_smooths_and_keeps_up():
    rng = np.random.default_rng(0)
    T, fps = 300, 30.0
    t = np.arange(T) / fps
    truth = np.where(t < 5, 0.2, 0.8)[:, None] * np.ones((1, 3))
    y = truth + rng.normal(0, 0.03, truth.shape)
    z = one_euro_filter(y, t, latency=0.1)
    # causal: changing the future never changes the past
    y2 = y.copy()
    y2[200:] = rng.normal(0, 1, y2[200:].shape)
    np.testing.assert_array_equal(one_euro_filter(y2, t, latency=0.1)[:200], z[:200])
    # less jitter at rest, and it follows the step within a few frames
    rest = slice(60, 140)
    assert z[rest].std() < 0.5 * y[rest].std()
    step = int(np.argmax(z[150:, 0] > 0.7)) if (z[150:, 0] > 0.7).any() else 999
    assert step <= 6  # frames after the step (0.2 s)
    with pytest.raises(ValueError):
        OneEuroFilter(latency=0)


def _clip_frames(feat_media, n=40):
    cap = cv2.VideoCapture(str(feat_media / "single_face.mp4"))
    frames = []
    while len(frames) < n:
        ok, f = cap.read()
        if not ok:
            break
        frames.append(f)
    return frames


def test_live_tracking_is_causal(feat_media, models_dir, builtin_rig):
    """Past results do not change when later frames do (also across the re-calibration)."""
    from torchface.video.live import LiveTracker

    frames = _clip_frames(feat_media, 30)
    changed = frames[:20] + [np.ascontiguousarray(f[::-1]) for f in frames[20:]]

    def run(seq):
        lt = LiveTracker(builtin_rig, (640, 360), calibration_frames=24)
        return [lt.step(f, i, i / 30.0) for i, f in enumerate(seq)]

    a, b = run(frames), run(changed)
    assert all(r.face_found for r in a)
    for ra, rb in zip(a[:20], b[:20], strict=True):
        np.testing.assert_array_equal(ra.weights, rb.weights)
        np.testing.assert_array_equal(ra.pose, rb.pose)
    assert any(not np.array_equal(ra.weights, rb.weights) for ra, rb in zip(a[20:], b[20:],
                                                                          strict=True))
    # a talking face moves its jaw; confidence is filled in
    W = np.stack([r.weights for r in a])
    jaw = [builtin_rig.index(n) for n in ("AU25", "AU26", "AU27")]  # lips part, jaw drops
    assert W[:, jaw].max() > 0.05 and W[:, jaw].std(0).max() > 0.01
    assert all(0.5 <= r.score <= 1 and np.isfinite(r.residual_px) for r in a)


def test_file_played_in_real_time(feat_media):
    from torchface.video.live import LiveSource

    with LiveSource(feat_media / "WolfgangLanger_Pexels.mp4") as src:
        assert src.kind == "file" and src.size == (640, 360)
        start = time.perf_counter()
        seen = []
        for index, t, _image, arrived in src:
            seen.append((index, t, arrived))
            time.sleep(2.5 / src.fps)  # a consumer slower than the frame rate
            if len(seen) == 12:
                break
        elapsed = time.perf_counter() - start
    idx = np.array([s[0] for s in seen])
    assert (np.diff(idx) >= 2).all() and src.dropped >= 12  # late frames were skipped
    np.testing.assert_allclose([s[1] for s in seen], idx / src.fps)
    # played at the clip's own pace: the last frame arrived about when it was due
    assert abs((seen[-1][2] - start) - seen[-1][1]) < 3.0 / src.fps + 0.05
    assert elapsed >= seen[-1][1]
    with pytest.raises(ValueError, match="no such video file"):
        LiveSource("missing.mp4")


def test_track_live_cli(tmp_path, capsys, feat_media, models_dir):
    from torchface.cli import main
    from torchface.export.csv import read_weights_csv

    out = tmp_path / "live"
    code = main(["track", str(feat_media / "single_face.mp4"), "--live", "--max-frames", "15",
                 "--out", str(out)])
    cap = capsys.readouterr()
    assert code == 0, cap.err
    lines = [ln for ln in cap.out.splitlines() if ln.startswith("frame ")]
    assert len(lines) == 15 and all(" latency " in ln and ln.endswith(" ms face") for ln in lines)
    assert "latency median" in cap.out
    rows = (out / "live.csv").read_text().splitlines()
    assert rows[0].startswith("frame,source_frame,time_s,latency_ms") and len(rows) == 16
    data = read_weights_csv(out / "weights.csv")
    assert len(data["frame"]) == 15 and data["face_found"].all()
