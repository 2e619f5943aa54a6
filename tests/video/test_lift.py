"""Head pose and lifting (torchface.video.fitting.lift) on the ICT rig's real landmark vertices."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from torchface.geometry.camera import (
    axis_angle_to_matrix,
    camera_matrix,
    matrix_to_axis_angle,
    project,
    transform_points,
)
from torchface.video.fitting.lift import (
    Lifter,
    back_project,
    estimate_neutral,
    rigidity_weights,
    solve_pose,
)


@pytest.fixture(scope="module")
def ibug(ict_rig64):
    ids = ict_rig64.landmarks["ibug68"]
    return ict_rig64.neutral[ids], ict_rig64.deltas[:, ids]


def _poses(B, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    rot = (torch.rand(B, 3, generator=g, dtype=dtype) - 0.5) * 0.8
    t = torch.cat([torch.randn(B, 2, generator=g, dtype=dtype) * 3,
                   -60 + torch.randn(B, 1, generator=g, dtype=dtype) * 5], 1)
    return torch.cat([rot, t], 1)


def test_camera_matrix_defaults_and_errors():
    K = camera_matrix((640, 360))
    assert K[0, 0] == 640 and K[1, 1] == 640 and K[0, 2] == 320 and K[1, 2] == 180
    assert camera_matrix((640, 360), focal=500.0)[0, 0] == 500
    with pytest.raises(ValueError):
        camera_matrix((0, 360))
    with pytest.raises(ValueError):
        camera_matrix((640, 360), focal=-1.0)


def test_rotation_round_trip_and_identity():
    g = torch.Generator().manual_seed(0)
    r = (torch.rand(500, 3, generator=g, dtype=torch.float64) - 0.5) * 6.0
    R = axis_angle_to_matrix(r)
    eye = torch.eye(3, dtype=torch.float64).expand(500, 3, 3)
    assert torch.allclose(R @ R.transpose(-1, -2), eye, atol=1e-12)
    assert torch.allclose(axis_angle_to_matrix(matrix_to_axis_angle(R)), R, atol=1e-10)
    assert torch.allclose(axis_angle_to_matrix(torch.zeros(3)), torch.eye(3))
    assert matrix_to_axis_angle(torch.eye(3)).abs().max() == 0


def test_project_convention(ibug):
    """A frontal face in front of the camera: the subject's right eye (iBUG 36) on the image's
    left, the chin below the nose."""
    X, _ = ibug
    K = camera_matrix((1280, 720), dtype=torch.float64)
    uv = project(X, torch.tensor([0, 0, 0, 0, 0, -60.0], dtype=torch.float64), K)
    assert uv[36, 0] < 640 < uv[45, 0]
    assert uv[8, 1] > uv[30, 1]
    P = transform_points(X, torch.tensor([0, 0, 0, 0, 0, -60.0], dtype=torch.float64))
    assert (P[:, 2] < 0).all()


def test_solve_pose_exact_batched(ibug):
    X, _ = ibug
    K = camera_matrix((1280, 720), dtype=torch.float64)
    pose = _poses(64)
    uv = project(X, pose, K)
    est = solve_pose(X, uv, K)
    assert est.shape == (64, 6)
    assert torch.allclose(axis_angle_to_matrix(est[:, :3]), axis_angle_to_matrix(pose[:, :3]),
                          atol=1e-8)
    assert torch.allclose(est[:, 3:], pose[:, 3:], atol=1e-6)
    # a single frame works too, float32 follows the input
    one = solve_pose(X.float(), uv[0].float(), K.float())
    assert one.shape == (6,) and one.dtype == torch.float32


def test_solve_pose_agrees_with_opencv(ibug):
    cv2 = pytest.importorskip("cv2")
    X, _ = ibug
    K = camera_matrix((1280, 720), dtype=torch.float64)
    pose = _poses(20, seed=1)
    g = torch.Generator().manual_seed(2)
    uv = project(X, pose, K) + 1.5 * torch.randn(20, 68, 2, generator=g, dtype=torch.float64)
    est = solve_pose(X, uv, K, iterations=15)
    flip = np.diag([1.0, -1.0, -1.0])  # OpenCV's camera has y down and looks down +z
    for i in range(20):
        ok, rvec, tvec = cv2.solvePnP(X.numpy(), uv[i].numpy(), K.numpy(), None,
                                      flags=cv2.SOLVEPNP_ITERATIVE)
        assert ok
        R_cv = flip @ cv2.Rodrigues(rvec)[0]
        np.testing.assert_allclose(axis_angle_to_matrix(est[i, :3]).numpy(), R_cv, atol=1e-4)
        np.testing.assert_allclose(est[i, 3:].numpy(), flip @ tvec.ravel(), atol=1e-3)


def test_solve_pose_errors(ibug):
    X, _ = ibug
    K = camera_matrix((640, 480))
    with pytest.raises(ValueError, match="at least 4"):
        solve_pose(X[:3].float(), torch.zeros(1, 3, 2), K)
    with pytest.raises(ValueError):
        solve_pose(X[:10].float(), torch.zeros(2, 12, 2), K)


def test_back_project_inverts_projection(ibug):
    X, D = ibug
    K = camera_matrix((1280, 720), dtype=torch.float64)
    pose = _poses(8, seed=3)
    S = X + 0.7 * D[26]  # jawOpen at 0.7 (ICT order: index 26)
    uv = project(S, pose, K)
    lifted = back_project(uv, pose, K, S)
    assert torch.allclose(lifted, S.expand(8, -1, -1), atol=1e-8)
    # with the rig's neutral for depth the image-plane motion is kept, depth is the neutral's
    lifted0 = back_project(uv, pose, K, X)
    assert torch.allclose(project(lifted0, pose, K), uv, atol=1e-6)


def test_back_project_with_model_z(ibug):
    """The 2D+z path: depths in pixel units relative to their mean give the true points."""
    X, _ = ibug
    K = camera_matrix((1280, 720), dtype=torch.float64)
    pose = _poses(4, seed=4)
    P = transform_points(X, pose)
    uv = project(X, pose, K)
    depth = -P[..., 2]
    z = (depth - depth.mean(-1, keepdim=True)) * K[0, 0] / depth.mean(-1, keepdim=True) + 17.0
    lifted = back_project(uv, pose, K, X, z)
    assert (lifted - X).norm(dim=-1).max() < 1e-9


def test_rigidity_weights_favour_rigid_points(ibug):
    _, D = ibug
    w = rigidity_weights(D)
    assert w.shape == (68,) and (w > 0).all() and (w <= 1).all()
    # the nose bridge (27) and the eyes' outer corners stay; the lower lip (57) and chin move
    assert w[27] > w[57] and w[27] > w[8]


def test_estimate_neutral_picks_least_expressive(ibug):
    X, D = ibug
    T = 40
    g = torch.Generator().manual_seed(5)
    act = torch.rand(T, generator=g, dtype=torch.float64)
    act[::5] = 0.0  # every fifth frame neutral
    sketches = X + act[:, None, None] * D[26]
    sketches = sketches + 0.01 * torch.randn(sketches.shape, generator=g, dtype=torch.float64)
    est = estimate_neutral(sketches, act, quantile=0.2)
    assert (est - X).norm(dim=-1).mean() < 0.01
    valid = torch.zeros(T, dtype=torch.bool)
    with pytest.raises(ValueError):
        estimate_neutral(sketches, act, valid)


def test_lifter_recovers_person_deviation(ict_rig64):
    """Sketch = rig neutral + (lifted - person's neutral): a different identity is not read
    as expression."""
    ids = ict_rig64.landmarks["ibug68"]
    K = camera_matrix((1280, 720), dtype=torch.float64)
    lifter = Lifter(ict_rig64, ids, K)
    g = torch.Generator().manual_seed(6)
    person = lifter.rig_neutral + 0.3 * torch.randn(68, 3, generator=g, dtype=torch.float64)
    lifter.set_neutral(person)
    w = torch.zeros(2, ict_rig64.num_shapes, dtype=torch.float64)
    w[1, 26] = 0.5
    pose = _poses(2, seed=7)
    uv = project(lifter.shape(w), pose, K)
    est = lifter.pose(uv, w)
    sketch = lifter.sketch(uv, est, w)
    expected = lifter.rig_neutral + torch.einsum("bn,nkc->bkc", w, lifter.deltas)
    assert torch.allclose(sketch, expected, atol=1e-6)
