"""Live input: the causal filter, causal tracking on a real clip (later frames never change
earlier results), a video file played in real time, and ``track --live``."""

from __future__ import annotations

import time

import cv2
import numpy as np
import pytest

from torchface.video.fitting.smoothing import OneEuroFilter, one_euro_filter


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


def test_box_qp_is_exact_on_random_problems():
    """The one-problem pivoting solver lands on the KKT point the batched core solver finds."""
    import torch

    from torchface.core.solvers import kkt_residual, solve_box_qp
    from torchface.video.fitting.frame_fit import box_qp

    rng = np.random.default_rng(3)
    for trial in range(20):
        N = 42
        A = rng.normal(size=(3 * N, N)) * rng.uniform(0.01, 1, N)  # ill-conditioned columns
        Q, q = A.T @ A, rng.normal(size=N)
        lo, hi = np.zeros(N), np.ones(N)
        start = np.clip(rng.normal(0.3, 0.5, N), 0, 1) if trial % 2 else np.zeros(N)
        w = box_qp(Q, q, lo, hi, start)
        ref = solve_box_qp(torch.from_numpy(Q), torch.from_numpy(q), 0.0, 1.0).numpy()
        assert float(kkt_residual(torch.from_numpy(Q), torch.from_numpy(q)[None],
                                  torch.from_numpy(w)[None], 0.0, 1.0)) < 1e-8
        np.testing.assert_allclose(w, ref, atol=1e-6)
        assert ((w == 0) | (w == 1)).any() and (w >= 0).all() and (w <= 1).all()


@pytest.mark.parametrize("options", [{}, {"fit": "blocks", "refit": False}],
                         ids=["joint-refit", "blocks"])
def test_frame_fit_matches_the_sequence_solver(feat_media, models_dir, builtin_rig, options):
    """Live's NumPy fit of one frame is the solver's fit (the default Gauss-Newton joint fit
    with its refit, and the block fit) warm-started from the previous frame, on the same
    landmarks of a real clip (float64 here, float32 there)."""
    import torch

    from torchface.video.fitting.frame_fit import FrameFit
    from torchface.video.fitting.solver import SequenceSolver
    from torchface.video.landmarks.detector import FaceTracker

    tracker = FaceTracker(model="478")
    pts = torch.from_numpy(np.stack([tracker(f).landmarks for f in _clip_frames(feat_media, 14)]))
    sol = SequenceSolver(builtin_rig, "mediapipe468", (640, 360), **options)
    sol.calibrate(pts[:8], torch.ones(8, dtype=torch.bool))
    fit = FrameFit(sol)
    r = sol.solve(pts[8:9])
    pose, w = r["pose"][0].double().numpy(), r["weights"][0].double().numpy()
    ids = sol.point_ids.numpy()
    for k in range(9, 14):
        ref = sol.solve(pts[k:k + 1], init=(torch.from_numpy(pose[None]).float(),
                                            torch.from_numpy(w[None]).float()))
        p2, w2, resid = fit.solve(pts[k].numpy()[ids, :2], pose, w)
        np.testing.assert_allclose(w2, ref["weights"][0].double().numpy(), atol=2e-3)
        np.testing.assert_allclose(p2[:3], ref["pose"][0, :3].double().numpy(), atol=1e-4)
        np.testing.assert_allclose(p2[3:], ref["pose"][0, 3:].double().numpy(), rtol=1e-4,
                                   atol=1e-3)
        assert abs(resid - float(ref["residual"][0])) < 1e-2 and 0 < resid < 10
        pose, w = p2, w2
    # a missing point takes no part: the fit without it still explains the others
    uv = pts[13].numpy()[ids, :2].astype(np.float64)
    uv[:40] = np.nan
    p3, w3, resid3 = fit.solve(uv, pose, w)
    assert np.isfinite(p3).all() and np.isfinite(w3).all() and resid3 < 10
    with pytest.raises(ValueError, match="joint"):
        FrameFit(SequenceSolver(builtin_rig, "mediapipe468", (640, 360), fit="alternate"))


@pytest.mark.slow
def test_live_tracking_is_causal(feat_media, models_dir, builtin_rig):
    """Past results do not change when later frames do (also across the re-calibration)."""
    from torchface.video.live.tracker import LiveTracker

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


@pytest.mark.slow
def test_file_played_in_real_time(feat_media):
    from torchface.video.live.source import LiveSource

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


@pytest.mark.slow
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
    assert data["names"][0] == "browDown_L"  # the tracking face by default

    # an avatar is driven frame by frame: its AUs in weights.csv, the face's beside
    out = tmp_path / "live_builtin"
    code = main(["track", str(feat_media / "single_face.mp4"), "--live", "--max-frames", "8",
                 "--rig", "builtin", "--out", str(out)])
    cap = capsys.readouterr()
    assert code == 0, cap.err
    avatar, face = read_weights_csv(out / "weights.csv"), read_weights_csv(out / "face_weights.csv")
    assert avatar["names"][0] == "AU1L" and face["names"][0] == "browDown_L"
    assert len(avatar["frame"]) == len(face["frame"]) == 8
    i45, ib = avatar["names"].index("AU45L"), face["names"].index("eyeBlink_L")
    np.testing.assert_allclose(avatar["weights"][:, i45], face["weights"][:, ib], atol=1e-6)
    assert (out / "live_link.csv").exists()
