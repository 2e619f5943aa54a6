"""Rig files that would cost far more than they look, and landmark sets the tracker refuses:
every loader sizes a rig from what its file declares before decompressing or parsing it (a cap
of 1 GiB, raised by ``$TORCHFACE_MAX_RIG_MB`` or ``load_rig(max_mb=...)``), loads it in about
its own size, and refuses at load what ``track`` and ``fit`` would refuse, so ``torchface info``
says so too."""

from __future__ import annotations

import io
import json
import os
import struct
import subprocess
import sys
import time
import zlib
from pathlib import Path

import numpy as np
import pytest
import torch

from torchface.core.rig import BlendshapeRig
from torchface.io.rigs import load_rig, save_rig

ROOT = Path(__file__).resolve().parents[2]
ENV = "TORCHFACE_MAX_RIG_MB"


@pytest.fixture(autouse=True)
def _no_cap_env(monkeypatch):
    monkeypatch.delenv(ENV, raising=False)


# -- a decompression bomb, written without holding it ------------------------------------------
def _npy_header(shape, descr="<f4") -> bytes:
    b = io.BytesIO()
    np.lib.format.write_array_header_1_0(b, {"descr": descr, "fortran_order": False,
                                             "shape": tuple(shape)})
    return b.getvalue()


def _deflated_zeros(head: bytes, nbytes: int, chunk: int = 1 << 22):
    """A raw deflate stream (as zip stores it) of ``head`` then ``nbytes`` zero bytes, with its
    CRC-32, never holding the zeros: one compressed block of ``chunk`` zeros, ended by a full
    flush (nothing after it refers back), is repeated."""
    def block(data, final=False):
        c = zlib.compressobj(9, zlib.DEFLATED, -15)
        return c.compress(data) + c.flush(zlib.Z_FINISH if final else zlib.Z_FULL_FLUSH)

    k, rest = divmod(nbytes, chunk)
    zeros = bytes(chunk)
    parts = [block(head)] + [block(zeros)] * k + [block(bytes(rest), final=True)]
    crc = zlib.crc32(head)
    for _ in range(k):
        crc = zlib.crc32(zeros, crc)
    return parts, zlib.crc32(bytes(rest), crc)


def write_zero_npz(path: Path, arrays: dict[str, tuple]) -> Path:
    """What ``np.savez_compressed(path, **{k: np.zeros(shape, float32)})`` writes, for shapes
    of any size: a zip of deflated ``.npy`` members (written by hand, in a few MB)."""
    local, central = bytearray(), bytearray()
    for name, shape in arrays.items():
        head = _npy_header(shape)
        usize = len(head) + int(np.prod(shape)) * 4
        parts, crc = _deflated_zeros(head, usize - len(head))
        csize = sum(len(x) for x in parts)
        fname = f"{name}.npy".encode()
        offset = len(local)
        local += struct.pack("<IHHHHHIIIHH", 0x04034B50, 20, 0, 8, 0, 33, crc, csize, usize,
                             len(fname), 0) + fname
        for x in parts:
            local += x
        central += struct.pack("<IHHHHHHIIIHHHHHII", 0x02014B50, 20, 20, 0, 8, 0, 33, crc,
                               csize, usize, len(fname), 0, 0, 0, 0, 0, offset) + fname
    end = struct.pack("<IHHHHIIH", 0x06054B50, 0, 0, len(arrays), len(arrays), len(central),
                      len(local), 0)
    path.write_bytes(bytes(local + central + end))
    return path


#: the issue's bomb: 53 shapes of 2.1 M vertices, float32 zeros (1.3 GB declared)
BOMB = {"neutral": (2_100_000, 3), "deltas": (53, 2_100_000, 3)}


@pytest.fixture(scope="module")
def bomb(tmp_path_factory) -> Path:
    p = write_zero_npz(tmp_path_factory.mktemp("bomb") / "bomb.npz", BOMB)
    assert p.stat().st_size < 2_000_000  # ~1.3 MB on disk
    return p


def test_the_bomb_writer_writes_what_numpy_reads(tmp_path):
    p = write_zero_npz(tmp_path / "small.npz", {"neutral": (5, 3), "deltas": (2, 1_500_001, 3)})
    with np.load(p) as d:
        assert d["neutral"].shape == (5, 3) and d["deltas"].shape == (2, 1_500_001, 3)
        assert d["deltas"].dtype == np.float32 and not d["deltas"].any()


