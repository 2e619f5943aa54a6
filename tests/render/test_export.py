"""Exporters of tracking: weights.csv (with resume), Live Link CSV, glTF animation, preview."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from torchface.export.csv import (
    ARKIT_NAMES,
    WeightsCSVWriter,
    arkit_mapping,
    read_weights_csv,
    write_live_link_csv,
)


def _rows(start, n, N, seed=0):
    g = np.random.default_rng(seed + start)
    frames = np.arange(start, start + n)
    return (frames, frames / 30.0, g.random(n) > 0.2, g.standard_normal((n, 6)),
            g.random((n, N)))


def test_weights_csv_round_trip_and_resume(tmp_path):
    names = ["a", "b", "c"]
    path = tmp_path / "weights.csv"
    with WeightsCSVWriter(path, names) as w:
        assert w.next_frame == 0
        w.write(*_rows(0, 10, 3))
        w.write(*_rows(10, 5, 3))
    data = read_weights_csv(path)
    np.testing.assert_array_equal(data["frame"], np.arange(15))
    assert data["names"] == names and data["weights"].shape == (15, 3)
    np.testing.assert_allclose(data["weights"][:10], _rows(0, 10, 3)[4], atol=1e-5)
    np.testing.assert_array_equal(data["face_found"][:10], _rows(0, 10, 3)[2])
    header = path.read_text().splitlines()[0]
    assert header == "frame,time_s,face_found,rx,ry,rz,tx,ty,tz,a,b,c"

    # a run killed mid-write leaves a torn line: resume drops it and continues after row 14
    with open(path, "a") as f:
        f.write("15,0.5,1,0.1,0.2")
    with WeightsCSVWriter(path, names, resume=True) as w:
        assert w.next_frame == 15
        with pytest.raises(ValueError, match="continue at frame 15"):
            w.write(*_rows(17, 2, 3))  # a gap
        with pytest.raises(ValueError, match="continue at frame 15"):
            w.write(*_rows(14, 2, 3))  # a duplicate
        w.write(*_rows(15, 5, 3))
    data = read_weights_csv(path)
    np.testing.assert_array_equal(data["frame"], np.arange(20))
    # another rig's columns: no resume
    with pytest.raises(ValueError, match="columns"):
        WeightsCSVWriter(path, ["x", "y"], resume=True)


def test_arkit_mapping_and_live_link(tmp_path, ict_rig):
    m = arkit_mapping(ict_rig.names)
    assert m is not None
    assert m["EyeBlinkLeft"] == [ict_rig.index("eyeBlink_L")]
    assert sorted(m["BrowInnerUp"]) == sorted([ict_rig.index("browInnerUp_L"),
                                               ict_rig.index("browInnerUp_R")])
    assert arkit_mapping(["smile", "frown", "blink"]) is None
    T = 12
    w = np.zeros((T, ict_rig.num_shapes))
    w[:, ict_rig.index("jawOpen")] = np.linspace(0, 1, T)
    w[:, ict_rig.index("browInnerUp_L")] = 0.4
    w[:, ict_rig.index("browInnerUp_R")] = 0.2
    pose = np.zeros((T, 6))
    pose[:, 1] = 0.3  # yaw about y
    path = tmp_path / "ll.csv"
    assert write_live_link_csv(path, ict_rig.names, np.arange(T) / 30, w, pose, 30.0)
    lines = path.read_text().splitlines()
    header = lines[0].split(",")
    assert header[:2] == ["Timecode", "BlendShapeCount"] and len(header) == 2 + 61
    assert header[2:54] == list(ARKIT_NAMES) and header[54:57] == ["HeadYaw", "HeadPitch",
                                                                  "HeadRoll"]
    row = lines[-1].split(",")
    assert row[0] == "00:00:00:11.000" and row[1] == "61"
    vals = dict(zip(header[2:], map(float, row[2:]), strict=True))
    assert vals["JawOpen"] == pytest.approx(1.0) and vals["BrowInnerUp"] == pytest.approx(0.3)
    assert vals["HeadYaw"] == pytest.approx(0.3, abs=1e-6) and vals["TongueOut"] == 0
    assert not write_live_link_csv(tmp_path / "no.csv", ["a", "b"], [0.0], [[0, 0]],
                                   np.zeros((1, 6)), 30.0)


def test_live_link_gaze_and_rounding(tmp_path, ict_rig):
    """Eye yaw/pitch from the eye-look shapes; no round-off dust like 2.93e-33 in the CSV."""
    import math

    T = 3
    w = np.zeros((T, ict_rig.num_shapes))
    w[0, ict_rig.index("eyeLookOut_L")] = 1.0  # left eye to the subject's left
    w[0, ict_rig.index("eyeLookIn_R")] = 1.0  # right eye too
    w[1, ict_rig.index("eyeLookDown_L")] = 0.5
    w[1, ict_rig.index("eyeLookDown_R")] = 0.5
    w[2, ict_rig.index("jawOpen")] = 2.93e-33
    path = tmp_path / "ll.csv"
    assert write_live_link_csv(path, ict_rig.names, np.arange(T) / 30, w, np.zeros((T, 6)), 30)
    text = path.read_text()
    assert "e-" not in text
    lines = text.splitlines()
    header = lines[0].split(",")
    rows = [dict(zip(header[2:], map(float, r.split(",")[2:]), strict=True)) for r in lines[1:]]
    full = math.radians(30)
    assert rows[0]["LeftEyeYaw"] == pytest.approx(full, abs=1e-5)
    assert rows[0]["RightEyeYaw"] == pytest.approx(full, abs=1e-5)
    assert rows[1]["LeftEyePitch"] == pytest.approx(full / 2, abs=1e-5)
    assert rows[1]["LeftEyeYaw"] == 0 and rows[2]["JawOpen"] == 0


def test_glb_read_back(tmp_path, ict_rig):
    pygltflib = pytest.importorskip("pygltflib")
    from torchface.export.gltf import write_animation_glb

    rig = ict_rig.subset(torch.arange(2000))
    T = 9
    g = np.random.default_rng(0)
    w = g.random((T, rig.num_shapes)).astype(np.float32)
    pose = np.zeros((T, 6))
    pose[:, 0] = np.linspace(0, 0.4, T)
    pose[:, 5] = -60.0
    path = write_animation_glb(tmp_path / "a.glb", rig, w, pose=pose, fps=30.0)
    gl = pygltflib.GLTF2().load(str(path))
    blob = gl.binary_blob()

    def read(idx, dtype, width):
        acc = gl.accessors[idx]
        view = gl.bufferViews[acc.bufferView]
        n = acc.count * width
        return np.frombuffer(blob, dtype, n, view.byteOffset + (acc.byteOffset or 0)).reshape(
            acc.count, width)

    mesh = gl.meshes[0]
    prim = mesh.primitives[0]
    assert len(prim.targets) == rig.num_shapes
    assert mesh.extras["targetNames"] == rig.names
    pos = read(prim.attributes.POSITION, np.float32, 3)
    np.testing.assert_allclose(pos, rig.neutral.numpy() * 0.01, atol=1e-6)  # cm -> m
    d0 = read(prim.targets[26]["POSITION"], np.float32, 3)
    np.testing.assert_allclose(d0, rig.deltas[26].numpy() * 0.01, atol=1e-6)
    idx = read(prim.indices, np.uint32, 1).reshape(-1, 3)
    np.testing.assert_array_equal(idx, rig.faces.numpy())
    anim = gl.animations[0]
    paths = {c.target.path for c in anim.channels}
    assert paths == {"weights", "rotation", "translation"}
    wch = next(c for c in anim.channels if c.target.path == "weights")
    sampler = anim.samplers[wch.sampler]
    times = read(sampler.input, np.float32, 1).ravel()
    np.testing.assert_allclose(times, np.arange(T) / 30.0, atol=1e-6)
    np.testing.assert_allclose(read(sampler.output, np.float32, 1).reshape(T, -1), w, atol=1e-7)
    rch = next(c for c in anim.channels if c.target.path == "rotation")
    quat = read(anim.samplers[rch.sampler].output, np.float32, 4)
    np.testing.assert_allclose(quat[-1], [np.sin(0.2), 0, 0, np.cos(0.2)], atol=1e-6)
    tch = next(c for c in anim.channels if c.target.path == "translation")
    np.testing.assert_allclose(read(anim.samplers[tch.sampler].output, np.float32, 3)[:, 2],
                               -0.6, atol=1e-6)
    assert gl.cameras[0].type == "perspective"
    with pytest.raises(ValueError):
        write_animation_glb(tmp_path / "b.glb", rig, w[:, :3], fps=30.0)


def test_curves_and_preview(tmp_path, ict_rig):
    cv2 = pytest.importorskip("cv2")
    from torchface.export.video import main_shapes, write_curves_png, write_preview
    from torchface.geometry.camera import camera_matrix, project

    T = 4
    w = np.zeros((T, ict_rig.num_shapes))
    w[:, ict_rig.index("jawOpen")] = np.linspace(0, 0.8, T)
    found = np.array([True, True, False, True])
    assert main_shapes(w, ict_rig.names, top=3)[0] == ict_rig.index("jawOpen")
    png = write_curves_png(tmp_path / "c.png", w, ict_rig.names, np.arange(T) / 30, found)
    assert cv2.imread(str(png)) is not None
    pose = np.tile([0, 0, 0, 0, 0, -60.0], (T, 1))
    K = camera_matrix((320, 240), dtype=torch.float64)
    ids = ict_rig.landmarks["ibug68"]
    lm = project(ict_rig.neutral[ids].double(), torch.from_numpy(pose), K).numpy()
    out = write_preview(tmp_path / "p.mp4", ict_rig, w, pose, K, (320, 240), fps=10.0,
                        face_found=found, landmarks=lm, fitted=lm)
    cap = cv2.VideoCapture(str(out))
    n = 0
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        n += 1
        assert frame.shape == (240, 320 + 240, 3)
    assert n == T


def test_live_link_from_a_facs_rig(tmp_path):
    """The built-in rig's Action Units become ARKit curves (AU45 -> eyeBlink, AU26 -> jawOpen)."""
    from torchface.builtin import load_builtin_rig

    rig = load_builtin_rig()
    w = np.zeros((2, rig.num_shapes))
    w[1, rig.index("AU45L")] = 1.0
    w[1, rig.index("AU26")] = 0.6  # jawOpen is the mean of Jaw Drop and Mouth Stretch
    w[1, rig.index("AU27")] = 0.6
    path = tmp_path / "ll.csv"
    assert write_live_link_csv(path, rig.names, [0.0, 1 / 30], w, np.zeros((2, 6)), 30.0)
    header, _, row = path.read_text().splitlines()
    vals = dict(zip(header.split(",")[2:], map(float, row.split(",")[2:]), strict=True))
    assert vals["EyeBlinkLeft"] == pytest.approx(1.0) and vals["EyeBlinkRight"] == 0
    assert vals["JawOpen"] == pytest.approx(0.6, abs=1e-6)
