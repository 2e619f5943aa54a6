"""Sequence tracking with known truth: the ICT rig driven by known weights and head motion,
seen by a pinhole camera (68 iBUG landmarks, 1.5 px noise), with a different identity."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from torchface.synthetic import synthesize_landmarks
from torchface.video.fitting.smoothing import jitter, smoothing_margin, whittaker_smooth
from torchface.video.tracking.tracker import (
    track,
    track_iter,
)

ACTIVE = ["jawOpen", "mouthSmile_L", "mouthSmile_R", "eyeBlink_L", "eyeBlink_R",
          "browInnerUp_L", "browInnerUp_R", "mouthPucker"]
T = 180


def truth_curves(rig, T=T, fps=30.0, seed=0, held=None):
    """Smooth weight bumps with rests between them, a neutral start, a moving head; ``held``
    (name -> weight): shapes never below that weight (a clip without a rest)."""
    g = np.random.default_rng(seed)
    t = np.arange(T) / fps
    W = np.zeros((T, rig.num_shapes))
    for j, name in enumerate(ACTIVE):
        f = 0.25 + (0.1 * j) % 0.4
        W[:, rig.index(name)] = 0.8 * np.clip(np.sin(2 * np.pi * f * t + g.uniform(0, 6.3)),
                                              0, None) ** 2
    W[:20] = 0
    for name, v in (held or {}).items():
        W[:, rig.index(name)] = np.maximum(W[:, rig.index(name)], v)
    pose = np.stack([0.15 * np.sin(2 * np.pi * 0.13 * t), 0.3 * np.sin(2 * np.pi * 0.1 * t + 1),
                     0.08 * np.sin(2 * np.pi * 0.17 * t), 3 * np.sin(2 * np.pi * 0.07 * t),
                     2 * np.sin(2 * np.pi * 0.09 * t), -60 + 5 * np.sin(2 * np.pi * 0.05 * t)],
                    1)
    return W, pose


@pytest.fixture(scope="module")
def person(ict_face_path):
    """Another identity: the ICT neutral plus its identity modes with N(0, 1) coefficients."""
    d = np.load(ict_face_path)
    c = np.random.default_rng(1).standard_normal(d["identity_modes"].shape[0])
    return d["neutral"] + np.einsum("k,kvc->vc", c, d["identity_modes"])


@pytest.fixture(scope="module")
def synthetic(ict_rig, person, tmp_path_factory):
    from torchface.video import read_landmarks, write_landmarks

    W, pose = truth_curves(ict_rig)
    lt = synthesize_landmarks(ict_rig, W, pose, noise_px=1.5, neutral=person, seed=2)
    path = write_landmarks(tmp_path_factory.mktemp("synthetic") / "track.npz", lt)
    return W, pose, path, read_landmarks(path)


def _xy_error(a, b):
    """Mean image-plane (x, y) distance of two centred point sets."""
    a0, b0 = a - a.mean(0), b - b.mean(0)
    return float(np.linalg.norm((a0 - b0)[:, :2], axis=1).mean())


def _mae(rig, result, W):
    act = [rig.index(n) for n in ACTIVE]
    return float(np.abs(result.weights.double().numpy() - W)[:, act].mean())


@pytest.mark.slow
def test_known_truth_accuracy_and_smoothing(ict_rig, synthetic):
    W, pose, path, _ = synthetic
    raw = track(path, ict_rig, smooth=0)
    smooth = track(path, ict_rig, smooth=1.0)
    assert raw.weights.shape == (T, ict_rig.num_shapes) and raw.pose.shape == (T, 6)
    assert bool(raw.face_found.all())
    mae_raw, mae_s = _mae(ict_rig, raw, W), _mae(ict_rig, smooth, W)
    assert mae_s <= 0.1, mae_s
    assert mae_raw <= 0.1, mae_raw
    # smoothing at least halves the jitter, and does not lag (accuracy does not drop)
    assert smooth.jitter() <= 0.5 * raw.jitter(), (smooth.jitter(), raw.jitter())
    assert mae_s <= mae_raw + 0.01
    # head pose within a degree on average, the fitted face close to the landmarks
    assert np.degrees(np.abs(smooth.pose[:, :3].double().numpy() - pose[:, :3]).mean()) < 1.0
    assert smooth.reprojection_error(normalised=False) < 3.0  # pixels, with 1.5 px noise
    assert smooth.reprojection_error() < 0.02  # of the inter-ocular distance
    assert ((smooth.weights >= 0) & (smooth.weights <= 1)).all()
    assert smooth.names == ict_rig.names and smooth.fps == 30.0


@pytest.mark.slow
def test_neutral_frame_and_person_neutral(ict_rig, synthetic, person):
    W, _, _, lt = synthetic
    res = track(lt, ict_rig, neutral_frame=0)
    assert _mae(ict_rig, res, W) <= 0.1
    # without the person's own neutral, their identity is read as expression
    ids = ict_rig.landmarks["ibug68"]
    auto = track(lt, ict_rig)
    rigs_own = list(track_iter(lt, ict_rig, neutral=ict_rig.neutral[ids]))
    w_rig = torch.cat([c.weights for c in rigs_own]).double().numpy()
    inactive = [i for i, n in enumerate(ict_rig.names) if n not in ACTIVE]
    false_auto = np.abs(auto.weights.double().numpy()[:, inactive]).mean()
    false_rig = np.abs(w_rig[:, inactive]).mean()
    assert _mae(ict_rig, auto, W) < np.abs(w_rig - W)[:, [ict_rig.index(n) for n in ACTIVE]].mean()
    assert false_auto < 0.7 * false_rig, (false_auto, false_rig)
    # and the estimate is nearer the person's face than the rig's is (in the image plane:
    # from 2D landmarks the depth stays the rig's)
    P = person[ids.numpy()]
    err_person = _xy_error(auto.neutral.double().numpy(), P)
    err_rig = _xy_error(ict_rig.neutral[ids].numpy().astype(np.float64), P)
    assert err_person < 0.8 * err_rig, (err_person, err_rig)


@pytest.mark.slow
def test_gaps_flagged_held_and_interpolated(ict_rig, synthetic):
    from torchface.video import LandmarkTrack

    W, _, _, lt = synthetic
    valid = np.ones(T, bool)
    valid[:5] = False  # no face yet
    valid[60:70] = False  # a hand over the face
    lm = lt.landmarks.copy()
    lm[~valid] = np.nan
    gappy = LandmarkTrack(lm, "ibug68", lt.fps, lt.image_size, valid)
    res = track(gappy, ict_rig, smooth=0)
    np.testing.assert_array_equal(res.face_found.numpy(), valid)
    w = res.weights.double().numpy()
    assert np.isfinite(w).all() and np.isfinite(res.pose.numpy()).all()
    assert (w[:5] == 0).all()  # before the first face: rest, not invented
    # inside the gap: between the neighbours (linear interpolation with smooth=0)
    lo, hi = np.minimum(w[59], w[70]), np.maximum(w[59], w[70])
    assert ((w[60:70] >= lo - 1e-6) & (w[60:70] <= hi + 1e-6)).all()
    assert np.isnan(res.residual_px[60:70].numpy()).all()
    assert np.isnan(res.landmarks[60:70].numpy()).all()
    # a face that leaves for good: held at the last face frame's values
    valid2 = np.ones(T, bool)
    valid2[150:] = False
    lm2 = lt.landmarks.copy()
    res2 = track(LandmarkTrack(lm2, "ibug68", lt.fps, lt.image_size, valid2), ict_rig,
                 smooth=1.0)
    w2 = res2.weights.numpy()
    assert np.allclose(w2[150:], w2[149])


@pytest.mark.slow
def test_streaming_matches_whole_sequence(ict_rig, synthetic):
    _, _, _, lt = synthetic
    whole = track(lt, ict_rig, smooth=1.0)
    chunks = list(track_iter(lt, ict_rig, smooth=1.0, chunk_size=32))
    assert all(len(c) <= 32 for c in chunks)
    frames = torch.cat([c.frames for c in chunks]).numpy()
    np.testing.assert_array_equal(frames, np.arange(T))
    w = torch.cat([c.weights for c in chunks])
    assert (w - whole.weights).abs().max() < 2e-3
    # starting later (--resume) yields exactly the remaining frames
    later = list(track_iter(lt, ict_rig, smooth=1.0, chunk_size=32, start=100,
                            neutral=whole.neutral, focal=float(whole.camera[0, 0])))
    f2 = torch.cat([c.frames for c in later]).numpy()
    np.testing.assert_array_equal(f2, np.arange(100, T))
    assert (torch.cat([c.weights for c in later]) - whole.weights[100:]).abs().max() < 2e-3


def test_lbfgs_solver_option(ict_rig, synthetic):
    W, _, _, lt = synthetic
    from torchface.video import LandmarkTrack

    short = LandmarkTrack(lt.landmarks[:16], "ibug68", lt.fps, lt.image_size, lt.valid[:16])
    a = track(short, ict_rig, solver="exact", neutral_frame=0)
    b = track(short, ict_rig, solver="lbfgs", neutral_frame=0)
    assert (a.weights - b.weights).abs().mean() < 0.02


def test_bad_inputs(ict_rig, synthetic):
    from torchface.core.rig import BlendshapeRig
    from torchface.video import LandmarkTrack

    _, _, _, lt = synthetic
    bare = BlendshapeRig(ict_rig.neutral, ict_rig.deltas, ict_rig.faces, ict_rig.names)
    with pytest.raises(ValueError, match="ibug68"):
        track(lt, bare)
    empty = LandmarkTrack(np.zeros((0, 68, 2), np.float32), "ibug68", 30, (640, 480),
                          np.zeros(0, bool))
    with pytest.raises(ValueError, match="no frames"):
        track(empty, ict_rig)
    with pytest.raises(ValueError, match="smooth"):
        track(lt, ict_rig, smooth=-1)
    with pytest.raises(ValueError, match="neutral frame"):
        valid = lt.valid.copy()
        valid[3] = False
        track(LandmarkTrack(lt.landmarks, "ibug68", 30, lt.image_size, valid), ict_rig,
              neutral_frame=3)


def test_no_face_at_all_warns(ict_rig, synthetic):
    from torchface.video import LandmarkTrack

    _, _, _, lt = synthetic
    none = LandmarkTrack(lt.landmarks[:20], "ibug68", 30, lt.image_size, np.zeros(20, bool))
    with pytest.warns(UserWarning, match="no face"):
        res = track(none, ict_rig)
    assert not bool(res.face_found.any()) and (res.weights == 0).all()


def test_whittaker_zero_lag():
    t = np.arange(200, dtype=np.float64)
    ramp = 0.01 * t + 0.2
    assert np.allclose(whittaker_smooth(ramp, 3.0), ramp, atol=1e-8)  # 2nd differences of a line
    wave = np.sin(2 * np.pi * t / 50)
    g = np.random.default_rng(0)
    sm = whittaker_smooth(wave + 0.2 * g.standard_normal(200), 2.0)
    lag = np.argmax(np.correlate(sm - sm.mean(), wave, "full")) - (len(t) - 1)
    assert lag == 0
    assert jitter(sm[:, None]) < 0.2 * jitter((wave + 0.2 * g.standard_normal(200))[:, None])
    # gaps are filled smoothly from both sides
    v = np.ones(200, bool)
    v[90:110] = False
    filled = whittaker_smooth(np.where(v, ramp, 0.0), 2.0, v)
    assert np.allclose(filled, ramp, atol=1e-6)
    assert smoothing_margin(0) == 8 and smoothing_margin(2.0) > smoothing_margin(1.0)
    with pytest.raises(ValueError):
        whittaker_smooth(ramp, -1.0)


# ------------------------------------------------------------------------- issue 10 pieces
@pytest.fixture(scope="module")
def short(synthetic):
    from torchface.video import LandmarkTrack

    W, pose, _, lt = synthetic
    n = 90
    return W[:n], pose[:n], LandmarkTrack(lt.landmarks[:n], "ibug68", lt.fps, lt.image_size,
                                          lt.valid[:n])


def test_joint_fit_beats_alternation(ict_rig, short):
    W, _, lt = short
    joint = track(lt, ict_rig, estimate_focal=False)
    alt = track(lt, ict_rig, fit="alternate", estimate_focal=False)
    assert _mae(ict_rig, joint, W) < _mae(ict_rig, alt, W), (_mae(ict_rig, joint, W),
                                                              _mae(ict_rig, alt, W))
    assert joint.info.focal_source == "default" and float(joint.camera[0, 0]) == 1280.0


@pytest.mark.slow
def test_missing_points_are_not_missing_frames(ict_rig, short):
    from torchface.video import LandmarkTrack

    W, _, lt = short
    lm = lt.landmarks.copy()
    lm[::2, 0:8] = np.nan  # half the jaw line gone in every other frame
    holed = LandmarkTrack(lm, "ibug68", lt.fps, lt.image_size, lt.valid)
    full = track(lt, ict_rig, estimate_focal=False)
    res = track(holed, ict_rig, estimate_focal=False)
    assert bool(res.face_found.all()) and torch.isfinite(res.weights).all()
    assert _mae(ict_rig, res, W) < _mae(ict_rig, full, W) + 0.01


@pytest.mark.slow
def test_focal_given_estimated_or_from_file(ict_rig, synthetic):
    from torchface.video import LandmarkTrack
    from torchface.video.tracking.tracker import focal_from_fov

    _, _, _, lt = synthetic
    est = track(lt, ict_rig)  # the truth is 1280 px (max(W, H) of the 1280 x 720 frames)
    assert est.info.focal_source == "estimated"
    assert 0.75 * 1280 < float(est.camera[0, 0]) < 1.33 * 1280, float(est.camera[0, 0])
    f = focal_from_fov(60.0, lt.image_size)
    assert abs(f - 640 / np.tan(np.radians(30))) < 1e-6
    res = track(LandmarkTrack(lt.landmarks[:30], "ibug68", 30, lt.image_size, lt.valid[:30]),
                ict_rig, fov=60.0)
    assert res.info.focal_source == "given" and abs(float(res.camera[0, 0]) - f) < 1e-3
    cam = np.array([[1000.0, 0, 640], [0, 1000, 360], [0, 0, 1]])
    filed = LandmarkTrack(lt.landmarks[:30], "ibug68", 30, lt.image_size, lt.valid[:30],
                          camera=cam)
    r2 = track(filed, ict_rig)
    assert r2.info.focal_source == "file" and float(r2.camera[0, 0]) == 1000.0
    with pytest.raises(ValueError, match="focal or fov"):
        track(filed, ict_rig, focal=900, fov=60)


def test_neutral_frames_range(ict_rig, short):
    W, _, lt = short
    res = track(lt, ict_rig, neutral_frames=(0, 20), estimate_focal=False)
    assert _mae(ict_rig, res, W) <= 0.1
    nf = res.info.neutral_frames
    assert nf is not None and int(nf.min()) >= 0 and int(nf.max()) < 20
    with pytest.raises(ValueError, match="neutral_frames"):
        track(lt, ict_rig, neutral_frames=(20, 5))


# ------------------------------------------------------------------ issue 10, second pass
def _false(rig, result):
    inactive = [i for i, n in enumerate(rig.names) if n not in ACTIVE]
    return float(result.weights.double().numpy()[:, inactive].mean())


def test_support_then_refit_beats_plain_eq9(ict_rig, short):
    """The refit (support at 3 lambda, re-fitted without the penalty) activates fewer
    inactive shapes than the plain eq (9), and reads the active ones no worse."""
    W, _, lt = short
    refit = track(lt, ict_rig, estimate_focal=False)
    plain = track(lt, ict_rig, estimate_focal=False, refit=False)
    assert _false(ict_rig, refit) < 0.5 * _false(ict_rig, plain), (
        _false(ict_rig, refit), _false(ict_rig, plain))
    assert _mae(ict_rig, refit, W) < _mae(ict_rig, plain, W), (
        _mae(ict_rig, refit, W), _mae(ict_rig, plain, W))


def test_joint_gauss_newton_beats_block_fit(ict_rig, short):
    """Pose and weights in one Gauss-Newton step (fit="joint") against the same residual
    minimised block by block (fit="blocks")."""
    W, pose, lt = short
    joint = track(lt, ict_rig, estimate_focal=False)
    blocks = track(lt, ict_rig, estimate_focal=False, fit="blocks")
    assert _mae(ict_rig, joint, W) < _mae(ict_rig, blocks, W), (
        _mae(ict_rig, joint, W), _mae(ict_rig, blocks, W))


def test_triangulated_neutral_recovers_depth(ict_rig, short, person):
    """A neutral whose depths are off (as the network's z is at the eyes) is put right by
    triangulating the landmarks over the head's motion."""
    from torchface.video.fitting.solver import SequenceSolver

    _, _, lt = short
    sol = SequenceSolver(ict_rig, "ibug68", lt.image_size)
    truth = torch.as_tensor(person, dtype=ict_rig.dtype)[sol.vertex_ids]
    off = truth.clone()
    g = torch.Generator().manual_seed(0)
    width = float(truth[:, 0].max() - truth[:, 0].min())
    off[:, 2] += 0.08 * width * torch.randn(truth.shape[0], generator=g, dtype=truth.dtype)
    sol.lifter.set_neutral(off)
    pts = torch.as_tensor(lt.landmarks)

    def depth_error(n):
        # the pose's gauge: compare relief (centred depth) only
        dz = (n[:, 2] - n[:, 2].mean()) - (truth[:, 2] - truth[:, 2].mean())
        return float(dz.abs().mean())

    before = depth_error(sol.lifter.neutral)
    after = depth_error(sol.triangulate_neutral(pts, rounds=2))
    assert after < 0.7 * before, (before, after)


# ------------------------------------------------------------------- issue 10, third pass
def _rotation_error_deg(pose_est, pose_true):
    from torchface.geometry.camera import axis_angle_to_matrix

    Re = axis_angle_to_matrix(torch.as_tensor(pose_est[:, :3], dtype=torch.float64))
    Rt = axis_angle_to_matrix(torch.as_tensor(pose_true[:, :3], dtype=torch.float64))
    c = (((Re @ Rt.transpose(-1, -2)).diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)
    return np.degrees(torch.arccos(c).numpy())


@pytest.fixture(scope="module")
def mediapipe_2d(ict_rig, person):
    """The person's face seen as 2D landmarks of the 478-point scheme (x, y only; the points
    without a rig vertex NaN), 0.5 px noise, 90 frames."""
    W, pose = truth_curves(ict_rig, T=90)
    lt = synthesize_landmarks(ict_rig, W, pose, noise_px=0.5, neutral=person, seed=3,
                              scheme="mediapipe478")
    return W, pose, lt


def test_2d_landmarks_of_a_3d_scheme(ict_rig, mediapipe_2d):
    """x, y of a MediaPipe scheme without z (another tracker's output, a CSV): each point
    takes the rig's depth. (They used to read as z = 0, a flat face: rotation error 4-50
    degrees on the known-truth takes.)"""
    W, pose, lt = mediapipe_2d
    assert lt.landmarks.shape[-1] == 2 and np.isnan(lt.landmarks).any()
    # exact projections, not a network's: the rig's own deltas
    res = track(lt, ict_rig, estimate_focal=False, basis="rig")
    err = _rotation_error_deg(res.pose.double().numpy(), pose)
    assert err.mean() < 1.5, err.mean()
    assert _mae(ict_rig, res, W) < 0.1, _mae(ict_rig, res, W)
    # the same points with a NaN z column are read the same
    from torchface.video import LandmarkTrack

    nan_z = np.concatenate([lt.landmarks, np.full(lt.landmarks.shape[:2] + (1,), np.nan,
                                                  np.float32)], -1)
    res3 = track(LandmarkTrack(nan_z, lt.scheme, lt.fps, lt.image_size, lt.valid), ict_rig,
                 estimate_focal=False, basis="rig")
    assert torch.allclose(res3.weights, res.weights, atol=1e-5)


def test_gram_hessian_reaches_the_exact_fit(ict_rig, mediapipe_2d):
    """The default Gauss-Newton matrix from the basis' precomputed Gram matrices
    (hessian="gram") converges to the same fit as the one summed over every point."""
    from torchface.video.fitting.solver import SequenceSolver

    _, _, lt = mediapipe_2d
    pts = torch.as_tensor(lt.landmarks)
    out = {}
    for h in ("exact", "gram"):
        sol = SequenceSolver(ict_rig, "mediapipe478", lt.image_size, hessian=h)
        out[h] = sol.solve(pts)
    dw = (out["gram"]["weights"] - out["exact"]["weights"]).abs()
    assert float(dw.max()) < 5e-3 and float(dw.mean()) < 1e-4, (float(dw.max()),
                                                                 float(dw.mean()))
    assert torch.allclose(out["gram"]["pose"], out["exact"]["pose"], atol=1e-3)
    # a frame with missing points is summed over the points seen
    holed = pts.clone()
    holed[::3, :120] = float("nan")
    a = SequenceSolver(ict_rig, "mediapipe478", lt.image_size, hessian="gram").solve(holed)
    b = SequenceSolver(ict_rig, "mediapipe478", lt.image_size, hessian="exact").solve(holed)
    assert float((a["weights"] - b["weights"]).abs().max()) < 5e-3
    with pytest.raises(ValueError, match="hessian"):
        SequenceSolver(ict_rig, "mediapipe478", lt.image_size, hessian="approx")


def _qp_matrices(monkeypatch):
    """Record the box-QPs the video fit solves: ``(Q, pivoting rounds)`` per call."""
    import torchface.core.solvers as S

    calls, rounds = [], []
    real_qp, real_free = S.solve_box_qp, S._free_solve

    def qp(Q, q, *a, **k):
        rounds.clear()
        w = real_qp(Q, q, *a, **k)
        calls.append((Q.detach().clone(), len(rounds)))
        return w

    def free(*a):
        rounds.append(1)
        return real_free(*a)

    monkeypatch.setattr(S, "solve_box_qp", qp)
    monkeypatch.setattr(S, "_free_solve", free)
    return calls


def test_still_face_pivots_once(ict_rig, monkeypatch):
    """A still neutral face with detector jitter (weights hovering at zero, the refit's
    support empty): every box-QP finishes in one pivoting round, the weights are zero and the
    refit's rounds step the pose alone (their QP has no weights). Its refit QPs used to take
    13-15 rounds, flipping the weights pinned at zero between free and bound."""
    from torchface.video.fitting.solver import SequenceSolver

    T = 64
    pose = np.zeros((T, 6))
    pose[:, 5] = -60.0
    lt = synthesize_landmarks(ict_rig, np.zeros((T, ict_rig.num_shapes)), pose, noise_px=0.5,
                              seed=0)
    sol = SequenceSolver(ict_rig, "ibug68", lt.image_size)
    calls = _qp_matrices(monkeypatch)
    r = sol.solve(torch.as_tensor(lt.landmarks))
    assert float(r["weights"].abs().max()) == 0.0
    rounds = [(Q.shape[-1], n) for Q, n in calls]
    assert rounds == [(53, 1), (53, 1), (0, 0), (0, 0)], rounds  # the refit's QPs are empty
    assert float(r["pose"][:, 5].double().sub(-60.0).abs().max()) < 0.5


def test_face_near_a_wide_angle_camera_keeps_a_convex_qp(ict_rig, monkeypatch):
    """A face 30 cm from a 500 px camera (strong perspective): the Gram expansion's point
    matrices are far from positive semi-definite, so without the depth ridge the box-QP's
    matrix is indefinite (where block pivoting can cycle to its cap); with it every QP matrix
    is positive definite and the fit stays accurate."""
    from torchface.video.fitting.solver import SequenceSolver

    T = 24
    t = np.arange(T) / 30.0
    W = np.zeros((T, ict_rig.num_shapes))
    W[:, ict_rig.index("jawOpen")] = 0.4 + 0.3 * np.sin(t)
    W[:, ict_rig.index("mouthSmile_L")] = 0.5
    pose = np.zeros((T, 6))
    pose[:, 1] = 0.3 * np.sin(2 * t)
    pose[:, 5] = -30.0
    lt = synthesize_landmarks(ict_rig, W, pose, focal=500, noise_px=0.5, seed=0)
    pts = torch.as_tensor(lt.landmarks)
    least = {}
    for gap in (float("inf"), None):
        sol = SequenceSolver(ict_rig, "ibug68", lt.image_size, focal=500)
        if gap is not None:
            sol.gram_gap = gap
        calls = _qp_matrices(monkeypatch)
        r = sol.solve(pts)
        e = [torch.linalg.eigvalsh(Q.double()) for Q, _ in calls if Q.ndim == 3]
        least[gap] = min(float((v[:, 0] / v[:, -1]).min()) for v in e)
        monkeypatch.undo()
    assert least[float("inf")] < -1e-3, least  # the expansion alone: indefinite
    assert least[None] > 0, least  # the default: positive definite
    assert float((r["weights"].double() - torch.as_tensor(W)).abs().mean()) < 2e-3