def test_bomb_refused_by_load_rig_at_once(bomb):
    t = time.perf_counter()
    with pytest.raises(ValueError) as err:
        load_rig(bomb)
    assert time.perf_counter() - t < 1.0
    msg = str(err.value)
    assert "\n" not in msg
    assert msg == (f"{bomb}: its arrays declare 1298 MB uncompressed, more than the 1024 MB a "
                   f"rig is read up to (raise it with {ENV}, --max-rig-mb or "
                   "load_rig(max_mb=...))")


def test_bomb_refused_by_info_in_one_line(bomb, capsys):
    import torchface.cli.info  # noqa: F401 - the imports are not what is timed
    from torchface.cli import main

    t = time.perf_counter()
    assert main(["info", str(bomb)]) == 2
    assert time.perf_counter() - t < 1.0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("torchface info: error: ")
    assert "1298 MB uncompressed" in err[0] and "1024 MB" in err[0]


def _peak_rss_mb(*args: str, env=None) -> tuple[subprocess.CompletedProcess, float]:
    """One ``python -m torchface ARGS`` process: its result and peak resident memory (MB)."""
    code = ("import resource, subprocess, sys; "
            "r = subprocess.run(sys.argv[1:], capture_output=True, text=True); "
            "sys.stderr.write(r.stderr); sys.stdout.write(r.stdout); "
            "print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss); "
            "sys.exit(r.returncode)")
    env = {**os.environ, "PYTHONPATH": str(ROOT), **(env or {})}
    env.pop(ENV, None)
    r = subprocess.run([sys.executable, "-c", code, sys.executable, "-m", "torchface", *args],
                       env=env, capture_output=True, text=True, timeout=300)
    return r, int(r.stdout.strip().splitlines()[-1]) / 1024.0


def test_bomb_info_process_stays_small(bomb):
    r, peak = _peak_rss_mb("info", str(bomb))
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "its arrays declare 1298 MB" in lines[0], r.stderr
    # before: accepted, 7.7 GB peak and ~25-50 s; now Python and torch's imports
    assert peak < 500, peak


# -- the cap: env var and max_mb= --------------------------------------------------------------
@pytest.fixture(scope="module")
def small(tmp_path_factory):
    """The built-in rig as a .npz (4,744 vertices, 42 shapes: 2.3 MB of float32 deltas)."""
    from torchface.builtin import load_builtin_rig

    return save_rig(load_builtin_rig(), tmp_path_factory.mktemp("small") / "small.npz")


def test_max_mb_and_the_env_var_set_the_cap(small, monkeypatch):
    assert load_rig(small).num_shapes == 42
    with pytest.raises(ValueError, match=r"small.npz: its arrays declare \d MB uncompressed, "
                                         r"more than the 0.01 MB a rig is read up to"):
        load_rig(small, max_mb=0.01)
    monkeypatch.setenv(ENV, "0.01")
    with pytest.raises(ValueError, match="more than the 0.01 MB"):
        load_rig(small)
    assert load_rig(small, max_mb=10).num_shapes == 42  # max_mb overrides the variable
    monkeypatch.setenv(ENV, "3")
    assert load_rig(small).num_shapes == 42
    for bad in ("abc", "0", "-5", "nan", "inf"):
        monkeypatch.setenv(ENV, bad)
        with pytest.raises(ValueError, match=f"{ENV} must be a positive number of MB, got "
                                             f"'{bad}'"):
            load_rig(small)
    monkeypatch.delenv(ENV)
    for bad in (0, -1, float("nan"), "x", True):
        with pytest.raises(ValueError, match="max_mb must be a positive number of MB"):
            load_rig(small, max_mb=bad)
    # the shipped rigs are not files a user hands in: no cap
    assert load_rig("builtin", max_mb=0.01).num_shapes == 42


