"""lam="auto": lambda of eq (9) chosen from the sketch's noise."""

from __future__ import annotations

import pytest
import torch

from tests._sketches import known_au_sketches
from torchface.core.fit import default_lambda, fit_weights, sweep_gamma
from torchface.core.lam import auto_lambda, estimate_noise


def _f1(W, E):
    a, b = W > 0.05, E > 0.05
    return 2 * float((a & b).sum()) / float(a.sum() + b.sum())


def test_noise_estimate_follows_the_noise(ict_rig):
    for noise in (0.02, 0.05, 0.2):
        _, S = known_au_sketches(ict_rig, 4, seed=2, noise=noise)
        est = estimate_noise(ict_rig, S)
        assert est.shape == (4,)
        assert torch.allclose(est, torch.full_like(est, noise), rtol=0.2), (noise, est)


def test_auto_is_the_default_at_the_benchmark_noise_and_larger_past_it(ict_rig):
    _, S = known_au_sketches(ict_rig, 1, seed=3, noise=0.05)
    assert auto_lambda(ict_rig, S[0]) == pytest.approx(default_lambda(ict_rig.num_vertices),
                                                       rel=0.15)
    _, S = known_au_sketches(ict_rig, 1, seed=3, noise=0.19)
    assert auto_lambda(ict_rig, S[0]) > 3 * default_lambda(ict_rig.num_vertices)


def test_auto_recovers_shapes_better_at_half_a_percent_noise(ict_rig):
    # 0.19 cm is 0.5 % of the ICT face's size (the benchmark's noise is 0.13 %)
    W, S = known_au_sketches(ict_rig, 30, seed=1, noise=0.19)
    auto = torch.stack([fit_weights(ict_rig, s, lam="auto") for s in S])
    default = fit_weights(ict_rig, S)
    assert _f1(W, auto) >= _f1(W, default) + 0.03
    assert _f1(W, auto) >= 0.95
    # the sweep reports the lambda it used
    sw = sweep_gamma(ict_rig, S[0], [0.0, 5.0], lam="auto")
    assert sw.lam == pytest.approx(auto_lambda(ict_rig, S[0]))
    with pytest.raises(ValueError, match="'auto'"):
        fit_weights(ict_rig, S[0], lam="big")


def test_cli_fit_lam_auto(ict_rig, tmp_path, capsys):
    import json

    from torchface.cli import main
    from torchface.io.obj import write_obj
    from torchface.io.rigs import save_rig

    p = save_rig(ict_rig, tmp_path / "r.npz")
    _, S = known_au_sketches(ict_rig, 1, seed=4, noise=0.19)
    write_obj(tmp_path / "s.obj", S[0], ict_rig.faces)
    assert main(["fit", "--rig", str(p), "--sketch", str(tmp_path / "s.obj"), "--lam", "auto",
                 "--gamma", "0", "--out", str(tmp_path / "o")]) == 0
    res = json.loads((tmp_path / "o" / "result.json").read_text())
    assert res["lam"] > 3 * default_lambda(ict_rig.num_vertices)
    assert "lambda 0.00" in capsys.readouterr().out
