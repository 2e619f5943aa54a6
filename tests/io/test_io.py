import json

import numpy as np
import pytest
import torch

from torchface.io.obj import read_obj, write_obj
from torchface.io.rigs import load_rig, save_rig


@pytest.mark.slow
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


@pytest.mark.slow
def test_partial_ict_folder_loads_what_it_has(ict_mini_path):
    # the mini kit lists all 53 expressions but ships three OBJs: those load, with a warning
    with pytest.warns(UserWarning, match="partial kit: 50 of the 53"):
        rig = load_rig(ict_mini_path)
    assert sorted(rig.names) == ["eyeBlink_R", "jawOpen", "mouthSmile_L"]
    # an explicit list is a promise: a missing one is named
    with pytest.raises(FileNotFoundError, match="browDown_L"):
        load_rig(ict_mini_path, expressions=["jawOpen", "browDown_L"])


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


@pytest.mark.slow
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


# -- OBJ folders as exporters write them ---------------------------------------------------
def _folder(tmp_path, ict_rig, names, neutral_name="neutral.obj", scale=1.0):
    sub = ict_rig.select_shapes(names)
    write_obj(tmp_path / neutral_name, sub.neutral * scale, sub.faces)
    for i, n in enumerate(names):
        write_obj(tmp_path / f"{n}.obj", (sub.neutral + sub.deltas[i]) * scale, sub.faces)
    return sub


@pytest.mark.slow
def test_obj_folder_capital_neutral_metres_and_landmark_list(ict_rig, tmp_path):
    names = ["jawOpen", "eyeBlink_L", "mouthSmile_R"]
    sub = _folder(tmp_path, ict_rig, names, "Neutral.OBJ", scale=0.01)
    (tmp_path / "units.txt").write_text("m\n")
    (tmp_path / "landmarks.json").write_text(json.dumps(ict_rig.landmarks["ibug68"].tolist()))
    rig = load_rig(tmp_path)
    assert sorted(rig.names) == sorted(names) and rig.units == "m"
    assert "Neutral" not in rig.names
    torch.testing.assert_close(rig.select_shapes(names).deltas, sub.deltas * 0.01, atol=2e-6,
                               rtol=0)
    assert torch.equal(rig.landmarks["ibug68"], ict_rig.landmarks["ibug68"])
    # units= overrides the file
    assert load_rig(tmp_path, units="cm").units == "cm"
    with pytest.raises(ValueError, match="units must be one of"):
        load_rig(tmp_path, units="inch")
    (tmp_path / "units.txt").write_text("furlongs")
    with pytest.raises(ValueError, match="units.txt: expected one of m, cm, mm"):
        load_rig(tmp_path)


@pytest.mark.slow
def test_obj_folder_refuses_what_would_load_wrongly(ict_rig, tmp_path):
    _folder(tmp_path, ict_rig, ["jawOpen", "eyeBlink_L"])
    (tmp_path / "landmarks.json").write_text(json.dumps([1, 2, 3]))
    with pytest.raises(ValueError, match="plain list means the 68 iBUG landmarks, got 3"):
        load_rig(tmp_path)
    (tmp_path / "landmarks.json").write_text('{"eyes": [1, "two"]}')
    with pytest.raises(ValueError, match="landmarks.json: landmark set 'eyes' must be a list"):
        load_rig(tmp_path)
    (tmp_path / "landmarks.json").write_text('{"eyes": [1, 99999999]}')
    with pytest.raises(ValueError, match="landmarks 'eyes' index vertices outside"):
        load_rig(tmp_path)
    (tmp_path / "landmarks.json").write_text("{nope")
    with pytest.raises(ValueError, match="landmarks.json: not valid JSON"):
        load_rig(tmp_path)
    (tmp_path / "landmarks.json").unlink()
    # a second neutral (another exporter's case) is refused, not loaded as a zero shape
    v, f = read_obj(tmp_path / "neutral.obj")
    write_obj(tmp_path / "Neutral.obj", v, f)
    if len(list(tmp_path.glob("*eutral.obj"))) == 2:  # a case-sensitive file system
        with pytest.raises(ValueError, match="2 neutral meshes"):
            load_rig(tmp_path)
    (tmp_path / "Neutral.obj").unlink(missing_ok=True)
    # a copy of the neutral under another name loads, with a warning
    write_obj(tmp_path / "copy.obj", v, f)
    with pytest.warns(UserWarning, match="1 shape.*do not move any vertex.*copy"):
        load_rig(tmp_path)
    (tmp_path / "copy.obj").unlink()
    # a shape exported in another vertex order, the neutral's faces kept
    jaw, _ = read_obj(tmp_path / "jawOpen.obj")
    perm = np.random.default_rng(0).permutation(len(jaw))
    write_obj(tmp_path / "jawOpen.obj", jaw[perm], f)
    with pytest.raises(ValueError, match="jawOpen.obj: its vertices are in another order"):
        load_rig(tmp_path)


