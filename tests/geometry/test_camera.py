"""The one camera (torchface.geometry.camera): the tracker's projection and the renderer's
pinhole camera are the same map, on the ICT rig's real landmark vertices."""

from __future__ import annotations

import math

import pytest
import torch

from torchface.geometry.camera import (
    OrthographicCamera,
    PinholeCamera,
    as_image_size,
    axis_angle_to_matrix,
    camera_matrix,
    fit_camera,
    normalize_pixels,
    project,
    quaternion_from_axis_angle,
    transform_points,
)


def _poses(B, seed=0):
    g = torch.Generator().manual_seed(seed)
    rot = (torch.rand(B, 3, generator=g, dtype=torch.float64) - 0.5) * 0.8
    t = torch.cat([torch.randn(B, 2, generator=g, dtype=torch.float64) * 3,
                   -60 + torch.randn(B, 1, generator=g, dtype=torch.float64) * 5], 1)
    return torch.cat([rot, t], 1)


def test_image_size_and_intrinsics():
    assert as_image_size(64) == (64, 64) and as_image_size((640, 360)) == (640, 360)
    for bad in ((0, 3), (3,), (2, 3, 4)):
        with pytest.raises(ValueError):
            as_image_size(bad)
    K = camera_matrix((640, 360), fov=90.0, dtype=torch.float64)
    assert math.isclose(float(K[0, 0]), 320.0) and K[0, 2] == 320 and K[1, 2] == 180
    K2 = camera_matrix((640, 360), (500.0, 510.0), principal=(300.0, 170.0))
    assert K2.tolist() == [[500, 0, 300], [0, 510, 170], [0, 0, 1]]
    with pytest.raises(ValueError):
        camera_matrix((640, 360), 500.0, fov=60.0)
    with pytest.raises(ValueError):
        camera_matrix((640, 360), fov=180.0)


def test_renderer_camera_is_the_tracking_projection(ict_rig64):
    """``PinholeCamera.from_pose(pose, K).screen`` == ``project(.., pose, K, depth=True)``, and
    a (3, 4) ``[R | t]`` pose == the axis-angle one: no flips between the two halves."""
    X = ict_rig64.neutral[ict_rig64.landmarks["ibug68"]].double()
    K = camera_matrix((1280, 720), dtype=torch.float64)
    poses = _poses(5)
    uvd = project(X, poses, K, depth=True)
    assert uvd.shape == (5, 68, 3)
    assert torch.equal(uvd[..., :2], project(X, poses, K))
    P = transform_points(X, poses)
    assert torch.allclose(uvd[..., 2], -P[..., 2]) and (uvd[..., 2] > 0).all()
    Rt = torch.cat([axis_angle_to_matrix(poses[:, :3]), poses[:, 3:, None]], -1)
    assert torch.allclose(project(X, Rt, K, depth=True), uvd, atol=1e-9)
    for b in range(5):
        cam = PinholeCamera.from_pose(poses[b], K)
        assert torch.allclose(cam.screen(X, (1280, 720)), uvd[b], atol=1e-9)
        # a frame shown at half size: the same points at half the pixel coordinates
        half = PinholeCamera.from_pose(poses[b], K, scale=0.5).screen(X, (640, 360))
        assert torch.allclose(half[:, :2], 0.5 * uvd[b, :, :2], atol=1e-9)
    # back through the intrinsics: the normalised coordinates are x / depth, y / depth
    xy = normalize_pixels(uvd[..., :2], K)
    assert torch.allclose(xy, P[..., :2] / uvd[..., 2:], atol=1e-12)
    # a batch of cameras
    Kb = torch.stack([K, 2 * K.tril(-1) + K.triu()])
    assert torch.allclose(project(X, poses[:2], Kb)[0], uvd[0, :, :2])


def test_frontal_face_reads_as_an_image(ict_rig64):
    """The identity pose is a face looking into the camera: the subject's right eye (iBUG 36)
    on the image's left, the chin below the nose, for the pinhole and the front view alike."""
    X = ict_rig64.neutral[ict_rig64.landmarks["ibug68"]]
    pin = PinholeCamera(focal=800.0, translation=(0.0, 0.0, -60.0)).screen(X, (640, 480))
    ortho = fit_camera(X, (640, 480)).screen(X, (640, 480))
    for s in (pin, ortho):
        assert s[36, 0] < s[45, 0] and s[8, 1] > s[30, 1]
        assert (s[:, 0] > 0).all() and (s[:, 0] < 640).all() and (s[:, 1] < 480).all()
    # the orthographic camera's rotation turns the world about its centre
    turn = axis_angle_to_matrix(torch.tensor([0.0, 0.6, 0.0]))
    cam = OrthographicCamera(scale=4.0, center=(0.0, 0.0, 0.0), rotation=turn)
    assert torch.allclose(cam.view(X), X @ turn.T.to(X.dtype))


def test_quaternion_order_is_gltf():
    q = quaternion_from_axis_angle(torch.tensor([[0.0, 0.0, math.pi / 2]], dtype=torch.float64))
    s = math.sqrt(0.5)
    assert torch.allclose(q, torch.tensor([[0.0, 0.0, s, s]], dtype=torch.float64))
