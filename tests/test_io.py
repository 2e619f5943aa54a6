import json

import numpy as np
import pytest
import torch

from torchface.io.obj import read_obj, write_obj
from torchface.io.rigs import load_rig, save_rig


def test_ict_folder_matches_npz(ict_rig, ict_mini_path):
    names = ["jawOpen", "mouthSmile_L", "eyeBlink_R"]
    rig = load_rig(ict_mini_path, expressions=names)
    assert rig.names == names and rig.num_vertices == ict_rig.num_vertices
    torch.testing.assert_close(rig.neutral, ict_rig.neutral, atol=1e-5, rtol=0)
    torch.testing.assert_close(rig.deltas, ict_rig.select_shapes(names).deltas, atol=1e-5, rtol=0)
    assert torch.equal(rig.faces, ict_rig.faces)
    assert torch.equal(rig.landmarks["ibug68"], ict_rig.landmarks["ibug68"])
    head = load_rig(ict_mini_path, expressions=["jawOpen"], region=None)
    assert head.num_vertices == 26719


def test_ict_folder_missing_expression_is_named(ict_mini_path):
    # the mini kit lists all 53 expressions but ships three OBJs
    with pytest.raises(FileNotFoundError, match="browDown_L"):
        load_rig(ict_mini_path)


def test_npz_round_trip(ict_rig, tmp_path):
    p = save_rig(ict_rig, tmp_path / "rig.npz")
    back = load_rig(p)
    assert back.names == ict_rig.names and back.units == "cm"
    assert torch.equal(back.deltas, ict_rig.deltas)
    assert torch.equal(back.landmarks["ibug68"], ict_rig.landmarks["ibug68"])


def _obj_folder(tmp_path, ict_rig, names):
    sub = ict_rig.select_shapes(names)
    write_obj(tmp_path / "neutral.obj", sub.neutral, sub.faces)
    for i, n in enumerate(names):
        write_obj(tmp_path / f"{n}.obj", sub.neutral + sub.deltas[i], sub.faces)
    return sub


def test_obj_folder(ict_rig, tmp_path):
    names = ["jawOpen", "eyeBlink_L"]
    sub = _obj_folder(tmp_path, ict_rig, names)
    (tmp_path / "landmarks.json").write_text(
        json.dumps({"ibug68": ict_rig.landmarks["ibug68"].tolist()})
    )
    rig = load_rig(tmp_path)
    assert sorted(rig.names) == sorted(names)
    torch.testing.assert_close(rig.select_shapes(names).deltas, sub.deltas, atol=2e-6, rtol=0)
    assert "ibug68" in rig.landmarks


def test_obj_folder_topology_mismatch(ict_rig, tmp_path):
    _obj_folder(tmp_path, ict_rig, ["jawOpen"])
    v, f = read_obj(tmp_path / "jawOpen.obj")
    write_obj(tmp_path / "broken.obj", v[:-1], f[:10])
    with pytest.raises(ValueError, match="broken.obj.*topology mismatch"):
        load_rig(tmp_path)


def test_bad_npz_messages(tmp_path):
    p = tmp_path / "r.npz"
    np.savez(p, neutral=np.zeros((4, 3)))
    with pytest.raises(ValueError, match="r.npz.*missing key"):
        load_rig(p)
    np.savez(p, neutral=np.zeros((4, 3)), deltas=np.full((1, 4, 3), np.inf))
    with pytest.raises(ValueError, match="r.npz.*NaN or Inf"):
        load_rig(p)
    np.savez(p, neutral=np.zeros((4, 3)), deltas=np.zeros((2, 4, 3)), names=np.array(["a", "a"]))
    with pytest.raises(ValueError, match="r.npz.*duplicate"):
        load_rig(p)
    np.savez(p, neutral=np.zeros((4, 3)), deltas=np.zeros((2, 5, 3)))
    with pytest.raises(ValueError, match="r.npz.*deltas must be"):
        load_rig(p)
    with pytest.raises(FileNotFoundError):
        load_rig(tmp_path / "nope.npz")


def test_obj_reader_handles_quads_and_errors(tmp_path):
    p = tmp_path / "q.obj"
    p.write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1/1 2/2 3/3 4/4\n")
    v, f = read_obj(p)
    assert v.shape == (4, 3) and f.tolist() == [[0, 1, 2], [0, 2, 3]]
    p.write_text("v 0 0 0\nf 1 2 3\n")
    with pytest.raises(ValueError, match="face indices"):
        read_obj(p)
    p.write_text("# nothing\n")
    with pytest.raises(ValueError, match="no vertices"):
        read_obj(p)
