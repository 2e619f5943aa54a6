"""``torchface fit`` on the ICT rig: the files it writes, its table, its errors."""

from __future__ import annotations

import importlib.util
import json

import numpy as np
import pytest
import torch

from torchface.cli import CommandError, main
from torchface.cli.fit import parse_gammas, read_index_file
from torchface.io.obj import read_obj, write_obj


@pytest.fixture(scope="module")
def sketch_obj(ict_rig, tmp_path_factory):
    """An OBJ sketch on the rig's topology: jawOpen 0.7 + mouthSmile_L 0.5, 0.05 cm noise."""
    w = torch.zeros(ict_rig.num_shapes)
    w[ict_rig.index("jawOpen")] = 0.7
    w[ict_rig.index("mouthSmile_L")] = 0.5
    g = torch.Generator().manual_seed(0)
    sketch = ict_rig(w) + 0.05 * torch.randn(ict_rig.num_vertices, 3, generator=g)
    path = tmp_path_factory.mktemp("sketch") / "sketch.obj"
    write_obj(path, sketch, ict_rig.faces)
    return path


def test_fit_landmarks_laplacian_writes_outputs(ict_face_path, sketch_obj, tmp_path, capsys):
    out = tmp_path / "fit"
    rc = main(["fit", "--rig", str(ict_face_path), "--sketch", str(sketch_obj),
               "--vertices", "landmarks", "--rebuild", "laplacian", "--gammas", "0:100:10",
               "--out", str(out)])
    assert rc == 0
    result = json.loads((out / "result.json").read_text())
    assert result["gammas"] == [float(x) for x in range(0, 101, 10)]
    assert len(result["rms"]) == 11 and result["best_gamma"] in result["gammas"]
    # the suggestion is the least e_rms of the weights' own face (not of the Laplacian rebuild)
    best = result["gammas"].index(result["best_gamma"])
    assert result["suggest"] == "weights" and len(result["weights_rms"]) == 11
    assert result["weights_rms"][best] == min(result["weights_rms"])
    assert len(result["names"]) == len(result["weights"]) == 53
    assert result["units"] == "cm" and result["rebuild"] == "laplacian"
    assert result["num_fitted_vertices"] == 68
    weights = dict(zip(result["names"], result["weights"], strict=True))
    assert max(weights, key=weights.get) == "jawOpen"
    v, f = read_obj(out / "optimized.obj")
    assert v.shape == (9409, 3) and f.shape == (18460, 3)
    assert (out / "gamma_curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    printed = capsys.readouterr().out
    assert "best gamma" in printed and "jawOpen" in printed


def test_fit_full_mesh_fixed_gamma(ict_face_path, sketch_obj, tmp_path, capsys):
    out = tmp_path / "fit"
    rc = main(["fit", "--rig", str(ict_face_path), "--sketch", str(sketch_obj), "--gamma", "5",
               "--lam", "0.001", "--out", str(out)])
    assert rc == 0
    result = json.loads((out / "result.json").read_text())
    assert result["gammas"] == [5.0] and result["best_gamma"] == 5.0
    assert result["num_fitted_vertices"] == 9409 and result["lam"] == 0.001  # the full face
    weights = dict(zip(result["names"], result["weights"], strict=True))
    assert abs(weights["jawOpen"] - 0.7) < 0.05 and abs(weights["mouthSmile_L"] - 0.5) < 0.05
    assert result["rms"][0] < 0.095  # the noise: 0.05 cm per coordinate, 0.087 cm in 3D
    lines = capsys.readouterr().out.splitlines()
    assert lines[2].split()[0] == "jawOpen"


def test_fit_vertices_from_index_file(ict_rig, ict_face_path, sketch_obj, tmp_path):
    ids = ict_rig.landmarks["ibug68"].tolist()
    idx_file = tmp_path / "ids.txt"
    idx_file.write_text("# the 68 landmarks\n" + "\n".join(map(str, ids)) + "\n")
    out = tmp_path / "fit"
    rc = main(["fit", "--rig", str(ict_face_path), "--sketch", str(sketch_obj),
               "--vertices", str(idx_file), "--gammas", "0:20:10", "--out", str(out)])
    assert rc == 0
    assert json.loads((out / "result.json").read_text())["num_fitted_vertices"] == 68


def test_fit_mismatched_sketch_is_a_clear_error(ict_rig, ict_face_path, sketch_obj, tmp_path,
                                                capsys):
    v, f = read_obj(sketch_obj)
    small = tmp_path / "small.obj"
    write_obj(small, v[:100], f[(f < 100).all(1)])
    rc = main(["fit", "--rig", str(ict_face_path), "--sketch", str(small), "--out",
               str(tmp_path / "o")])
    assert rc == 2
    err = capsys.readouterr().err
    assert "100 vertices but the rig has 9409" in err and "Traceback" not in err
    # the right vertex count in another order
    perm = np.random.default_rng(0).permutation(len(v))
    shuffled = tmp_path / "shuffled.obj"
    write_obj(shuffled, v[perm], np.argsort(perm)[f])
    rc = main(["fit", "--rig", str(ict_face_path), "--sketch", str(shuffled), "--out",
               str(tmp_path / "o")])
    assert rc == 2 and "vertex order" in capsys.readouterr().err
    rc = main(["fit", "--rig", str(ict_face_path), "--sketch", str(sketch_obj), "--vertices",
               "nosuchset", "--out", str(tmp_path / "o")])
    assert rc == 2 and "nosuchset" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


@pytest.mark.slow
def test_fit_neutral_path(ict_rig, ict_face_path, sketch_obj, tmp_path, capsys):
    """--neutral goes through optimize_sketch (or says it is missing).

    The target here has the rig's topology, so no --landmarks: registration is skipped (the
    registration engineer's tests cover it); the landmark file is checked against the target.
    """
    neutral = tmp_path / "neutral.obj"
    write_obj(neutral, ict_rig.neutral, ict_rig.faces)
    out = tmp_path / "fit"
    base = ["fit", "--rig", str(ict_face_path), "--sketch", str(sketch_obj), "--neutral",
            str(neutral), "--gammas", "0:20:10", "--out", str(out)]
    bad = tmp_path / "lm.json"
    bad.write_text(json.dumps({"landmarks": [0, 1, 10**6]}))
    if importlib.util.find_spec("torchface.retarget.intermediate") is None:
        assert main(base) == 2
        assert "torchface.retarget.intermediate" in capsys.readouterr().err
        return
    assert main(base + ["--landmarks", str(bad)]) == 2
    assert "outside the target's 9409 vertices" in capsys.readouterr().err
    assert main(base) == 0
    result = json.loads((out / "result.json").read_text())
    assert result["path"] == "intermediate" and len(result["weights"]) == 53
    assert result["gammas"] == [0.0, 10.0, 20.0] and len(result["rms"]) == 3
    weights = dict(zip(result["names"], result["weights"], strict=True))
    assert max(weights, key=weights.get) == "jawOpen"
    v, _ = read_obj(out / "optimized.obj")
    assert v.shape == (9409, 3)
    assert (out / "gamma_curve.png").exists()
    assert "jawOpen" in capsys.readouterr().out


def test_parse_gammas_and_index_files(tmp_path):
    assert parse_gammas("0:100:1") == [float(x) for x in range(101)]
    assert parse_gammas("0:1:0.25") == [0.0, 0.25, 0.5, 0.75, 1.0]
    assert parse_gammas("3, 7") == [3.0, 7.0]
    for bad in ("10:0:1", "0:10:0", "a:b", "-1:3:1"):
        with pytest.raises(CommandError):
            parse_gammas(bad)
    (tmp_path / "a.txt").write_text("1, 2 3\n4 # four\n")
    np.save(tmp_path / "b.npy", np.array([5, 6], dtype=np.int32))
    (tmp_path / "c.json").write_text("[7, 8]")
    (tmp_path / "d.json").write_text('{"indices": [9]}')
    assert read_index_file(tmp_path / "a.txt") == [1, 2, 3, 4]
    assert read_index_file(tmp_path / "b.npy") == [5, 6]
    assert read_index_file(tmp_path / "c.json") == [7, 8]
    assert read_index_file(tmp_path / "d.json") == [9]
    (tmp_path / "e.txt").write_text("1.5\n")
    (tmp_path / "f.json").write_text('{"other": [1]}')
    for bad in ("e.txt", "f.json"):
        with pytest.raises(CommandError):
            read_index_file(tmp_path / bad)
    with pytest.raises(FileNotFoundError):
        read_index_file(tmp_path / "missing.txt")


def test_fit_help(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["fit", "--help"])
    assert exc.value.code == 0
    assert "--rebuild" in capsys.readouterr().out


def test_plot_gamma_curve_direct(tmp_path):
    from torchface.export.gamma_plot import plot_gamma_curve

    gammas = torch.arange(0, 101, 10.0)
    rms = 0.2 - 0.001 * gammas + 1e-5 * gammas**2  # a minimum at gamma 50
    fig = plot_gamma_curve(gammas, rms, tmp_path / "sub" / "g.png", fit_rms=rms / 2, units="cm")
    assert (tmp_path / "sub" / "g.png").read_bytes()[:4] == b"\x89PNG"
    labels = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    assert "best gamma = 50" in labels
    # after a Laplacian rebuild the suggestion is the least e_rms of the weights' own face
    fig = plot_gamma_curve(gammas, rms, weights_rms=0.1 + 1e-5 * (gammas - 20) ** 2)
    labels = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    assert "best gamma = 20" in labels and "the weights' own face vs sketch" in labels
    with pytest.raises(ValueError, match="weights_rms"):
        plot_gamma_curve(gammas, rms, weights_rms=rms[:3])
    assert plot_gamma_curve([3.0], [0.1]).axes[0].get_xlabel() == "gamma"  # one point is fine
    with pytest.raises(ValueError, match="equal length"):
        plot_gamma_curve([0, 1], [0.1])
