"""The fused head rotation (torchface.video.fitting.orientation): its parts on exact cases, and on a
rendered ICT head nodding through the real network, a rotation closer to the truth than the
fit's."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from tests._render import ict_head_clip, rotation
from torchface.geometry.camera import axis_angle_to_matrix, matrix_to_axis_angle
from torchface.video.fitting.orientation import (
    MIN_POINTS,
    fuse_pose,
    fuse_rotations,
    network_rotation,
    project_to_rotation,
    ray_rotation,
    rotation_offset,
)


def _angle_deg(A, B):
    M = A @ B.transpose(-1, -2)
    c = ((M.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)
    return torch.rad2deg(torch.arccos(c))


def _as_network(X_cam):
    """Camera-frame points -> the network's convention (x, y down, depth away)."""
    return X_cam * X_cam.new_tensor([1.0, -1.0, -1.0])


def test_network_rotation_recovers_a_similarity(ict_rig):
    """The rig's landmark vertices turned, scaled and moved, as the network reports them (y
    down, depth away), some points missing: the rotation comes back, no mirror."""
    from torchface.video.fitting.solver import correspondence

    _, verts = correspondence(ict_rig, "mediapipe478")
    X = ict_rig.neutral[verts].double()
    R = torch.stack([rotation([0.3, -1.0, 0.2], 0.5), rotation([1.0, 0.1, 0.0], -0.2)])
    Y = _as_network(30.0 * X @ R.transpose(-1, -2) + torch.tensor([5.0, -2.0, 40.0]))
    Y[0, :20] = float("nan")
    got = network_rotation(Y, X)
    assert float(_angle_deg(got, R).max()) < 1e-6
    assert torch.allclose(torch.linalg.det(got), torch.ones(2, dtype=got.dtype))
    # float32 in, float32 out; too few points: the identity
    few = Y.float().clone()
    few[1, MIN_POINTS - 1:] = float("nan")
    out = network_rotation(few, X.float())
    assert out.dtype == torch.float32
    assert torch.equal(out[1], torch.eye(3))
    with pytest.raises(ValueError, match="points must be"):
        network_rotation(Y[..., :2], X)
    with pytest.raises(ValueError, match="rig_points must be"):
        network_rotation(Y, X[:-1])


def test_ray_rotation_turns_the_axis_onto_the_ray():
    c = torch.tensor([[0.0, 0.0, -50.0], [10.0, -4.0, -60.0], [-30.0, 20.0, -40.0]],
                     dtype=torch.float64)
    R = ray_rotation(c)
    axis = torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64)
    np.testing.assert_allclose((R @ axis).numpy(), (c / c.norm(dim=-1, keepdim=True)).numpy(),
                               atol=1e-12)
    assert torch.allclose(R[0], torch.eye(3, dtype=R.dtype))


def test_offset_and_fusion():
    g = torch.Generator().manual_seed(0)
    fit = axis_angle_to_matrix(0.2 * torch.randn(40, 3, generator=g, dtype=torch.float64))
    C0 = rotation([0.2, 1.0, -0.3], math.radians(2.0))
    network = C0.T @ fit  # C0 @ network == fit
    assert float(_angle_deg(rotation_offset(fit, network), C0)) < 1e-9
    # weight 0: the fit's; weight 1: the network's through the offset; 0.5 in between
    other = axis_angle_to_matrix(0.01 * torch.randn(40, 3, generator=g, dtype=torch.float64))
    net = C0.T @ other @ fit
    assert torch.allclose(fuse_rotations(fit, net, C0, 0.0), fit)
    assert torch.allclose(fuse_rotations(fit, net, C0, 1.0), C0 @ net)
    half = fuse_rotations(fit, net, C0, 0.5)
    a, b = _angle_deg(half, fit), _angle_deg(half, C0 @ net)
    assert torch.allclose(a, b, atol=1e-6) and float(a.max()) > 0
    with pytest.raises(ValueError, match="weight"):
        fuse_rotations(fit, net, C0, 1.5)
    with pytest.raises(ValueError, match="same"):
        rotation_offset(fit, net[:-1])
    # project_to_rotation leaves a rotation alone and never gives a mirror
    assert torch.allclose(project_to_rotation(fit), fit)
    assert float(torch.linalg.det(project_to_rotation(-torch.eye(3)))) > 0


