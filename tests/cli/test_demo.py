"""``torchface demo`` end to end (small renders, a short track): every file written."""

from __future__ import annotations

import json

import matplotlib.image as mpimg
import pytest

from torchface.cli import main


@pytest.mark.slow
def test_demo_writes_everything(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--size", "64", "--frames", "30"]) == 0
    printed = capsys.readouterr().out
    assert str(out.resolve() / "report.html") in printed
    pngs = sorted(out.glob("*.png"))
    assert len(pngs) == 3 * 2 + 3  # 6 expression figures, rms, track, neutral
    for p in pngs:
        img = mpimg.imread(p)
        assert img.shape[0] > 50 and img.std() > 0.02, p
    res = json.loads((out / "results.json").read_text())
    anger = res["extreme anger (full mesh)"]
    # the suggested gamma is the swept one of least e_rms, and the curve is the 101 gammas
    assert len(anger["gammas"]) == len(anger["rms"]) == 101
    assert anger["best_gamma"] == anger["gammas"][anger["best_index"]]
    assert anger["best_rms"] == min(anger["rms"]) == anger["rms"][anger["best_index"]]
    # past the AU peaks the fit saturates at the bound on the shapes the sketch pushed
    w = dict(zip(anger["names"], anger["weights"], strict=True))
    assert min(w[n] for n in anger["true_weights"]) > 0.5, w
    html = (out / "report.html").read_text()
    assert html.count('type="range"') == 6 and "https://" not in html


def test_info(capsys):
    assert main(["info"]) == 0
    text = capsys.readouterr().out
    assert "AU12L" in text and "Lip Corner Puller" in text and "ibug68 (68 points)" in text