def test_info_refuses_past_the_env_cap(small, capsys, monkeypatch):
    from torchface.cli import main

    monkeypatch.setenv(ENV, "0.5")
    assert main(["info", str(small)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "more than the 0.5 MB a rig is read up to" in err[0]
    monkeypatch.setenv(ENV, "many")
    assert main(["info", str(small)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"{ENV} must be a positive number of MB" in err[0]


def test_obj_folder_sized_before_its_shapes_are_parsed(tmp_path, monkeypatch):
    import torchface.io.obj as obj
    from torchface.builtin import load_builtin_rig
    from torchface.io.obj import write_obj

    rig = load_builtin_rig().select_shapes(["AU1L", "AU2L", "AU4L"])
    write_obj(tmp_path / "neutral.obj", rig.neutral, rig.faces)
    for i, n in enumerate(rig.names):
        write_obj(tmp_path / f"{n}.obj", rig.neutral + rig.deltas[i], rig.faces)
    assert load_rig(tmp_path).num_shapes == 3
    calls = []
    real = obj.read_obj

    def counting(path, **kw):
        calls.append(Path(path).name)
        return real(path, **kw)

    monkeypatch.setattr("torchface.io.rig_folders.read_obj", counting)
    # (3 shapes + the neutral) x 4,744 vertices x 3 x 4 bytes = 0.22 MB
    with pytest.raises(ValueError) as err:
        load_rig(tmp_path, max_mb=0.2)
    assert str(err.value) == (
        f"{tmp_path}: 3 shapes of neutral.obj's vertices (more than 4369) take more than the "
        f"0.2 MB a rig is read up to as float32 (raise it with {ENV}, --max-rig-mb or "
        "load_rig(max_mb=...))")
    assert calls == ["neutral.obj"]  # the neutral, read only up to what the cap allows
    calls.clear()
    assert load_rig(tmp_path, max_mb=0.25).num_shapes == 3
    assert calls == ["neutral.obj", "AU1L.obj", "AU2L.obj", "AU4L.obj"]
    # a shape file with more vertices than the neutral stops at the first one past them
    calls.clear()
    with open(tmp_path / "AU2L.obj", "a") as fh:
        fh.write("v 0 0 0\n" * 10)
    with pytest.raises(ValueError, match="AU2L.obj: more than the 4744 vertices of neutral.obj "
                                         r"\(topology mismatch\)"):
        load_rig(tmp_path)


# -- glTF: accessors and buffers sized before a buffer is decoded ------------------------------
def _glb(tmp_path) -> Path:
    from torchface.io.gltf_write import write_morph_gltf

    v = np.array([[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0], [0.1, 0.1, 0.01]])
    d = np.zeros((2, 4, 3))
    d[0, 3, 2], d[1, 0, 1] = 0.01, -0.01
    return write_morph_gltf(tmp_path / "r.glb", v, d, [[0, 1, 2], [1, 3, 2]], ["a", "b"])


def _edit_glb(src: Path, dst: Path, edit) -> Path:
    """``src`` with its JSON chunk changed by ``edit(dict)`` (the binary chunk as it is)."""
    data = src.read_bytes()
    jlen = int.from_bytes(data[12:16], "little")
    doc = json.loads(data[20:20 + jlen])
    edit(doc)
    js = json.dumps(doc).encode()
    js += b" " * (-len(js) % 4)
    rest = data[20 + jlen:]
    body = len(js).to_bytes(4, "little") + b"JSON" + js + rest
    dst.write_bytes(data[:8] + (12 + len(body)).to_bytes(4, "little") + body)
    return dst


def _no_buffers(monkeypatch):
    from torchface.io import gltf

    def refuse(self, *a, **k):
        raise AssertionError("a buffer or accessor was read")

    monkeypatch.setattr(gltf._Reader, "buffer", refuse)
    monkeypatch.setattr(gltf._Reader, "accessor", refuse)


def test_gltf_accessors_past_the_cap_refused_before_buffers(tmp_path, monkeypatch):
    p = _glb(tmp_path)
    assert load_rig(p).num_shapes == 2

    def edit(doc):
        # each accessor's own count is plausible; the mesh (3 x 40 M vertices x 12 bytes) is not
        prim = doc["meshes"][0]["primitives"][0]
        for i in [prim["attributes"]["POSITION"]] + [t["POSITION"] for t in prim["targets"]]:
            doc["accessors"][i]["count"] = 40_000_000

    _edit_glb(p, tmp_path / "big.glb", edit)
    _no_buffers(monkeypatch)
    with pytest.raises(ValueError) as err:
        load_rig(tmp_path / "big.glb")
    assert str(err.value) == (
        f"{tmp_path / 'big.glb'}: mesh 'face' declares 2 morph targets of 40000000 vertices: "
        f"1373 MB as float32, more than the 1024 MB a rig is read up to (raise it with {ENV}, "
        "--max-rig-mb or load_rig(max_mb=...))")
    # the same mesh read as float64 takes twice that, and max_mb= raises the cap past it
    with pytest.raises(ValueError, match="2747 MB as float64"):
        load_rig(tmp_path / "big.glb", dtype=torch.float64)
    with pytest.raises(AssertionError, match="a buffer or accessor was read"):
        load_rig(tmp_path / "big.glb", max_mb=2000)


def test_gltf_buffers_past_the_cap_refused(tmp_path, monkeypatch):
    p = _glb(tmp_path)
    _edit_glb(p, tmp_path / "buf.glb", lambda doc: doc["buffers"][0].update(byteLength=3 << 30))
    _no_buffers(monkeypatch)
    with pytest.raises(ValueError, match=r"buf.glb: its buffers declare 3072 MB, more than the "
                                         r"1024 MB a rig is read up to"):
        load_rig(tmp_path / "buf.glb")
    with pytest.raises(AssertionError, match="a buffer or accessor was read"):
        load_rig(tmp_path / "buf.glb", max_mb=4000)


def test_gltf_loads_in_float32_for_float32(tmp_path):
    from torchface.io.gltf import read_gltf_rig

    p = _glb(tmp_path)
    d32 = read_gltf_rig(p, dtype=np.float32)
    d64 = read_gltf_rig(p)
    assert d32["deltas"].dtype == np.float32 and d64["deltas"].dtype == np.float64
    np.testing.assert_allclose(d32["deltas"], d64["deltas"], atol=1e-8)
    rig = load_rig(p, dtype=torch.float64)
    assert rig.deltas.dtype == torch.float64
    np.testing.assert_array_equal(rig.deltas.numpy(), d64["deltas"])


# -- landmark sets: what track refuses, load_rig and info refuse --------------------------------
def _rig_with(tmp_path, name="r.npz", **landmarks) -> Path:
    from torchface.builtin import load_builtin_rig

    rig = load_builtin_rig()
    arrays = {"neutral": rig.neutral.numpy(), "deltas": rig.deltas.numpy(),
              "names": np.array(rig.names), "faces": rig.faces.numpy().astype(np.int32),
              "units": np.array("cm")}
    arrays.update({f"landmarks_{k}": np.asarray(v) for k, v in landmarks.items()})
    np.savez(tmp_path / name, **arrays)
    return tmp_path / name


def _info_error(path, capsys) -> str:
    from torchface.cli import main

    assert main(["info", str(path)]) == 2
    got = capsys.readouterr()
    lines = got.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("torchface info: error: "), got.err
    return lines[0]


def test_a_10_point_ibug68_is_refused_as_track_refuses_it(tmp_path, capsys):
    from torchface.builtin import load_builtin_rig
    from torchface.video.landmarks.schemes import scheme_vertices

    p = _rig_with(tmp_path, ibug68=np.arange(10))
    with pytest.raises(ValueError, match=r"r.npz: the rig's 'ibug68' landmarks have 10 entries, "
                                         r"expected 68"):
        load_rig(p)
    line = _info_error(p, capsys)
    assert "r.npz: the rig's 'ibug68' landmarks have 10 entries, expected 68" in line
    # the tracker's own words, for a rig built in code
    b = load_builtin_rig()
    rig = BlendshapeRig(b.neutral, b.deltas, b.faces, b.names, {"ibug68": torch.arange(10)})
    with pytest.raises(ValueError) as err:
        scheme_vertices(rig, "ibug68")
    assert str(err.value) == "the rig's 'ibug68' landmarks have 10 entries, expected 68"
    # a set of another name is kept as it is; 68 points load
    rig = load_rig(_rig_with(tmp_path, "ok.npz", eyes=np.arange(10), ibug68=np.arange(68)))
    assert rig.landmarks["eyes"].tolist() == list(range(10))
    assert rig.landmarks["ibug68"].numel() == 68
    # the MediaPipe sets need their 468 mesh points, as track does
    with pytest.raises(ValueError, match="'mediapipe468' landmarks have 5 entries, expected "
                                         "468"):
        load_rig(_rig_with(tmp_path, "mp.npz", mediapipe468=np.arange(5)))


def test_a_10_point_ibug68_in_an_obj_folder(tmp_path, capsys):
    from torchface.builtin import load_builtin_rig
    from torchface.io.obj import write_obj

    rig = load_builtin_rig().select_shapes(["AU1L", "AU12L"])
    write_obj(tmp_path / "neutral.obj", rig.neutral, rig.faces)
    for i, n in enumerate(rig.names):
        write_obj(tmp_path / f"{n}.obj", rig.neutral + rig.deltas[i], rig.faces)
    (tmp_path / "landmarks.json").write_text(json.dumps({"ibug68": list(range(10))}))
    with pytest.raises(ValueError, match="the rig's 'ibug68' landmarks have 10 entries"):
        load_rig(tmp_path)
    assert "10 entries, expected 68" in _info_error(tmp_path, capsys)


def test_landmark_ids_out_of_range_name_the_set_the_id_and_the_count(tmp_path, capsys):
    p = _rig_with(tmp_path, eyes=np.array([3, 5, 4747, 9]))
    with pytest.raises(ValueError) as err:
        load_rig(p)
    assert str(err.value) == (f"{p}: landmarks 'eyes' index vertices outside 0..4743: entry 2 "
                              "is vertex 4747, and the rig has 4744 vertices")
    assert "entry 2 is vertex 4747" in _info_error(p, capsys)


def test_ict_kit_landmarks_outside_the_face_region_are_named(ict_mini_path, tmp_path):
    for f in ict_mini_path.iterdir():
        if f.suffix == ".obj" and f.stem in ("generic_neutral_mesh", "jawOpen"):
            (tmp_path / f.name).symlink_to(f)
    meta = json.loads((ict_mini_path / "vertex_indices.json").read_text())
    ids = list(meta["idx_to_landmark_verts"])
    ids[5] = 20_000  # on the head, not on the face region (0..9408)
    meta.update(expressions=["jawOpen"], idx_to_landmark_verts=ids)
    (tmp_path / "vertex_indices.json").write_text(json.dumps(meta))
    # before: the set was dropped without a word (info said "landmarks: none")
    with pytest.warns(UserWarning, match=r"vertex_indices.json: landmarks 'ibug68' leave the "
                                         r"kit's face region \(entry 5 is vertex 20000"):
        rig = load_rig(tmp_path)
    assert "ibug68" not in rig.landmarks
    assert load_rig(tmp_path, region=None).landmarks["ibug68"][5] == 20_000
    ids[5] = 99_999  # past the head
    (tmp_path / "vertex_indices.json").write_text(json.dumps({**meta,
                                                              "idx_to_landmark_verts": ids}))
    with pytest.raises(ValueError, match=r"vertex_indices.json: landmarks 'ibug68' index "
                                         r"vertices outside 0..26718: entry 5 is vertex 99999"):
        load_rig(tmp_path)


# -- meta_json ---------------------------------------------------------------------------------
def test_malformed_meta_json_is_a_warning(tmp_path, capsys):
    from torchface.cli import main

    p = _rig_with(tmp_path)
    d = dict(np.load(p))
    del d["units"]
    for text, why in (("{not json", "not valid JSON"), ("[1, 2]", "a JSON list, not an object")):
        np.savez(p, **d, meta_json=np.array(text))
        with pytest.warns(UserWarning, match=f"r.npz: meta_json is {why}") as rec:
            rig = load_rig(p)
        assert rig.units == "unknown" and len(rec) == 1
        assert main(["info", str(p)]) == 0
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("torchface info: warning: ") and \
            "r.npz: meta_json is" in err[0]
    np.savez(p, **d, meta_json=np.array(json.dumps({"units": "centimetres"})))
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert load_rig(p).units == "cm"


# -- memory: a rig loads in about its own size -------------------------------------------------
_PEAK = """
import resource, sys, warnings
import torch
from torchface.io.rigs import load_rig
base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    rig = load_rig(sys.argv[1], dtype=getattr(torch, sys.argv[2]))
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print((peak - base) / 1024, rig.deltas.nelement() * rig.deltas.element_size() / 2**20)
"""


@pytest.mark.slow
def test_a_float32_rig_loads_in_under_twice_its_size(tmp_path):
    rng = np.random.default_rng(0)
    n, v = 40, 250_000  # 114 MB of float32 deltas
    deltas = np.empty((n, v, 3), np.float32)
    for i in range(n):
        deltas[i] = rng.normal(0, 0.1, (v, 3))
    p = tmp_path / "big.npz"
    np.savez(p, neutral=rng.normal(0, 8, (v, 3)).astype(np.float32), deltas=deltas,
             units=np.array("cm"))
    del deltas
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    env.pop(ENV, None)
    for dtype in ("float32", "float64"):
        r = subprocess.run([sys.executable, "-c", _PEAK, str(p), dtype], env=env,
                           capture_output=True, text=True, timeout=300, check=True)
        grew, final = (float(x) for x in r.stdout.split())
        # before: 6x (float64 copies for the checks); now ~1.3x in float32 (the arrays as
        # read, checked shape by shape), ~1.7x in float64 (those, then the cast)
        limit = 1.6 if dtype == "float32" else 2.0
        assert grew < limit * final, (dtype, grew, final)