def test_every_ict_shape_passes_the_vertex_order_check(ict_rig):
    from torchface.io.rigs import check_vertex_order

    n0, f = ict_rig.neutral.numpy(), ict_rig.faces.numpy()
    worst = max(check_vertex_order(n0, f, n0 + d) for d in ict_rig.deltas.numpy())
    assert worst < 0.1


def test_obj_reader_tabs_and_long_lines(tmp_path):
    p = tmp_path / "t.obj"
    p.write_text("v\t0 0 0\nv 1\t0\t0\nv  0 1 0\nf\t1 2 3\n")
    v, f = read_obj(p)
    assert v.shape == (3, 3) and f.tolist() == [[0, 1, 2]]
    p.write_bytes(b"v 0 0 0\n" + b"v " + b"1 " * 50_000 + b"\n")
    with pytest.raises(ValueError, match=r"t.obj:2: a line longer than"):
        read_obj(p)
    p.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 0 1 2\n")
    with pytest.raises(ValueError, match="t.obj:4: face index 0"):
        read_obj(p)


def test_obj_reader_refuses_oversized_files_before_reading(tmp_path, monkeypatch):
    import torchface.io.obj as obj

    p = tmp_path / "big.obj"
    p.write_text("v 0 0 0\n" * 1000)
    monkeypatch.setattr(obj, "MAX_OBJ_BYTES", 4000)
    with pytest.raises(ValueError, match="big.obj: 0 MB is larger than the 0 MB"):
        read_obj(p)


# -- .npz files as users have them -----------------------------------------------------------
def test_npz_problems_are_one_clear_error(tmp_path, monkeypatch):
    p = tmp_path / "r.npz"
    np.save(tmp_path / "a.npy", np.zeros((4, 3)))
    (tmp_path / "a.npy").rename(p)
    with pytest.raises(ValueError, match="r.npz: this is a single .npy array"):
        load_rig(p)
    p.write_bytes(b"neutral,deltas\n1,2\n")
    with pytest.raises(ValueError, match="r.npz: not a .npz archive"):
        load_rig(p)
    np.savez(p, neutral=np.zeros((4, 3)), deltas=np.ones((1, 4, 3)), names=np.array("a"))
    with pytest.raises(ValueError, match="r.npz: names must be a 1-D array of strings"):
        load_rig(p)
    np.savez(p, neutral=np.zeros((4, 3)), deltas=np.ones((1, 4, 3)), faces=np.array([[0, 1, 9]]))
    with pytest.raises(ValueError, match="r.npz: faces index vertices outside"):
        load_rig(p)
    np.savez(p, neutral=np.array([["a", "b", "c"]]), deltas=np.ones((1, 1, 3)))
    with pytest.raises(ValueError, match="r.npz: neutral must be numeric"):
        load_rig(p)
    # pickles stay refused
    np.savez(p, neutral=np.zeros((4, 3)), deltas=np.ones((1, 4, 3)),
             names=np.array([object()], dtype=object))
    with pytest.raises(ValueError, match="r.npz: array 'names' holds Python objects"):
        load_rig(p)


