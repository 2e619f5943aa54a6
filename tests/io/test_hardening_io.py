"""The streamed readers and writers behind ``track --no-preview``'s flat memory: they give what
the whole-array versions give (the glb byte for byte), and refuse damaged input with one
ValueError naming the file."""

from __future__ import annotations

import zipfile

import numpy as np
import pytest

from torchface.export.csv import WeightsCSVWriter, iter_weights_csv, read_weights_csv


@pytest.fixture(scope="module")
def rig():
    from torchface.builtin import load_builtin_rig

    return load_builtin_rig()


@pytest.fixture(scope="module")
def track(rig):
    from torchface.synthetic import synthesize_landmarks

    T = 200
    t = np.arange(T) / 30.0
    W = np.zeros((T, rig.num_shapes))
    W[:, 2] = 0.5 + 0.5 * np.sin(t)
    pose = np.zeros((T, 6))
    pose[:, 0] = 0.3 * np.sin(0.7 * t)
    pose[:, 5] = -55.0
    lt = synthesize_landmarks(rig, W, pose, image_size=(640, 480), noise_px=0.5, seed=1)
    lt.valid[[5, 50, 51]] = False
    return lt


def test_glb_stream_is_byte_identical(rig, tmp_path):
    from torchface.export.gltf import write_animation_glb
    from torchface.export.gltf_stream import write_animation_glb_stream

    rng = np.random.default_rng(0)
    T = 333
    W = rng.random((T, rig.num_shapes))
    P = rng.normal(size=(T, 6))
    t = np.arange(T) / 25.0
    a = write_animation_glb(tmp_path / "a.glb", rig, W, pose=P, fps=25, times=t, yfov=0.6)

    def blocks():
        for i in range(0, T, 41):
            yield t[i:i + 41], W[i:i + 41], P[i:i + 41]

    b = write_animation_glb_stream(tmp_path / "b.glb", rig, blocks, fps=25, yfov=0.6)
    assert a.read_bytes() == b.read_bytes()
    W[7, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        write_animation_glb_stream(tmp_path / "c.glb", rig, blocks, fps=25)


def test_weights_csv_blocks_and_resume(rig, tmp_path):
    path = tmp_path / "w.csv"
    T = 50
    rng = np.random.default_rng(1)
    with WeightsCSVWriter(path, rig.names) as w:
        w.write(np.arange(T), np.arange(T) / 30, np.ones(T, bool), rng.normal(size=(T, 6)),
                rng.random((T, rig.num_shapes)))
    whole = read_weights_csv(path)
    parts = list(iter_weights_csv(path, rows=7))
    assert len(parts) == 8
    for k in ("frame", "time_s", "pose", "weights", "face_found"):
        np.testing.assert_array_equal(np.concatenate([p[k] for p in parts]), whole[k])
    # a torn last row is dropped on resume, the next frame is the first missing one
    text = path.read_text()
    path.write_text(text[: -40])
    w = WeightsCSVWriter(path, rig.names, resume=True)
    w.close()
    assert w.next_frame == T - 1
    assert len(read_weights_csv(path)["frame"]) == T - 1


def _same(stream, ref):
    np.testing.assert_array_equal(stream.valid, ref.valid & np.isfinite(ref.landmarks).all((1, 2)))
    got = {i: p for i, _, p in stream.iter_points()}
    assert sorted(got) == list(range(len(ref)))
    for i in range(len(ref)):
        if stream.valid[i]:
            np.testing.assert_allclose(got[i], ref.landmarks[i], atol=1e-3)
        else:
            assert got[i] is None
    # from a later frame on (--resume)
    assert [i for i, _, _ in stream.iter_points(150)] == list(range(150, len(ref)))


def test_stream_matches_read_landmarks(track, tmp_path):
    from torchface.video import read_landmarks, write_landmarks
    from torchface.video.landmarks.file_stream import open_landmark_stream

    npz = write_landmarks(tmp_path / "t.npz", track)
    s = open_landmark_stream(npz)
    assert (s.scheme, s.image_size, len(s)) == ("ibug68", (640, 480), 200)
    _same(s, read_landmarks(npz))
    csv = write_landmarks(tmp_path / "t.csv", track)
    with pytest.raises(ValueError, match="--image-size"):
        open_landmark_stream(csv)
    s = open_landmark_stream(csv, image_size=(640, 480))
    ref = read_landmarks(csv, image_size=(640, 480))
    assert abs(s.fps - ref.fps) < 1e-6
    _same(s, ref)


def test_stream_refuses_damaged_files(track, tmp_path):
    from torchface.video.landmarks.file_stream import open_landmark_stream

    lm = track.landmarks
    # a landmarks member whose declared shape is larger than what it holds
    good = tmp_path / "g.npz"
    np.savez(good, landmarks=lm, scheme="ibug68", fps=30.0, image_size=np.array([640, 480]))
    bad = tmp_path / "b.npz"
    with zipfile.ZipFile(good) as zi, zipfile.ZipFile(bad, "w") as zo:
        for item in zi.infolist():
            data = zi.read(item)
            if item.filename == "landmarks.npy":
                data = data.replace(b"(200, 68, 2)", b"(900, 68, 2)")
            zo.writestr(item, data)
    with pytest.raises(ValueError, match="declares shape"):
        open_landmark_stream(bad)
    obj = tmp_path / "o.npz"
    np.savez(obj, landmarks=lm, scheme=np.array(["ibug68"], dtype=object), fps=30.0,
             image_size=np.array([640, 480]))
    with pytest.raises(ValueError, match="Python objects"):
        open_landmark_stream(obj)
    (tmp_path / "junk.npz").write_bytes(b"PK\x03\x04 not really")
    with pytest.raises(ValueError, match="junk.npz"):
        open_landmark_stream(tmp_path / "junk.npz")
    empty = tmp_path / "e.npz"
    np.savez(empty, landmarks=np.zeros((0, 68, 2)), scheme="ibug68", image_size=[640, 480])
    with pytest.raises(ValueError, match="no frames"):
        open_landmark_stream(empty)


def test_envelope_keeps_peaks():
    from torchface.jobs.exports import envelope

    T, N = 10_001, 3
    rng = np.random.default_rng(2)
    w = rng.random((T, N))
    w[1234, 1] = 5.0
    frames = np.arange(T)
    blocks = [{"frame": frames[i:i + 999], "time_s": frames[i:i + 999] / 30.0,
               "weights": w[i:i + 999], "face_found": frames[i:i + 999] != 77}
              for i in range(0, T, 999)]
    t, e, f = envelope(iter(blocks), T, 400)
    assert len(t) <= 400 and np.all(np.diff(t) > 0)
    np.testing.assert_allclose(e.max(0), w.max(0))
    np.testing.assert_allclose(e.min(0), w.min(0))
    assert (~f).sum() == 2  # the bucket with frame 77, drawn by its two points
