"""Fuzzing the rig loaders: thousands of mutated files (seeded), each of which must load or
raise the documented error (ValueError / FileNotFoundError naming the file), never anything
else, never a pickle."""

from __future__ import annotations

import io
import json
import warnings

import numpy as np
import pytest

from torchface.core.rig import BlendshapeRig
from torchface.io.gltf_write import write_morph_gltf
from torchface.io.rigs import load_rig

V = 6
NEUTRAL = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0], [0, 2, 0], [1, 2, 0.1]], float)
FACES = np.array([[0, 1, 2], [1, 3, 2], [2, 3, 4], [3, 5, 4]])
DELTAS = np.zeros((2, V, 3))
DELTAS[0, 4:, 1] = 0.3
DELTAS[1, :2, 2] = -0.2
NAMES = ["jawOpen", "browDown_L"]


def _npz_bytes() -> bytes:
    b = io.BytesIO()
    np.savez_compressed(b, neutral=NEUTRAL.astype(np.float32), deltas=DELTAS.astype(np.float32),
                        names=np.array(NAMES), faces=FACES.astype(np.int32),
                        landmarks_few=np.array([0, 3, 5], np.int32), units=np.array("cm"))
    return b.getvalue()


def _obj_text(v) -> str:
    return "".join(f"v {x} {y} {z}\n" for x, y, z in v) + "".join(
        f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in FACES)


def _mutate_bytes(data: bytes, rng) -> bytes:
    b = bytearray(data)
    for _ in range(int(rng.integers(1, 6))):
        op = int(rng.integers(0, 5))
        i = int(rng.integers(0, max(len(b), 1)))
        if op == 0 and b:  # flip a byte
            b[i % len(b)] = int(rng.integers(0, 256))
        elif op == 1:  # truncate
            b = b[:i]
        elif op == 2:  # insert junk
            b[i:i] = rng.integers(0, 256, int(rng.integers(1, 16))).astype(np.uint8).tobytes()
        elif op == 3 and b:  # overwrite a little-endian int with an extreme one
            b[i:i + 4] = rng.choice([b"\xff\xff\xff\x7f", b"\x00\x00\x00\x80", b"\0\0\0\0"])
        elif op == 4 and b:  # duplicate a chunk
            j = int(rng.integers(i, min(len(b), i + 64) + 1))
            b[j:j] = b[i:j]
    return bytes(b)


_TOKENS = ["nan", "inf", "-1", "0", "1e400", "99999999999", "x", "", "\t", "//", "1/2/3",
           "-0", "3.5", "1e-320", "f", "v", "\n", "#", "\x00", "é"]


def _mutate_text(text: str, rng) -> str:
    toks = text.replace("\n", " \n ").split(" ")
    for _ in range(int(rng.integers(1, 5))):
        op = int(rng.integers(0, 3))
        i = int(rng.integers(0, len(toks))) if toks else 0
        if op == 0 and toks:
            toks[i] = str(rng.choice(_TOKENS))
        elif op == 1 and toks:
            del toks[i]
        else:
            toks.insert(i, str(rng.choice(_TOKENS)))
    return " ".join(toks).replace(" \n ", "\n")


def _check(path, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            rig = load_rig(path, **kw)
        except (ValueError, FileNotFoundError) as exc:
            msg = str(exc)
            assert msg, "an error without a message"
            return "error"
        except Exception as exc:  # noqa: BLE001 - what the test is for
            pytest.fail(f"{path}: {type(exc).__name__}: {exc}")
    assert isinstance(rig, BlendshapeRig)
    assert rig.neutral.isfinite().all() and rig.deltas.isfinite().all()
    return "loaded"


def test_fuzz_npz(tmp_path):
    rng = np.random.default_rng(12)
    base = _npz_bytes()
    p = tmp_path / "rig.npz"
    p.write_bytes(base)
    assert _check(p) == "loaded"
    seen = set()
    for _ in range(1000):
        p.write_bytes(_mutate_bytes(base, rng))
        seen.add(_check(p))
    assert seen == {"error", "loaded"}


@pytest.mark.slow
def test_fuzz_obj_folder(tmp_path):
    rng = np.random.default_rng(13)
    texts = {"Neutral.obj": _obj_text(NEUTRAL),
             "jawOpen.obj": _obj_text(NEUTRAL + DELTAS[0]),
             "browDown_L.obj": _obj_text(NEUTRAL + DELTAS[1]),
             "landmarks.json": json.dumps({"few": [0, 3, 5]}),
             "units.txt": "cm"}
    for k, t in texts.items():
        (tmp_path / k).write_text(t)
    assert _check(tmp_path) == "loaded"
    seen = set()
    keys = list(texts)
    for _ in range(800):
        k = keys[int(rng.integers(0, len(keys)))]
        if rng.random() < 0.3:
            (tmp_path / k).write_bytes(_mutate_bytes(texts[k].encode(), rng))
        else:
            (tmp_path / k).write_text(_mutate_text(texts[k], rng), encoding="utf-8")
        seen.add(_check(tmp_path))
        (tmp_path / k).write_text(texts[k])
    assert seen == {"error", "loaded"}


def test_fuzz_ict_folder_json(tmp_path):
    rng = np.random.default_rng(14)
    (tmp_path / "generic_neutral_mesh.obj").write_text(_obj_text(NEUTRAL))
    for n, d in zip(NAMES, DELTAS, strict=True):
        (tmp_path / f"{n}.obj").write_text(_obj_text(NEUTRAL + d))
    # an ibug68 set has its 68 entries (load_rig refuses another count, as track does)
    meta = json.dumps({"expressions": NAMES,
                       "idx_to_landmark_verts": [i % V for i in range(68)]})
    (tmp_path / "vertex_indices.json").write_text(meta)
    assert _check(tmp_path, region=None) == "loaded"
    seen = set()
    for _ in range(400):
        if rng.random() < 0.5:
            text = _mutate_bytes(meta.encode(), rng)
        else:
            text = _mutate_text(meta.replace(",", " , ").replace("[", "[ "), rng).encode()
        (tmp_path / "vertex_indices.json").write_bytes(text)
        seen.add(_check(tmp_path, region=None))
    (tmp_path / "vertex_indices.json").write_text(json.dumps(NAMES))  # a plain list
    with pytest.raises(ValueError, match="vertex_indices.json: expected a JSON object"):
        load_rig(tmp_path)
    assert seen == {"error", "loaded"}


@pytest.mark.parametrize("quantize", [False, True])
def test_fuzz_glb(tmp_path, quantize):
    rng = np.random.default_rng(15 + quantize)
    p = write_morph_gltf(tmp_path / "rig.glb", NEUTRAL, DELTAS, FACES, NAMES, quantize=quantize)
    base = p.read_bytes()
    assert _check(p) == "loaded"
    # the JSON chunk sits at bytes 20..20+len: mutate it as text half the time
    jlen = int.from_bytes(base[12:16], "little")
    head, js, tail = base[:20], base[20:20 + jlen].decode(), base[20 + jlen:]
    seen = set()
    for _ in range(300):
        if rng.random() < 0.5:
            data = _mutate_bytes(base, rng)
        else:
            j = _mutate_text(js.replace(",", " , ").replace(":", " : "), rng).encode()
            j += b" " * (-len(j) % 4)
            data = head[:12] + len(j).to_bytes(4, "little") + head[16:] + j + tail
            data = data[:8] + len(data).to_bytes(4, "little") + data[12:]
        p.write_bytes(data)
        seen.add(_check(p))
    assert "error" in seen
