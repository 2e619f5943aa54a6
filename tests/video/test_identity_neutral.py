"""The person's neutral within the rig's identity modes (``neutral_model="identity"``), on the
real ICT rig: modes carried by the loader, the projection, and a clip that never rests."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tests.video.test_sequence import truth_curves  # noqa: E402
from torchface.core.rig import BlendshapeRig
from torchface.synthetic import synthesize_landmarks
from torchface.video.fitting.solver import SequenceSolver
from torchface.video.tracking.tracker import track

#: held throughout the no-rest clip (the clip has no neutral face)
HELD = {"mouthSmile_L": 0.5, "mouthSmile_R": 0.5, "browInnerUp_L": 0.4, "browInnerUp_R": 0.4}
T = 120


@pytest.fixture(scope="module")
def coefficients(ict_rig):
    return np.random.default_rng(1).standard_normal(ict_rig.identity_modes.shape[0])


@pytest.fixture(scope="module")
def person(ict_rig, coefficients):
    modes = ict_rig.identity_modes.double().numpy()
    return ict_rig.neutral.double().numpy() + np.einsum("k,kvc->vc", coefficients, modes)


def _mae(rig, res, W):
    act = [i for i in range(rig.num_shapes) if W[:, i].max() > 0]
    return float(np.abs(res.weights.double().numpy() - W)[:, act].mean())


def test_loader_carries_identity_modes(ict_rig, ict_face_path, tmp_path):
    from torchface.io.rigs import load_rig, save_rig

    raw = np.load(ict_face_path)["identity_modes"]
    assert ict_rig.identity_modes is not None
    assert tuple(ict_rig.identity_modes.shape) == raw.shape
    np.testing.assert_allclose(ict_rig.identity_modes.numpy(), raw, atol=1e-6)
    # they follow the rig: subset, dtype, a saved copy
    ids = ict_rig.landmarks["ibug68"]
    sub = ict_rig.subset(ids)
    np.testing.assert_allclose(sub.identity_modes.numpy(), raw[:, ids.numpy()], atol=1e-6)
    assert ict_rig.as_dtype(torch.float64).identity_modes.dtype == torch.float64
    back = load_rig(save_rig(ict_rig.select_shapes(ict_rig.names[:3]), tmp_path / "r.npz"))
    np.testing.assert_allclose(back.identity_modes.numpy(), raw, atol=1e-6)
    # a rig without modes
    bare = BlendshapeRig(torch.zeros(4, 3), torch.ones(2, 4, 3))
    assert bare.identity_modes is None and "identity_modes" not in bare.state_dict()
    assert load_rig(save_rig(bare, tmp_path / "bare.npz")).identity_modes is None
    with pytest.raises(ValueError, match="identity_modes"):
        BlendshapeRig(torch.zeros(4, 3), torch.ones(2, 4, 3), identity_modes=torch.ones(2, 3, 3))


def test_identity_needs_modes(ict_rig):
    bare = BlendshapeRig(ict_rig.neutral, ict_rig.deltas, ict_rig.faces, ict_rig.names,
                         ict_rig.landmarks, ict_rig.units)
    with pytest.raises(ValueError, match="identity modes"):
        SequenceSolver(bare, "ibug68", (1280, 720), neutral_model="identity")
    with pytest.raises(ValueError, match="neutral model"):
        SequenceSolver(ict_rig, "ibug68", (1280, 720), neutral_model="pca")


def test_identity_neutral_projection(ict_rig, person, coefficients):
    """A neutral in the modes' span is kept (its coefficients found), a held expression on
    top of it is mostly left out, a rigid move of it is kept."""
    sol = SequenceSolver(ict_rig, "ibug68", (1280, 720), neutral_model="identity")
    ids = sol.vertex_ids.numpy()
    P = torch.as_tensor(person[ids], dtype=ict_rig.dtype)
    rig_n = ict_rig.neutral[ids]
    got = sol.identity_neutral(P)
    err = float((got - P).norm(dim=-1).mean())
    assert err < 0.2 * float((rig_n - P).norm(dim=-1).mean()), err
    c = sol.identity_coefficients.double().numpy()
    assert np.corrcoef(c, coefficients)[0, 1] > 0.8
    # a smile held on top of the person: most of it is not identity (read back as weights;
    # raised inner brows are not told apart: brow height is in the modes' span)
    smile = {"mouthSmile_L": 0.5, "mouthSmile_R": 0.5}
    expr = sum(v * ict_rig.deltas[ict_rig.index(n)][ids] for n, v in smile.items())
    leak = (sol.identity_neutral(P + expr) - P).double()
    D = ict_rig.deltas[:, ids].double().reshape(ict_rig.num_shapes, -1).T
    w = torch.linalg.lstsq(D, leak.reshape(-1, 1)).solution.flatten()
    for n, v in smile.items():
        assert float(w[ict_rig.index(n)]) < 0.5 * v, (n, float(w[ict_rig.index(n)]))
    # translation and a small rotation of the estimate are followed, not fought
    R = torch.as_tensor(np.array([[1, -0.02, 0], [0.02, 1, 0], [0, 0, 1]]), dtype=P.dtype)
    moved = P @ R.T + torch.tensor([0.3, -0.2, 0.5], dtype=P.dtype)
    assert float((sol.identity_neutral(moved) - moved).norm(dim=-1).mean()) < 2 * err + 0.02


@pytest.mark.slow
def test_no_rest_clip_identity_neutral_beats_free(ict_rig, person):
    """A clip holding a smile and raised brows throughout: the free neutral takes the held
    expression for the person's face; within the identity modes much less of it."""
    W, pose = truth_curves(ict_rig, T=T, held=HELD)
    lt = synthesize_landmarks(ict_rig, W, pose, noise_px=1.5, neutral=person, seed=2)
    free = track(lt, ict_rig)
    ident = track(lt, ict_rig, neutral_model="identity")
    mae_free, mae_id = _mae(ict_rig, free, W), _mae(ict_rig, ident, W)
    assert mae_id < 0.8 * mae_free, (mae_id, mae_free)
    held = [ict_rig.index(n) for n in HELD]
    w_id, w_free = ident.weights.double().numpy(), free.weights.double().numpy()
    assert w_id[:, held].mean() > w_free[:, held].mean() + 0.1
    # and with a rest in the clip it costs (almost) nothing
    W0, _ = truth_curves(ict_rig, T=T)
    lt0 = synthesize_landmarks(ict_rig, W0, pose, noise_px=1.5, neutral=person, seed=2)
    m_free = _mae(ict_rig, track(lt0, ict_rig), W0)
    m_id = _mae(ict_rig, track(lt0, ict_rig, neutral_model="identity"), W0)
    assert m_id < m_free + 0.01, (m_id, m_free)


def test_cli_accepts_neutral_model():
    import argparse

    from torchface.cli import track as cli

    p = argparse.ArgumentParser()
    cli.add_arguments(p)
    assert p.parse_args(["x.npz", "--out", "o"]).neutral_model == "free"
    assert p.parse_args(["x.npz", "--out", "o", "--neutral-model", "identity"]).neutral_model \
        == "identity"
    with pytest.raises(SystemExit):
        p.parse_args(["x.npz", "--out", "o", "--neutral-model", "pca"])
