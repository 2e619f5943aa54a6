"""Landmark-guided non-rigid ICP and the barycentric map, on a new ICT identity re-meshed to
another topology, in millimetres, with a rigid motion."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from torchface.retarget.registration import (
    RegistrationResult,
    barycentric_map,
    check_mesh,
    closest_points,
    register,
    similarity_transform,
)


@pytest.fixture(scope="module")
def ict(ict_arrays):
    return ict_arrays


@pytest.fixture(scope="module")
def target(remeshed_case):
    return remeshed_case[0]


@pytest.fixture(scope="module")
def registered(remeshed_case):
    # register(rig neutral, rig faces, target, template_landmarks=ibug68, target_landmarks=...)
    # with its defaults, as the intermediate space ran it (shared: the suite's costliest step)
    return remeshed_case[3].space.registration


def test_synthetic_target_is_another_mesh_in_mm(ict, target):
    V = len(ict["neutral"])
    assert abs(len(target.neutral) - 6500) <= 10 and len(target.neutral) != V
    check_mesh(target.neutral, target.faces, name="target")  # edge-manifold, finite
    # each target vertex is a convex combination of rig-topology vertices
    S = target.remesh
    assert np.allclose(np.asarray(S.sum(1)).ravel(), 1.0) and S.min() >= 0
    # millimetres: about ten times the rig's size
    size = lambda x: np.sqrt(((x - x.mean(0)) ** 2).sum(1).mean())  # noqa: E731
    assert 9.0 < size(target.neutral) / size(ict["neutral"]) < 11.0
    assert len(target.landmarks) == 68 and target.landmarks.max() < len(target.neutral)


def test_similarity_transform_recovers_a_known_one():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(30, 3))
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    R = q * np.sign(np.linalg.det(q))
    dst = 7.5 * src @ R.T + np.array([1.0, -2.0, 3.0])
    s, R2, t = similarity_transform(src, dst)
    assert s == pytest.approx(7.5, rel=1e-12)
    assert np.allclose(R2, R, atol=1e-12) and np.allclose(t, [1, -2, 3], atol=1e-10)
    with pytest.raises(ValueError, match="collinear"):
        similarity_transform(np.zeros((5, 3)), np.zeros((5, 3)))


def test_closest_points_match_trimesh(ict):
    import trimesh

    v, f = ict["neutral"].astype(np.float64), ict["faces"]
    pts = v[::7] + np.random.default_rng(1).normal(scale=0.3, size=v[::7].shape)
    fid, bary, closest, dist = closest_points(pts, v, f)
    _, d_ref, _ = trimesh.proximity.closest_point(trimesh.Trimesh(v, f, process=False), pts)
    assert np.abs(dist - d_ref).max() < 1e-8
    assert np.allclose(np.einsum("qk,qkd->qd", bary, v[f[fid]]), closest)
    assert (bary >= -1e-12).all() and np.allclose(bary.sum(1), 1.0)


def test_register_lands_on_the_target(ict, target, registered):
    r = registered
    assert isinstance(r, RegistrationResult)
    assert r.vertices.shape == ict["neutral"].shape and np.array_equal(r.faces, ict["faces"])
    mean, p95 = r.surface_error()
    assert mean < 0.3 and p95 < 0.6  # mm, template to target surface
    # against the known correspondence (where each template vertex truly belongs)
    err = np.linalg.norm(r.vertices - target.truth, axis=1)
    assert err.mean() < 2.5 and np.median(err) < 1.5
    # landmarks of the registered template sit on the target's landmark vertices
    assert r.landmark_error.mean() < 1.0
    # the pre-alignment found the cm -> mm scale and the rigid motion
    assert r.scale == pytest.approx(10.0, rel=0.1)
    assert np.abs(r.rotation - target.rotation).max() < 0.1
    back = r.to_template_frame(r.to_target_frame(ict["neutral"]))
    assert np.allclose(back, ict["neutral"], atol=1e-9)
    # correspondences: template vertex -> point of the target surface
    corr = np.einsum("vk,vkd->vd", r.barycentric, target.neutral[target.faces[r.face_ids]])
    assert np.allclose(np.linalg.norm(corr - r.vertices, axis=1), r.distance, atol=1e-9)


def test_barycentric_map_round_trip(target, registered):
    bmap = barycentric_map(target.neutral, registered.vertices, registered.faces)
    assert bmap.num_target_vertices == len(target.neutral)
    assert np.allclose(bmap.apply(registered.vertices), target.neutral, atol=1e-9)
    on_surface = bmap.apply(registered.vertices, offsets=False)
    off = np.linalg.norm(on_surface - target.neutral, axis=1)
    # the target's rim overhangs the template's by a few mm (held by the stiffness there)
    assert np.median(off) < 0.2 and off.mean() < 1.0  # mm
    assert np.allclose(off, bmap.distance)
    # torch: batched, dtype and autograd follow the input
    x = torch.tensor(registered.vertices, dtype=torch.float32).expand(4, -1, -1).clone()
    x.requires_grad_(True)
    out = bmap.apply(x)
    assert out.shape == (4, len(target.neutral), 3) and out.dtype == torch.float32
    out.sum().backward()
    assert x.grad is not None and torch.isfinite(x.grad).all()
    assert np.allclose(out[0].detach().numpy(), target.neutral, atol=1e-2)


def test_bad_input_names_the_problem(ict, target):
    v, f, lm = ict["neutral"], ict["faces"], ict["landmarks_ibug68"]
    good = (target.neutral, target.faces)

    def reg(mesh=good, t_lm=lm, g_lm=target.landmarks):
        return register(v, f, mesh, template_landmarks=t_lm, target_landmarks=g_lm)

    with pytest.raises(ValueError, match="empty"):
        reg(mesh=(np.zeros((0, 3)), np.zeros((0, 3), int)))
    nonmanifold = np.vstack([target.faces, [[target.faces[0, 0], target.faces[0, 1],
                                             len(target.neutral)]]])
    with pytest.raises(ValueError, match="non-manifold"):
        reg(mesh=(np.vstack([target.neutral, [[0.0, 0.0, 0.0]]]), nonmanifold))
    nan = target.neutral.copy()
    nan[5] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        reg(mesh=(nan, target.faces))
    bad = target.landmarks.copy()
    bad[3] = len(target.neutral) + 4
    with pytest.raises(ValueError, match="out of range"):
        reg(g_lm=bad)
    with pytest.raises(ValueError, match="at least 5 landmarks"):
        reg(t_lm=lm[:4], g_lm=target.landmarks[:4])
    with pytest.raises(ValueError, match="one for one"):
        reg(g_lm=target.landmarks[:60])
    with pytest.raises(ValueError, match="NaN"):
        reg(g_lm=np.r_[target.landmarks[:-1], np.nan])