def test_fuse_pose_keeps_the_face_in_place(ict_rig):
    """The fused pose turns the head about the given centre: its camera-frame position stays;
    frames whose points have no depth keep their pose."""
    from torchface.video.fitting.solver import correspondence

    _, verts = correspondence(ict_rig, "mediapipe478")
    X = ict_rig.neutral[verts].double()
    R_true = torch.stack([rotation([1.0, 0.2, 0.0], 0.1 * k) for k in range(4)])
    t = torch.tensor([0.0, -1.0, -60.0], dtype=torch.float64).expand(4, 3)
    Y = _as_network(20.0 * X @ R_true.transpose(-1, -2))
    # the fit is off by 3 degrees of pitch in frames 1-3
    R_fit = torch.stack([rotation([1.0, 0.0, 0.0], math.radians(3.0 * (k > 0))) for k in
                         range(4)]) @ R_true
    pose = torch.cat([matrix_to_axis_angle(R_fit), t], -1)
    centre = X.mean(0).expand(4, 3)
    C = rotation_offset(R_fit[:1], (ray_rotation(t) @ network_rotation(Y, X))[:1])
    Y[3, :, 2] = float("nan")
    out = fuse_pose(pose, Y, X, centre, C)
    err = _angle_deg(axis_angle_to_matrix(out[:, :3]), R_true)
    assert float(err[0]) < 1e-6
    np.testing.assert_allclose(err[1:3].numpy(), 1.5, atol=0.05)  # half of the 3 degrees
    assert torch.equal(out[3], pose[3])
    cam = lambda p: (axis_angle_to_matrix(p[:, :3]) @ centre[..., None])[..., 0] + p[:, 3:]  # noqa: E731
    np.testing.assert_allclose(cam(out).numpy(), cam(pose).numpy(), atol=1e-9)


def test_tracker_says_where_the_rotation_comes_from():
    from torchface import load_rig
    from torchface.video import LandmarkTrack
    from torchface.video.tracking.tracker import SequenceTracker

    builtin = load_rig("builtin")
    pts = np.random.default_rng(0).uniform(200, 300, (4, 68, 2))
    lm = LandmarkTrack(pts, "ibug68", 30.0, (640, 480), np.ones(4, bool))
    assert SequenceTracker(lm, builtin).info.rotation == "fit: the ibug68 points have no depth"
    assert SequenceTracker(lm, builtin, rotation="fit").info.rotation == "fit"
    with pytest.raises(ValueError, match="rotation must be"):
        SequenceTracker(lm, builtin, rotation="network")


@pytest.mark.slow
def test_fused_rotation_follows_a_nod_better_than_the_fit(ict_rig, ict_head_path, models_dir,
                                                          tmp_path):
    """Through the real detector: a rendered ICT head nodding (pitch +-8 degrees) and turning,
    opening its jaw, blinking and lowering its brows. The fit's rotation takes up part of the
    expression; the fused one is closer to the truth, and the weights are the same."""
    from torchface.video import FaceTracker, detect_landmarks
    from torchface.video.tracking.tracker import track

    T = 48
    t = np.arange(T)
    jaw = np.where((t >= 8) & (t < 20), 0.8 * np.sin((t - 8) / 12 * np.pi), 0.0)
    blink = np.where((t >= 26) & (t < 34), np.sin((t - 26) / 8 * np.pi), 0.0)
    brow = np.where(t >= 36, 0.8 * np.sin((t - 36) / 12 * np.pi), 0.0)
    R = torch.stack([rotation([1.0, 0.0, 0.0], math.radians(8 * math.sin(k / 6)))
                     @ rotation([0.0, 1.0, 0.0], math.radians(10 * math.sin(k / 9 + 1)))
                     for k in range(T)])
    clip = tmp_path / "nod.mp4"
    ict_head_clip(clip, ict_head_path, {"jawOpen": jaw, "eyeBlink_L": blink,
                                        "browDown_L": brow, "browDown_R": brow}, R)
    lm = detect_landmarks(str(clip), tracker=FaceTracker(models_dir=models_dir))
    torch.set_num_threads(1)
    fit = track(lm, ict_rig, rotation="fit")
    fused = track(lm, ict_rig)
    assert fused.info.rotation == "fused" and fused.info.rotation_offset.shape == (3, 3)
    e_fit = float(_angle_deg(axis_angle_to_matrix(fit.pose[:, :3].double()), R).mean())
    e_fused = float(_angle_deg(axis_angle_to_matrix(fused.pose[:, :3].double()), R).mean())
    assert e_fused < 0.85 * e_fit, (e_fused, e_fit)
    assert torch.equal(fit.weights, fused.weights)
    # the face stays where the fit put it: the overlay moves by a fraction of a pixel
    assert float((fused.residual_px - fit.residual_px).mean()) < 0.3


