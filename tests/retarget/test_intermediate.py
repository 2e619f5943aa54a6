"""The intermediate model space end to end: register the rig's neutral onto a different
face and mesh, transfer the AUs, optimise the sketch there, map it back."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from torchface.retarget.intermediate import (
    IntermediateSpace,
    SketchResult,
    optimize_sketch,
)
from torchface.retarget.registration import check_mesh
from torchface.synthetic import random_weights, remesh, synthetic_target


@pytest.fixture(scope="module")
def ict(ict_arrays):
    return ict_arrays


def _target(ict, seed, **kw):
    return synthetic_target(ict["neutral"], ict["faces"], ict["identity_modes"],
                            ict["landmarks_ibug68"], seed=seed, **kw)


def _scores(w_true, w_est, active=0.05):
    a, b = w_true > active, w_est > active
    f1 = 2 * (a & b).sum() / max(a.sum() + b.sum(), 1)
    return f1, np.abs(w_true - w_est).mean()


@pytest.fixture(scope="module")
def case(remeshed_case):
    # optimize_sketch on a new identity re-meshed to 6,500 vertices (shared with the
    # registration tests, see conftest.py)
    return remeshed_case


@pytest.mark.slow
def test_recovers_known_weights_on_another_face_and_mesh(ict_rig, case):
    target, w, sketch, res = case
    assert isinstance(res, SketchResult)
    N = ict_rig.num_shapes
    assert res.weights.shape == (N,) and res.weights.dtype == ict_rig.dtype
    assert res.names == ict_rig.names
    assert res.gammas.shape == (101,) and res.rms.shape == (101,)
    assert res.all_weights.shape == (101, N)
    assert res.best_gamma == float(res.gammas[int(res.rms.argmin())])
    f1, mae = _scores(w, res.weights.double().numpy())
    assert f1 >= 0.9 and mae <= 0.05, (f1, mae, res.dominant(6))


def test_the_result_lies_on_the_targets_own_mesh(ict_rig, case):
    target, w, sketch, res = case
    assert isinstance(res.mesh, trimesh.Trimesh)
    assert np.array_equal(res.mesh.faces, target.faces)
    assert res.mesh.vertices.shape == target.neutral.shape
    # e_rms against the sketch: close to what the noise alone leaves (in mm here)
    clean = target.to_target(target.identity + np.einsum("n,nvd->vd", w,
                                                         ict_rig.deltas.double().numpy()))
    noise = np.sqrt(((clean - sketch) ** 2).sum(1).mean())
    moved = np.sqrt(((target.neutral - sketch) ** 2).sum(1).mean())
    assert res.mesh_rms < 1.3 * noise and res.mesh_rms < 0.5 * moved
    err = np.sqrt(((np.asarray(res.mesh.vertices) - sketch) ** 2).sum(1).mean())
    assert err == pytest.approx(res.mesh_rms)
    # the rms per gamma is in the target's units (mm) too
    assert float(res.rms.min()) < 2 * noise


def test_one_space_many_sketches_and_a_fixed_gamma(ict_rig, case):
    target, _, _, res = case
    space = res.space
    assert isinstance(space, IntermediateSpace)
    assert set(space.seconds) == {"register", "transfer", "map"}
    # the neutral maps to the neutral
    rest = space.fit(target.neutral, gamma=0.0)
    assert rest.gammas.shape == (1,) and float(rest.weights.max()) < 0.05
    w2 = random_weights(ict_rig.num_shapes, seed=8)
    sketch2 = target.sketch(ict_rig.deltas, w2, seed=8)
    f1, mae = _scores(w2, space.fit(sketch2, gamma=0.0).weights.double().numpy())
    assert f1 >= 0.9 and mae <= 0.05
    # a larger gamma brings in correlated helpers with small weights (the paper's grouping);
    # the dominant shapes stay
    res2 = space.fit(sketch2, gamma=10.0)
    assert res2.best_gamma == 10.0 and res2.gammas.tolist() == [10.0]
    top = {n for n, _ in res2.dominant(int((w2 > 0).sum()))}
    assert {ict_rig.names[i] for i in np.flatnonzero(w2 > 0.4)} <= top
    assert np.abs(res2.weights.double().numpy() - w2).mean() <= 0.05


@pytest.mark.slow
def test_same_topology_skips_registration(ict, ict_rig):
    # the rig's own mesh as a new identity in mm, rotated: no landmarks needed
    target = _target(ict, 2, subdivisions=0, num_vertices=10**6)  # decimates nothing
    assert len(target.neutral) == ict_rig.num_vertices
    assert np.array_equal(target.faces, ict["faces"])
    w = random_weights(ict_rig.num_shapes, seed=2)
    sketch = target.sketch(ict_rig.deltas, w, seed=2)
    res = optimize_sketch(ict_rig, (target.neutral, target.faces), sketch, gammas=range(0, 31))
    assert res.space.registration is None
    f1, mae = _scores(w, res.weights.double().numpy())
    assert f1 >= 0.9 and mae <= 0.05


@pytest.mark.slow
def test_remesh_is_linear_and_manifold(ict):
    f, S = remesh(ict["neutral"], ict["faces"], num_vertices=4000, seed=3)
    assert S.shape == (4000, len(ict["neutral"]))
    check_mesh(S @ ict["neutral"].astype(float), f, name="remeshed")
    m = trimesh.Trimesh(S @ ict["neutral"].astype(float), f, process=False)
    assert m.is_winding_consistent
    assert m.euler_number == trimesh.Trimesh(ict["neutral"], ict["faces"]).euler_number


def test_bad_input(ict, ict_rig, case):
    target, _, sketch, _ = case
    mesh = (target.neutral, target.faces)
    with pytest.raises(ValueError, match="landmarks are needed"):
        optimize_sketch(ict_rig, mesh, sketch)
    with pytest.raises(ValueError, match="match one for one"):
        optimize_sketch(ict_rig, mesh, sketch, landmarks=target.landmarks[:30])
    with pytest.raises(ValueError, match="empty"):
        optimize_sketch(ict_rig, (np.zeros((0, 3)), np.zeros((0, 3), int)), sketch,
                        landmarks=target.landmarks)
    with pytest.raises(FileNotFoundError):
        optimize_sketch(ict_rig, "/nonexistent/neutral.obj", sketch, landmarks=target.landmarks)
    with pytest.raises(ValueError, match="topology"):
        target_space = case[3].space
        target_space.fit(sketch[:100])
    nan = sketch.copy()
    nan[0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        case[3].space.fit(nan)
    with pytest.raises(ValueError, match="landmark set"):
        no_lm = ict_rig.select_shapes(ict_rig.names[:3])
        no_lm._landmark_names = []
        IntermediateSpace(no_lm, mesh, landmarks=target.landmarks)
    assert torch.isfinite(case[3].weights).all()


def test_results_share_the_family_and_serialise(case):
    import json

    res = case[3]
    d = res.to_dict()
    assert d["best_gamma"] == res.best_gamma and len(d["weights"]) == len(res.names)
    assert "mesh" not in d and "space" not in d
    json.dumps(d, allow_nan=False)
    reg = res.space.registration.to_dict()
    assert len(reg["vertices"]) == len(res.space.registration.vertices)
    assert reg["iterations"] == len(reg["history"])
    json.dumps(reg, allow_nan=False)
    bmap = res.space.map.to_dict()
    assert set(bmap) >= {"face_ids", "barycentric", "offsets"} and "corners" not in bmap


@pytest.fixture(scope="module")
def same_topology_space(ict, ict_rig):
    target = _target(ict, 2, subdivisions=0, num_vertices=10**6)
    return target, IntermediateSpace(ict_rig, (target.neutral, target.faces))


@pytest.mark.slow
def test_a_clean_single_shape_sketch_never_comes_back_zero(ict_rig, same_topology_space):
    # the trim leaves out residual outliers, never the motion: an eye blink moves few
    # vertices, and all of them must stay in the fit
    target, space = same_topology_space
    wrong = []
    for i in range(ict_rig.num_shapes):
        w = np.zeros(ict_rig.num_shapes)
        w[i] = 1.0
        sketch = target.sketch(ict_rig.deltas, w, noise=0.0, twist=0.0, twist_fraction=0.0)
        res = space.fit(sketch, gamma=0.0)
        if float(res.weights[i]) < 0.5 or int(res.weights.argmax()) != i:
            wrong.append((ict_rig.names[i], res.dominant(2)))
    assert not wrong


def test_trim_leaves_out_spikes_not_motion(ict_rig, same_topology_space):
    from torchface.retarget.outliers import trim_outliers

    target, space = same_topology_space
    rig = space.target_rig
    w = torch.zeros(rig.num_shapes, dtype=rig.dtype)
    w[rig.index("eyeBlink_L")] = 1.0
    sketch = rig(w).clone()
    moving = (rig.deltas[rig.index("eyeBlink_L")].norm(dim=-1) > 1e-3).nonzero().flatten()
    spikes = torch.randperm(rig.num_vertices, generator=torch.Generator().manual_seed(0))[:50]
    sketch[spikes] += 0.5
    kept = trim_outliers(rig, sketch, 0.1)
    assert kept is not None and len(kept) == rig.num_vertices - 50
    assert not np.isin(spikes.numpy(), kept.numpy()).any()
    moving = np.setdiff1d(moving.numpy(), spikes.numpy())
    assert len(moving) > 2000 and np.isin(moving, kept.numpy()).all()
    assert trim_outliers(rig, rig(w), 0.0) is None
    with pytest.raises(ValueError, match="trim must be in"):
        trim_outliers(rig, sketch, 1.0)


def test_fit_on_the_targets_own_vertices(ict_rig, case):
    target, w, sketch, res = case
    own = res.space.target_mesh_rig()
    assert own.num_vertices == len(target.neutral) and torch.equal(own.faces,
                                                                  torch.as_tensor(target.faces))
    assert own.names == ict_rig.names
    f1_t, mae_t = _scores(w, res.space.fit(sketch, fit_on="target").weights.double().numpy())
    f1_p, mae_p = _scores(w, res.space.fit(sketch, fit_on="template").weights.double().numpy())
    assert f1_t >= 0.9 and mae_t <= 0.05 and f1_p >= 0.9
    with pytest.raises(ValueError, match="fit_on must be"):
        res.space.fit(sketch, fit_on="both")


@pytest.mark.slow
def test_coarse_target_of_another_topology(ict, ict_rig):
    # ~1,200 vertices (a decimated new identity, mm, moved): fit on the target's own vertices
    target = _target(ict, 100, subdivisions=0, num_vertices=1200)
    assert len(target.neutral) <= 1300
    space = IntermediateSpace(ict_rig, target.trimesh(), landmarks=target.landmarks)
    D = ict_rig.deltas.double().numpy()
    scores = []
    for s in range(10):
        w = random_weights(ict_rig.num_shapes, seed=s)
        res = space.fit(target.sketch(D, w, seed=s), gammas=range(0, 101, 10))
        assert res.fit_on == "target" and res.lam > 0
        scores.append(_scores(w, res.weights.double().numpy()))
    f1, mae = np.mean(scores, axis=0)
    assert f1 >= 0.8 and mae <= 0.03, (f1, mae)
