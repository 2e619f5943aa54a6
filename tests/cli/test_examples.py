"""The examples run on small inputs."""

from __future__ import annotations

import runpy
import sys
from pathlib import Path

import pytest

EX = Path(__file__).resolve().parents[2] / "examples"


def _run(name, argv, capsys):
    old = sys.argv
    sys.argv = [str(EX / name), *argv]
    try:
        with pytest.raises(SystemExit) as e:
            runpy.run_path(str(EX / name), run_name="__main__")
    finally:
        sys.argv = old
    assert e.value.code == 0
    return capsys.readouterr().out


@pytest.mark.slow
def test_torch_pipeline(capsys):
    """It reaches its own target: the true rotation and weights, to about 0.01."""
    import re

    out = _run("torch_pipeline.py", [], capsys)
    m = re.search(r"AU12L ([\d.]+) \(0.8\), AU26 ([\d.]+) \(0.5\), largest other ([\d.]+)", out)
    assert m, out
    au12, au26, other = map(float, m.groups())
    assert abs(au12 - 0.8) <= 0.02 and abs(au26 - 0.5) <= 0.02 and other <= 0.03
    rot = re.search(r"rotation \[\s*([-\d.]+)\s+([-\d.]+)\s+([-\d.]+)\s*\]", out)
    assert abs(float(rot.group(2)) - 0.2) <= 0.005
    assert "fit_weights AU12L 0.80" in out


def test_sketch_to_expression_builtin(tmp_path, capsys):
    out = _run("sketch_to_expression.py", ["--self-test", "--out", str(tmp_path / "o.obj")],
               capsys)
    assert "self-test sketch: AU12L 0.7, AU25 0.4" in out
    assert "suggested gamma" in out and (tmp_path / "o.obj").exists()
    # the two shapes of the sketch lead the result
    lines = [ln.split() for ln in out.splitlines() if ln.startswith("  ")]
    assert {lines[0][0], lines[1][0]} == {"AU12L", "AU25"}
    # a sketch file: the result is optimized.obj next to it (as `torchface fit` names it)
    import shutil

    sketch = tmp_path / "mine.obj"
    shutil.copy(tmp_path / "o.obj", sketch)
    out = _run("sketch_to_expression.py", [str(sketch)], capsys)
    assert (tmp_path / "optimized.obj").exists() and "optimized.obj" in out


@pytest.mark.slow
def test_sketch_to_expression_ict_folder(ict_mini_path, tmp_path, capsys):
    out = _run("sketch_to_expression.py", ["--rig", str(ict_mini_path), "--landmarks",
                                           "--expressions", "jawOpen", "mouthSmile_L",
                                           "eyeBlink_R", "--out", str(tmp_path / "o.obj")], capsys)
    assert "suggested gamma" in out


@pytest.mark.slow
def test_video_to_avatar_real_video(feat_media, tmp_path, capsys):
    from torchface.video.landmarks.models import models_installed

    if not models_installed():
        pytest.skip("face models not installed: run `torchface models install`")
    import numpy as np
    import pygltflib

    from torchface.export.csv import read_weights_csv

    out = _run("video_to_avatar.py", [str(feat_media / "single_face.mp4"), "--rig", "builtin",
                                      "--out", str(tmp_path), "--max-frames", "24"], capsys)
    assert "animation.glb" in out and "weights.csv" in out
    data = read_weights_csv(tmp_path / "weights.csv")
    assert data["frame"].tolist() == list(range(24)) and data["face_found"].all()
    assert np.isfinite(data["weights"]).all() and np.isfinite(data["pose"]).all()
    gltf = pygltflib.GLTF2().load(str(tmp_path / "animation.glb"))
    prim = gltf.meshes[0].primitives[0]
    assert len(prim.targets) == len(data["names"]) >= 30
    assert gltf.meshes[0].extras["targetNames"] == data["names"]
    assert gltf.accessors[gltf.animations[0].samplers[0].input].count == 24
    assert (tmp_path / "curves.png").stat().st_size > 0
    # the person breaks into a broad smile from about frame 15: the lip corner pullers follow
    w = data["weights"][:, [data["names"].index("AU12L"), data["names"].index("AU12R")]]
    assert w[-4:].mean() > 0.3 > w[:8].mean()


@pytest.mark.slow
def test_check_avatar_export(tmp_path, capsys):
    """A tracked avatar loads back as the guide for Blender and Unreal says."""
    import numpy as np

    from torchface.builtin import load_builtin_rig
    from torchface.cli import main
    from torchface.synthetic import synthesize_landmarks
    from torchface.video import write_landmarks

    rig = load_builtin_rig()
    T = 30
    w = np.zeros((T, rig.num_shapes))
    w[:, rig.index("AU12L")] = np.linspace(0, 0.9, T)
    pose = np.tile([0.0, 0.1, 0.0, 0.0, 0.0, -45.0], (T, 1))
    lt = synthesize_landmarks(rig, w, pose, image_size=(320, 240), noise_px=0.3, seed=2)
    out = tmp_path / "o"
    assert main(["track", str(write_landmarks(tmp_path / "lm.npz", lt)), "--rig", "builtin",
                 "--drive", "direct", "--out", str(out), "--no-preview"]) == 0
    capsys.readouterr()
    text = _run("check_avatar_export.py", [str(out)], capsys)
    assert f"{rig.num_shapes} morph targets (AU1L" in text
    assert "channels rotation, translation, weights, 30 frames" in text
    assert "live_link.csv: 30 frames" in text and text.rstrip().endswith("ok")
    (out / "animation.glb").unlink()
    with pytest.raises(SystemExit) as e:
        old = sys.argv
        sys.argv = ["check_avatar_export.py", str(out)]
        try:
            runpy.run_path(str(EX / "check_avatar_export.py"), run_name="__main__")
        finally:
            sys.argv = old
    assert e.value.code == 1
