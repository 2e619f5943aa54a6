"""Algorithm 1 end to end on the ICT rig (gamma sweep, full-mesh rebuild, e_rms, best gamma)."""

from __future__ import annotations

import pytest
import torch

from tests._sketches import known_au_sketches
from torchface.core.algorithm import ExpressionResult, laplacian_deformer, optimize_expression
from torchface.core.fit import default_lambda, fit_weights, sweep_gamma
from torchface.core.laplacian import LaplacianDeformer
from torchface.core.regression import rms_error


@pytest.fixture(scope="module")
def sketches(ict_rig):
    """Three sketches made like the known-AU benchmark (tests/_sketches.py): 1-6 random shapes,
    weights in [0.2, 1], 0.05 cm noise, 5 % of the vertices twisted by 0.3 cm."""
    W, S = known_au_sketches(ict_rig, 3, seed=0)
    return [(S[i], W[i]) for i in range(3)]


@pytest.mark.slow
def test_landmarks_both_rebuilds_give_sensible_full_mesh_rms(ict_rig, sketches):
    lm = ict_rig.landmarks["ibug68"]
    assert lm.numel() == 68
    ratios = []
    for sketch, w_true in sketches:
        noise = float(rms_error(ict_rig(w_true), sketch))  # what a perfect fit leaves
        neutral = float(rms_error(ict_rig.neutral, sketch))  # what doing nothing leaves
        by_rig = optimize_expression(ict_rig, sketch, vertex_ids=lm, rebuild="blendshape")
        by_lap = optimize_expression(ict_rig, sketch, vertex_ids="ibug68", rebuild="laplacian")
        for res in (by_rig, by_lap):
            assert isinstance(res, ExpressionResult)
            G, N, V = 101, ict_rig.num_shapes, ict_rig.num_vertices
            assert res.gammas.shape == (G,) and res.weights.shape == (G, N)
            assert res.rms.shape == (G,) and res.fit_rms.shape == (G,)
            assert res.meshes.shape == (G, V, 3)
            assert res.best_index == int(res.weights_rms.argmin())  # suggest='weights'
            assert res.best_gamma == float(res.gammas[res.best_index])
            assert torch.equal(res.best_weights, res.weights[res.best_index])
            assert torch.equal(res.best_mesh, res.meshes[res.best_index])
            # e_rms is measured on the full sketch, against the mesh that was rebuilt
            assert torch.allclose(res.rms, rms_error(res.meshes, sketch), atol=1e-6)
            assert ((res.weights >= 0) & (res.weights <= 1)).all()
            # on the fitted vertices the error only grows with gamma (docs/method.md)
            assert res.fit_rms[0] <= res.fit_rms[-1] + 1e-6
            assert res.names == ict_rig.names and res.units == "cm"
        assert by_rig.rebuild == "blendshape" and by_rig.anchor_residual is None
        assert torch.equal(by_rig.weights_rms, by_rig.rms)  # no rebuild: the same curve
        assert torch.allclose(by_lap.weights_rms, rms_error(ict_rig(by_lap.weights), sketch),
                              atol=1e-6)
        assert by_lap.rebuild == "laplacian" and by_lap.anchor_residual.shape == (101,)
        # 68 landmarks explain the whole face about as well as the truth does ...
        assert float(by_rig.rms[by_rig.best_index]) < 1.15 * noise
        # ... while the paper's Laplacian rebuild from those landmarks is rougher, but much
        # better than the neutral and with anchors met to a fraction of a millimetre
        lap = float(by_lap.rms[by_lap.best_index])
        assert noise < lap < neutral
        assert float(by_lap.anchor_residual[by_lap.best_index]) < 0.05
        ratios.append(lap / neutral)
    assert sum(ratios) / len(ratios) < 0.8  # about 0.55-0.65 over seeds 0-3


@pytest.mark.slow
def test_suggested_gamma_on_landmarks_keeps_the_expression(ict_rig):
    """On 68 landmarks with the Laplacian rebuild, the suggested gamma's face is the sketch's
    expression, not a nearly neutral one (issue 13): the suggestion is made on the weights'
    own face; the paper's rule on the rebuilt mesh (``suggest="rebuilt"``) shrinks it."""
    expressions = {  # clearly expressive ICT sketches (weights in the rig's own names)
        "surprise": {"browInnerUp_L": 0.8, "browInnerUp_R": 0.8, "browOuterUp_L": 0.7,
                     "browOuterUp_R": 0.7, "eyeWide_L": 0.6, "eyeWide_R": 0.6, "jawOpen": 0.6},
        "scream": {"jawOpen": 0.9, "mouthStretch_L": 0.6, "mouthStretch_R": 0.6,
                   "browInnerUp_L": 0.7, "browInnerUp_R": 0.7},
        "brows up": {"browInnerUp_L": 0.9, "browInnerUp_R": 0.9, "browOuterUp_L": 0.9,
                     "browOuterUp_R": 0.9},
    }
    W, S = known_au_sketches(ict_rig, 12, seed=0)
    sketches = [(S[i], W[i]) for i in range(12)]
    for aus in expressions.values():
        w = torch.zeros(ict_rig.num_shapes)
        for name, v in aus.items():
            w[ict_rig.index(name)] = v
        sketches.append((ict_rig(w), w))
    mae = {"weights": [], "rebuilt": []}
    kept = {"weights": [], "rebuilt": []}
    for sketch, w_true in sketches:
        for rule in mae:
            res = optimize_expression(ict_rig, sketch, vertex_ids="ibug68", rebuild="laplacian",
                                      suggest=rule)
            assert res.suggest == rule
            curve = res.weights_rms if rule == "weights" else res.rms
            assert res.best_index == int(curve.argmin())
            mae[rule].append(float((res.best_weights - w_true).abs().mean()))
            kept[rule].append(float(res.best_weights.sum() / w_true.sum()))
    # the clearly expressive sketches: the paper's rule keeps 19-38 % of the weight sum, the
    # weights' face 73-92 %
    assert max(kept["rebuilt"][-3:]) < 0.45 and min(kept["weights"][-3:]) > 0.7
    # over the known-AU sketches too the weights' face is the better suggestion
    assert sum(mae["weights"]) < 0.7 * sum(mae["rebuilt"])
    assert sum(kept["weights"]) > sum(kept["rebuilt"]) + 0.1 * len(sketches)
    with pytest.raises(ValueError, match="suggest"):
        optimize_expression(ict_rig, sketches[0][0], vertex_ids="ibug68", suggest="least")