def test_exact_3d_landmarks_keep_the_true_rotation(ict_rig):
    """Exact projections of the ICT face rig turning, at rest, with the depth the networks
    report, seen on the optical axis through a long lens (where the network's view along the
    ray and the camera's agree): the fused rotation stays on the truth, so the conventions of
    the network's points are right. Without the depth the tracker keeps the fit's rotation and
    says why. (With expressions the network's rotation, of the rig's neutral, is off by what
    they move: the fused one is for the networks' points, whose own errors are larger;
    ``rotation="fit"`` for exact landmarks.)"""
    from torchface.synthetic import synthesize_landmarks
    from torchface.video.tracking.tracker import track

    T = 24
    k = torch.arange(T, dtype=torch.float64)
    W = torch.zeros(T, ict_rig.num_shapes, dtype=torch.float64)
    rot = torch.stack([0.12 * torch.sin(k / 4), 0.25 * torch.sin(k / 6 + 1),
                       0.05 * torch.sin(k / 5)], -1)
    pose = torch.cat([rot, torch.tensor([0.0, 0.0, -550.0], dtype=torch.float64).expand(T, 3)], -1)
    R = axis_angle_to_matrix(rot)
    for depth, want in ((True, "fused"), (False, "fit: no calibration frame has the network's "
                                                    "depth")):
        lm = synthesize_landmarks(ict_rig, W, pose, image_size=(640, 480), focal=8000.0,
                                  scheme="mediapipe478", depth=depth)
        res = track(lm, ict_rig, focal=8000.0, readout="off")
        assert res.info.rotation == want
        err = _angle_deg(axis_angle_to_matrix(res.pose[:, :3].double()), R)
        assert float(err.mean()) < 0.2, float(err.mean())
    with pytest.raises(ValueError, match="depth is for"):
        synthesize_landmarks(ict_rig, W, pose, depth=True)


def test_frame_rotation_matches_the_batched_fusion(ict_rig):
    """Live tracking's NumPy fusion, one frame at a time: the same poses as ``fuse_pose``
    with the offset over the frames seen so far."""
    from torchface.video.fitting.frame_fit import FrameRotation
    from torchface.video.fitting.solver import correspondence

    _, verts = correspondence(ict_rig, "mediapipe478")
    X = ict_rig.neutral[verts].double()
    g = torch.Generator().manual_seed(2)
    T = 6
    R_true = axis_angle_to_matrix(0.2 * torch.randn(T, 3, generator=g, dtype=torch.float64))
    t = torch.tensor([3.0, -2.0, -60.0], dtype=torch.float64) + torch.randn(
        T, 3, generator=g, dtype=torch.float64)
    Y = _as_network(20.0 * X @ R_true.transpose(-1, -2)
                    + 0.05 * torch.randn(T, len(X), 3, generator=g, dtype=torch.float64))
    Y[2, :10] = float("nan")
    R_fit = axis_angle_to_matrix(0.02 * torch.randn(T, 3, generator=g, dtype=torch.float64)) \
        @ R_true
    pose = torch.cat([matrix_to_axis_angle(R_fit), t], -1)
    centre = X.mean(0) + torch.randn(T, 3, generator=g, dtype=torch.float64)
    live = FrameRotation(X.numpy())
    net = ray_rotation(t) @ network_rotation(Y, X)
    for k in range(T):
        got = live(Y[k].numpy(), pose[k].numpy(), centre[k].numpy(), fuse=k > 0)
        if k == 0:
            assert np.array_equal(got, pose[0].numpy())
            continue
        C = rotation_offset(R_fit[:k + 1], net[:k + 1])
        want = fuse_pose(pose[k:k + 1], Y[k:k + 1], X, centre[k:k + 1], C)[0]
        np.testing.assert_allclose(got, want.numpy(), atol=1e-9)
    assert live.frames == T
    few = Y[0].numpy().copy()
    few[MIN_POINTS - 1:] = np.nan
    assert np.array_equal(live(few, pose[0].numpy(), centre[0].numpy()), pose[0].numpy())


def test_live_tracker_says_where_the_rotation_comes_from():
    from torchface import load_rig
    from torchface.video.live.tracker import LiveTracker

    builtin = load_rig("builtin")
    assert LiveTracker(builtin, (640, 480)).rotation == "fused"  # its 468-point mesh
    assert (LiveTracker(builtin, (640, 480), scheme="ibug68").rotation
            == "fit: the ibug68 points have no depth")
    assert LiveTracker(builtin, (640, 480), rotation="fit").rotation == "fit"
    with pytest.raises(ValueError, match="rotation must be"):
        LiveTracker(builtin, (640, 480), rotation="both")


def test_no_face_keeps_the_fit_rotation_and_says_why(ict_rig):
    from torchface.video import LandmarkTrack
    from torchface.video.tracking.tracker import track

    none = LandmarkTrack(np.full((6, 478, 3), np.nan, np.float32), "mediapipe478", 30.0,
                         (640, 480), np.zeros(6, bool))
    with pytest.warns(UserWarning, match="no face"):
        res = track(none, ict_rig)
    assert res.info.rotation == "fit: no calibration frame has a face"
