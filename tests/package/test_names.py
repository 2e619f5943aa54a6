"""ARKit <-> FACS shape names: parsing, the linear map, weights across real rigs."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from torchface.names import (
    ARKIT_SHAPES,
    FACS_UNITS,
    arkit_name,
    concept,
    convert_weights,
    facs_name,
    name_map,
    parse_name,
)


def test_spellings_parse_to_one_concept():
    for n in ("eyeBlink_L", "eyeBlinkLeft", "EyeBlinkLeft", "eyeBlink.L", "AU45L", "au45_left"):
        assert concept(n) == ("AU45", "L"), n
    assert concept("jawLeft") == ("AU30", "L") and concept("jawOpen") == ("AU26", None)
    # eye turns: which unit depends on which eye
    assert concept("eyeLookOut_L") == concept("AU61L") and concept("eyeLookIn_R") == ("AU61", "R")
    assert concept("mouthClose") is None and parse_name("tail_wag") is None
    assert arkit_name("mouthSmile_R") == "mouthSmileRight" and arkit_name("AU12") is None
    assert facs_name("browInnerUp") == "AU1"
    assert len(ARKIT_SHAPES) == 52 and len(set(ARKIT_SHAPES)) == 52
    assert all(parse_name(n)[0] == "arkit" for n in ARKIT_SHAPES)
    assert "AU45L" in FACS_UNITS and "AU26" in FACS_UNITS


def test_every_ict_shape_has_an_arkit_curve(ict_rig):
    M = name_map(ict_rig.names, "arkit")
    assert M.shape == (52, ict_rig.num_shapes)
    # every ICT shape drives an ARKit curve, each ARKit curve but tongueOut is driven
    assert (M.sum(0) > 0).all()
    missing = [ARKIT_SHAPES[i] for i in range(52) if M[i].sum() == 0]
    assert missing == ["tongueOut"]
    rows = M.sum(1)
    assert torch.allclose(rows[rows > 0], torch.ones_like(rows[rows > 0]))
    # ICT's split browInnerUp_L/_R are averaged into ARKit's single curve
    i = ARKIT_SHAPES.index("browInnerUp")
    w = torch.zeros(ict_rig.num_shapes)
    w[ict_rig.index("browInnerUp_L")], w[ict_rig.index("browInnerUp_R")] = 1.0, 0.5
    assert float((M @ w)[i]) == pytest.approx(0.75)


def test_ict_weights_drive_the_builtin_facs_rig(ict_rig):
    from torchface.builtin import AU_NAMES

    w = torch.zeros(2, ict_rig.num_shapes, dtype=torch.float64)
    w[0, ict_rig.index("mouthSmile_L")] = 0.8
    w[0, ict_rig.index("jawOpen")] = 0.4
    w[1, ict_rig.index("eyeBlink_R")] = 1.0
    w[1, ict_rig.index("mouthPucker")] = 0.3
    out, names = convert_weights(w, ict_rig.names, AU_NAMES)
    assert names == list(AU_NAMES) and out.shape == (2, len(AU_NAMES))
    assert out.dtype == torch.float64
    got = [{n: round(float(x), 6) for n, x in zip(names, row, strict=True) if x} for row in out]
    assert got == [{"AU12L": 0.8, "AU26": 0.4}, {"AU18": 0.3, "AU45R": 1.0}]
    # and back: FACS weights drive the ICT names (AU24 unsided -> both mouthPress sides)
    back, bn = convert_weights(torch.tensor([1.0, 0.5]), ["AU24", "AU45L"], ict_rig.names)
    d = {n: float(x) for n, x in zip(bn, back, strict=True) if x}
    assert d == {"mouthPress_L": 1.0, "mouthPress_R": 1.0, "eyeBlink_L": 0.5}


def test_round_trip_arkit_facs_arkit_is_exact_where_mapped():
    g = torch.Generator().manual_seed(0)
    w = torch.rand(5, 52, generator=g)
    facs, fn = convert_weights(w, ARKIT_SHAPES, "facs")
    back, _ = convert_weights(facs, fn, "arkit")
    M = name_map(ARKIT_SHAPES, "facs")
    one_to_one = [i for i in range(52) if (M[:, i] == 1).any()]
    assert len(one_to_one) >= 44
    torch.testing.assert_close(back[:, one_to_one], w[:, one_to_one])


def test_bad_input():
    with pytest.raises(ValueError, match="N = 2"):
        convert_weights(torch.zeros(3), ["jawOpen", "AU1"])
    with pytest.raises(ValueError, match="none of the shape names"):
        convert_weights(torch.zeros(2), ["shape0", "shape1"])
    with pytest.raises(ValueError, match="'arkit', 'facs'"):
        convert_weights(torch.zeros(1), ["jawOpen"], "blender")


def test_cli_fit_reports_facs_names(ict_rig, tmp_path, capsys):
    import json

    from torchface.cli import main
    from torchface.io.obj import write_obj
    from torchface.io.rigs import save_rig

    sub = ict_rig.select_shapes(["jawOpen", "mouthSmile_L", "eyeBlink_R"])
    p = save_rig(sub, tmp_path / "r.npz")
    w = torch.tensor([0.6, 0.8, 0.0])
    write_obj(tmp_path / "s.obj", sub(w), sub.faces, precision=8)
    assert main(["fit", "--rig", str(p), "--sketch", str(tmp_path / "s.obj"), "--gamma", "0",
                 "--names", "facs", "--out", str(tmp_path / "o")]) == 0
    out = capsys.readouterr().out
    assert "AU12L" in out and "AU26" in out
    res = json.loads((tmp_path / "o" / "result.json").read_text())
    assert res["weights_facs"]["AU12L"] == pytest.approx(0.8, abs=0.02)
    assert res["weights_facs"]["AU45R"] == pytest.approx(0.0, abs=0.02)
    assert res["names"] == sub.names  # the rig's own weights stay


def test_cli_track_writes_facs_weights(ict_rig, ict_face_path, tmp_path, capsys):

    from tests.video.test_sequence import truth_curves
    from torchface.cli import main
    from torchface.export.csv import read_weights_csv
    from torchface.synthetic import synthesize_landmarks
    from torchface.video import write_landmarks

    W, pose = truth_curves(ict_rig, T=20)
    lm = write_landmarks(tmp_path / "face.npz", synthesize_landmarks(ict_rig, W, pose, seed=1))
    assert main(["track", str(lm), "--rig", str(ict_face_path), "--out", str(tmp_path / "o"),
                 "--no-preview", "--names", "facs"]) == 0
    capsys.readouterr()
    ours = read_weights_csv(tmp_path / "o" / "weights.csv")
    facs = read_weights_csv(tmp_path / "o" / "weights_facs.csv")
    assert facs["names"] == list(FACS_UNITS)
    j = ict_rig.index("jawOpen")
    np.testing.assert_allclose(facs["weights"][:, facs["names"].index("AU26")],
                               ours["weights"][:, j], atol=1e-5)