def test_sweep_and_rebuild_are_what_they_say(ict_rig, sketches):
    sketch, _ = sketches[1]
    lm = ict_rig.landmarks["ibug68"]
    gammas = [0.0, 5.0, 30.0]
    res = optimize_expression(ict_rig, sketch, vertex_ids=lm, rebuild="laplacian", gammas=gammas,
                              lam=0.02)
    sweep = sweep_gamma(ict_rig, sketch[lm], gammas, lam=0.02, vertex_ids=lm)
    assert torch.allclose(res.weights, sweep.weights)
    assert torch.allclose(res.fit_rms, sweep.rms)
    w5 = fit_weights(ict_rig, sketch, gamma=5.0, lam=0.02, vertex_ids=lm)
    assert (res.weights[1] - w5).abs().max() < 1e-4
    # the Laplacian rebuild: anchors = feature points S0 + D W on the landmarks
    deformer = LaplacianDeformer(ict_rig.neutral, ict_rig.faces, lm, alpha=0.5)
    features = ict_rig(res.weights[2])[lm]
    assert (res.meshes[2] - deformer(features)).abs().max() < 1e-5
    # one factorisation for the rig + subset, reused by later calls
    cached = laplacian_deformer(ict_rig, lm)
    assert laplacian_deformer(ict_rig, lm.clone()) is cached
    assert laplacian_deformer(ict_rig, lm, alpha=1.0) is not cached


def test_full_mesh_path(ict_rig64):
    rig = ict_rig64
    w = torch.zeros(rig.num_shapes, dtype=torch.float64)
    w[rig.index("jawOpen")] = 0.6
    w[rig.index("mouthSmile_L")] = 0.4
    w[rig.index("browInnerUp_R")] = 0.3
    sketch = rig(w)
    res = optimize_expression(rig, sketch, gammas=range(0, 101, 25), rebuild="laplacian",
                              lam=1e-3)
    assert res.vertex_ids is None and res.rebuild == "blendshape"  # nothing to rebuild
    assert torch.allclose(res.rms, res.fit_rms)
    assert res.weights.dtype == torch.float64 and res.meshes.dtype == torch.float64
    assert res.best_gamma == 0.0  # a clean sketch: the least penalty fits best
    assert (res.best_weights - w).abs().max() < 0.02  # the L1 term shrinks a little
    dominant = [name for name, _ in res.dominant(3)]
    assert dominant == ["jawOpen", "mouthSmile_L", "browInnerUp_R"]
    d = res.to_dict()
    assert d["best_gamma"] == 0.0 and len(d["weights"]) == rig.num_shapes
    assert d["gammas"] == [0.0, 25.0, 50.0, 75.0, 100.0] and d["units"] == "cm"


def test_vertex_mask_and_cotangent(ict_rig, sketches):
    sketch, _ = sketches[0]
    mask = torch.zeros(ict_rig.num_vertices, dtype=torch.bool)
    mask[ict_rig.landmarks["ibug68"]] = True
    res = optimize_expression(ict_rig, sketch, vertex_ids=mask, rebuild="laplacian",
                              gammas=[0, 10], kind="cotangent")
    assert res.vertex_ids.numel() == 68
    assert res.lam == pytest.approx(default_lambda(68))  # lam=None: chosen by the vertex count
    assert res.rms.shape == (2,) and torch.isfinite(res.meshes).all()


def test_errors(ict_rig, sketches):
    sketch, _ = sketches[0]
    with pytest.raises(ValueError, match="full mesh"):
        optimize_expression(ict_rig, sketch[:68], vertex_ids="ibug68")
    with pytest.raises(ValueError, match="rebuild"):
        optimize_expression(ict_rig, sketch, vertex_ids="ibug68", rebuild="rbf")
    with pytest.raises(ValueError, match="landmark set"):
        optimize_expression(ict_rig, sketch, vertex_ids="mediapipe478")
    with pytest.raises(ValueError, match="outside"):
        optimize_expression(ict_rig, sketch, vertex_ids=[0, 10**6])
    bad = sketch.clone()
    bad[5, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        optimize_expression(ict_rig, bad)