def test_npz_sizes_are_checked_before_decompressing(tmp_path, monkeypatch):
    import io
    import zipfile

    import torchface.io.rig_npz as rig_npz

    # a header that declares 5 GB with a few bytes behind it
    p = tmp_path / "lie.npz"
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        buf, {"descr": "<f4", "fortran_order": False, "shape": (100, 4_000_000, 3)})
    with zipfile.ZipFile(p, "w", zipfile.ZIP_DEFLATED) as z:
        z.writestr("neutral.npy", _npy(np.zeros((4_000_000, 3), np.float32)[:1]))
        z.writestr("deltas.npy", buf.getvalue() + b"\0" * 64)
    with pytest.raises(ValueError, match=r"lie.npz: array 'deltas' declares shape \(100, "):
        load_rig(p)
    # a genuine archive of zeros that compresses 1000:1 is refused past the cap
    p = tmp_path / "zeros.npz"
    np.savez_compressed(p, neutral=np.zeros((1000, 3)), deltas=np.zeros((300, 1000, 3)))
    assert p.stat().st_size < 60_000
    monkeypatch.setattr(rig_npz, "MAX_RIG_BYTES", 1 << 20)
    with pytest.raises(ValueError, match="zeros.npz: its arrays declare 7 MB uncompressed"):
        load_rig(p)


def _npy(a):
    import io

    b = io.BytesIO()
    np.save(b, a)
    return b.getvalue()


def test_magnitudes_the_dtype_cannot_hold(ict_rig, tmp_path):
    p = save_rig(ict_rig.select_shapes(["jawOpen", "eyeBlink_L"]), tmp_path / "r.npz")
    d = dict(np.load(p))
    np.savez(p, **{**d, "neutral": d["neutral"] * 1000, "deltas": d["deltas"] * 1000})
    with pytest.raises(ValueError, match="too large for torch.float16"):
        load_rig(p, dtype=torch.float16)
    assert load_rig(p).dtype == torch.float32  # float32 holds it
    np.savez(p, **{**d, "neutral": d["neutral"] * 1e20, "deltas": d["deltas"] * 1e20})
    with pytest.raises(ValueError, match="too large for torch.float32"):
        load_rig(p)
    rig = load_rig(p, dtype=torch.float64)
    from torchface.core.fit import fit_weights

    w = torch.tensor([0.6, 0.3], dtype=torch.float64)
    torch.testing.assert_close(fit_weights(rig, rig(w), lam=0.0), w, atol=1e-6, rtol=0)


def test_cli_loads_partial_kits_and_refuses_scrambled_sketches(ict_rig, ict_mini_path, tmp_path,
                                                               capsys):
    from torchface.cli import main

    # the command turns the loader's warning into one "warning:" line
    assert main(["info", str(ict_mini_path)]) == 0
    got = capsys.readouterr()
    assert "shapes:    3" in got.out
    assert "torchface info: warning:" in got.err and "a partial kit" in got.err
    p = save_rig(ict_rig.select_shapes(["jawOpen", "eyeBlink_L"]), tmp_path / "r.npz")
    v = (ict_rig.neutral + 0.7 * ict_rig.deltas[ict_rig.index("jawOpen")]).numpy()
    perm = np.random.default_rng(1).permutation(len(v))
    write_obj(tmp_path / "s.obj", v[perm], ict_rig.faces)
    assert main(["fit", "--rig", str(p), "--sketch", str(tmp_path / "s.obj"), "--gamma", "0",
                 "--out", str(tmp_path / "o")]) == 2
    assert "s.obj: its vertices are in another order" in capsys.readouterr().err
