"""The built-in rig: deterministic, anatomically sane, and its AUs recoverable (known-AU F1)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from torchface.builtin import AU_NAMES, BUILTIN_PATH, builtin_regions, facs_name, load_builtin_rig
from torchface.builtin.generate import EYE_X, MOUTH_Y, generate


@pytest.fixture(scope="module")
def rig():
    return load_builtin_rig(dtype=torch.float64)


def test_generation_is_deterministic_and_matches_shipped_file():
    a, b = generate(), generate()
    for k in a:
        assert np.array_equal(a[k], b[k]), k
    assert BUILTIN_PATH.exists(), "run python -m torchface.builtin.generate"
    with np.load(BUILTIN_PATH) as shipped:
        for k in ("neutral", "faces"):
            np.testing.assert_allclose(shipped[k], a[k], atol=1e-6, err_msg=k)
        # a landmark on the mirror plane (the lip's middle) is the nearest of two vertices
        # mirrored in x, an exact tie that another scipy build may break the other way
        n = shipped["neutral"]
        i = np.flatnonzero(shipped["landmarks_ibug68"] != a["landmarks_ibug68"])
        p, q = n[shipped["landmarks_ibug68"][i]], n[a["landmarks_ibug68"][i]]
        np.testing.assert_allclose(p * [-1, 1, 1], q, atol=1e-6)
        # vertices on that plane also sit at float64 near-ties of the muscles' sign tests
        # (2 of 597,744 deltas here differ, by 2.3e-4 cm): all but 1 in 10,000 agree to
        # float32 storage (1e-6 cm), every one to 1e-3 cm (4e-4 of the largest motion)
        diff = np.abs(shipped["deltas"] - a["deltas"])
        assert (diff > 1e-6).mean() < 1e-4
        assert diff.max() <= 1e-3


def test_contents(rig):
    from torchface.io.rigs import load_rig

    assert 3000 <= rig.num_vertices <= 8000
    assert rig.num_shapes >= 30 and rig.names == AU_NAMES
    assert rig.units == "cm"
    for code in ["AU1", "AU2", "AU4", "AU5", "AU6", "AU7", "AU9", "AU10", "AU12", "AU14",
                 "AU15", "AU20", "AU45"]:
        assert code + "L" in rig.names and code + "R" in rig.names
    for code in ["AU17", "AU23", "AU24", "AU25", "AU26", "AU27"]:
        assert code in rig.names
    assert facs_name("AU12L") == "Lip Corner Puller (left)"
    lm = rig.landmarks["ibug68"]
    assert lm.shape == (68,) and len(set(lm.tolist())) == 68
    assert load_rig("builtin").num_vertices == rig.num_vertices
    # the faces make a mesh with holes for the eyes and the mouth: boundary loops exist
    f = rig.faces.numpy()
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), 1)
    _, counts = np.unique(e, axis=0, return_counts=True)
    assert (counts <= 2).all(), "non-manifold edges"


def _moved(rig, name, thr=0.05):
    d = rig.deltas[rig.index(name)].norm(dim=-1)
    return rig.neutral[d > thr]


def test_aus_move_the_right_regions(rig):
    for side, sign in (("L", 1), ("R", -1)):
        brow = _moved(rig, "AU1" + side)
        assert (brow[:, 1] > 0.6).all() and (sign * brow[:, 0] > -0.5).all()
        assert (rig.deltas[rig.index("AU1" + side)][:, 1] >= -1e-6).all(), "brows go up"
        corner = _moved(rig, "AU12" + side)
        assert corner[:, 1].mean() < -4 and sign * corner[:, 0].mean() > 1.5
        assert (_moved(rig, "AU45" + side)[:, 1].abs() < 2.0).all()
    jaw = rig.deltas[rig.index("AU26")]
    chin = rig.landmarks["ibug68"][8]
    assert jaw[chin, 1] < -0.5, "jaw drop moves the chin down"
    nose_tip = rig.landmarks["ibug68"][30]
    assert jaw[nose_tip].norm() < 1e-3, "the nose does not move with the jaw"


def test_lids_close_and_mouth_opens(rig):
    lm = rig.landmarks["ibug68"]
    for name, upper, lower in (("AU45L", [43, 44], [47, 46]), ("AU45R", [37, 38], [41, 40])):
        w = torch.zeros(rig.num_shapes, dtype=rig.dtype)
        gap0 = (rig.neutral[lm[upper], 1] - rig.neutral[lm[lower], 1]).mean()
        w[rig.index(name)] = 1.0
        s = rig(w)
        gap1 = (s[lm[upper], 1] - s[lm[lower], 1]).mean()
        assert gap0 > 0.4 and abs(gap1) < 0.12 * gap0, (name, gap0, gap1)
    w = torch.zeros(rig.num_shapes, dtype=rig.dtype)
    w[rig.index("AU26")] = 1.0
    s = rig(w)
    assert (s[lm[66], 1] - rig.neutral[lm[66], 1]) < -1.0  # inner lower lip down
    assert (s[lm[62], 1] - rig.neutral[lm[62], 1]).abs() < 0.05  # inner upper lip stays
    # the eyes sit where the layout says and the mouth line is at MOUTH_Y
    assert abs(float(rig.neutral[lm[[42, 45]], 0].mean()) - EYE_X) < 0.2
    assert abs(float(rig.neutral[lm[[62, 66]], 1].mean()) - MOUTH_Y) < 0.1
    assert set(builtin_regions()) == {"skin", "eyeballs", "mouth_cavity"}


def test_known_au_recovery_full_mesh(rig):
    """The core benchmark's protocol (``benchmarks/known_au.py``): 1-6 active shapes, weights
    in [0.2, 1], 0.05 cm noise on every vertex, 5 % of the vertices twisted by 0.3 cm."""
    from torchface.core.fit import fit_weights
    from torchface.synthetic import known_au_sketches

    W, sk = known_au_sketches(rig, 300, seed=0)
    est = fit_weights(rig, sk)
    pred, true = est > 0.05, W > 0.05
    tp = (pred & true).sum().item()
    f1 = 2 * tp / (pred.sum().item() + true.sum().item())
    assert f1 >= 0.95, f1
    assert (est - W).abs().mean() <= 0.03
