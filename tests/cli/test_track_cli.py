"""``torchface track`` end to end: landmark files (known truth), resume, bad input, real video."""

from __future__ import annotations

import numpy as np
import pytest

from tests.video.test_sequence import truth_curves  # noqa: E402
from torchface.cli import main

ICT = ["--rig"]


@pytest.fixture(scope="module")
def landmark_file(ict_rig, tmp_path_factory):
    from torchface.synthetic import synthesize_landmarks
    from torchface.video import write_landmarks

    W, pose = truth_curves(ict_rig, T=90)
    lt = synthesize_landmarks(ict_rig, W, pose, noise_px=1.5, seed=3)
    return W, write_landmarks(tmp_path_factory.mktemp("lm") / "face.npz", lt)


def _run(capsys, *argv):
    code = main(["track", *map(str, argv)])
    cap = capsys.readouterr()
    return code, cap.out, cap.err


@pytest.mark.slow
def test_track_landmark_file_outputs(tmp_path, capsys, ict_rig, ict_face_path, landmark_file):
    pygltflib = pytest.importorskip("pygltflib")
    from torchface.export.csv import read_weights_csv

    W, path = landmark_file
    out = tmp_path / "out"
    code, stdout, err = _run(capsys, path, "--rig", ict_face_path, "--out", out, "--chunk", 32,
                             "--no-preview")
    assert code == 0, err
    for name in ("weights.csv", "live_link.csv", "animation.glb", "curves.png",
                 "track_state.npz"):
        assert (out / name).is_file(), name
    data = read_weights_csv(out / "weights.csv")
    np.testing.assert_array_equal(data["frame"], np.arange(90))
    assert data["names"] == ict_rig.names and data["face_found"].all()
    act = W.max(0) > 0
    assert np.abs(data["weights"] - W)[:, act].mean() < 0.1
    gl = pygltflib.GLTF2().load(str(out / "animation.glb"))
    assert len(gl.meshes[0].primitives[0].targets) == ict_rig.num_shapes
    assert gl.accessors[gl.animations[0].samplers[0].input].count == 90
    assert "tracked 90 frames" in stdout


def test_track_preview(tmp_path, capsys, ict_rig, ict_face_path):
    cv2 = pytest.importorskip("cv2")
    from torchface.synthetic import synthesize_landmarks
    from torchface.video import write_landmarks

    W, pose = truth_curves(ict_rig, T=8)
    lt = synthesize_landmarks(ict_rig, W, pose, image_size=(320, 240), focal=320.0, seed=4)
    lt.valid[5] = False
    path = write_landmarks(tmp_path / "short.npz", lt)
    out = tmp_path / "out"
    code, _, err = _run(capsys, path, "--rig", ict_face_path, "--out", out, "--focal", 320)
    assert code == 0, err
    cap = cv2.VideoCapture(str(out / "preview.mp4"))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 8
    ok, frame = cap.read()
    assert ok and frame.shape == (240, 320 + 240, 3)


@pytest.mark.slow
def test_track_resume_no_duplicates_or_gaps(tmp_path, capsys, ict_face_path, landmark_file):
    from torchface.export.csv import read_weights_csv

    _, path = landmark_file
    out = tmp_path / "out"
    args = [path, "--rig", ict_face_path, "--out", out, "--no-preview", "--chunk", 16]
    assert _run(capsys, *args)[0] == 0
    full = read_weights_csv(out / "weights.csv")
    # an interrupted run: 37 whole rows and a torn one
    lines = (out / "weights.csv").read_text().splitlines(keepends=True)
    (out / "weights.csv").write_text("".join(lines[:38]) + lines[38][:25])
    code, _, err = _run(capsys, *args, "--resume")
    assert code == 0, err
    again = read_weights_csv(out / "weights.csv")
    np.testing.assert_array_equal(again["frame"], np.arange(90))
    np.testing.assert_allclose(again["weights"], full["weights"], atol=2e-3)
    # killed at a chunk boundary (rows 0..47 whole, as kill -9 between chunks leaves them):
    # the resumed run re-solves the smoother's margin before frame 48 from a cold start where
    # the whole run had a warm one, so its Gauss-Newton fit ends a few digits apart; the
    # stated tolerance (docs/cli.md): weights within 1e-5, pose within 1e-3 (radians, rig
    # units), frames before the cut untouched
    (out / "weights.csv").write_text("".join(lines[:49]))
    assert _run(capsys, *args, "--resume")[0] == 0
    cut = read_weights_csv(out / "weights.csv")
    np.testing.assert_array_equal(cut["weights"][:48], full["weights"][:48])
    np.testing.assert_allclose(cut["weights"], full["weights"], rtol=0, atol=1e-5)
    np.testing.assert_allclose(cut["pose"], full["pose"], rtol=0, atol=1e-3)
    # resuming a finished run changes nothing
    assert _run(capsys, *args, "--resume")[0] == 0
    np.testing.assert_array_equal(read_weights_csv(out / "weights.csv")["frame"], np.arange(90))
    # other settings: refused
    code, _, err = _run(capsys, *args, "--resume", "--smooth", "3")
    assert code == 2 and "other settings" in err


def test_track_bad_input(tmp_path, capsys, ict_face_path, ict_rig):
    out = tmp_path / "out"
    bad = tmp_path / "broken.mp4"
    bad.write_bytes(b"this is not a video" * 100)
    empty = tmp_path / "empty"
    empty.mkdir()
    wrong = tmp_path / "wrong.npz"
    np.savez(wrong, landmarks=np.zeros((5, 10, 2)), scheme="ibug68", fps=30.0,
             image_size=np.array([640, 480]))
    scheme = tmp_path / "scheme.npz"
    np.savez(scheme, landmarks=np.zeros((5, 68, 2)), scheme="dlib5", fps=30.0,
             image_size=np.array([640, 480]))
    for source in (bad, empty, wrong, scheme, tmp_path / "missing.mp4"):
        code, _, err = _run(capsys, source, "--rig", ict_face_path, "--out", out,
                            "--no-preview")
        assert code == 2, (source, err)
        assert err.startswith("torchface track: error:") and err.count("\n") == 1, err
        assert "Traceback" not in err
    # a rig without the landmarks the scheme needs
    from torchface.core.rig import BlendshapeRig
    from torchface.io.rigs import save_rig

    bare = tmp_path / "bare.npz"
    save_rig(BlendshapeRig(ict_rig.neutral, ict_rig.deltas[:4], ict_rig.faces,
                           ict_rig.names[:4]), bare)
    lm = tmp_path / "ok.npz"
    np.savez(lm, landmarks=np.random.default_rng(0).random((5, 68, 2)) * 100, scheme="ibug68",
             fps=30.0, image_size=np.array([640, 480]))
    code, _, err = _run(capsys, lm, "--rig", bare, "--drive", "direct", "--out", out,
                        "--no-preview")
    assert code == 2 and "ibug68" in err and err.count("\n") == 1


def _need_models():
    from torchface.video import models_installed

    if not models_installed():
        pytest.skip("face models not installed (run `torchface models install`)")


@pytest.mark.slow
def test_track_real_video(tmp_path, capsys, feat_media, ict_face_path):
    _need_models()
    from torchface.export.csv import read_weights_csv

    out = tmp_path / "single"
    code, _, err = _run(capsys, feat_media / "single_face.mp4", "--rig", ict_face_path, "--out",
                        out, "--no-preview")
    assert code == 0, err
    data = read_weights_csv(out / "weights.csv")
    np.testing.assert_array_equal(data["frame"], np.arange(len(data["frame"])))
    assert len(data["frame"]) >= 70 and data["face_found"].mean() >= 0.95
    assert np.isfinite(data["weights"]).all() and np.isfinite(data["pose"]).all()


@pytest.mark.slow
def test_track_video_without_face(tmp_path, capsys, feat_media, ict_face_path):
    _need_models()
    from torchface.export.csv import read_weights_csv

    out = tmp_path / "noface"
    code, _, err = _run(capsys, feat_media / "no_face.mp4", "--rig", ict_face_path, "--out", out,
                        "--no-preview")
    assert code == 0 and "no face" in err
    data = read_weights_csv(out / "weights.csv")
    assert len(data["frame"]) > 0 and not data["face_found"].any()
    assert (data["weights"] == 0).all()


@pytest.mark.slow
def test_track_face_then_no_face(tmp_path, capsys, feat_media, ict_face_path):
    """``face_noface.mov``: the talking man of ``single_face.mp4`` (72 frames), then none."""
    _need_models()
    from torchface.export.csv import read_weights_csv

    out = tmp_path / "fn"
    code, _, err = _run(capsys, feat_media / "face_noface.mov", "--rig", ict_face_path, "--out",
                        out, "--no-preview")
    assert code == 0, err
    data = read_weights_csv(out / "weights.csv")
    found = data["face_found"]
    assert found[:70].mean() >= 0.95 and not found[75:].any()
    # weights are held after the face leaves, not invented
    last = np.flatnonzero(found)[-1]
    assert np.allclose(data["weights"][last + 1:], data["weights"][last], atol=1e-5)


def test_fit_choices_are_the_solvers():
    from torchface.cli import build_parser
    from torchface.video.fitting.solver import FITS

    for fit in FITS:
        assert build_parser().parse_args(["track", "x.npz", "--out", "o", "--fit", fit]).fit == fit
    with pytest.raises(SystemExit):
        build_parser().parse_args(["track", "x.npz", "--out", "o", "--fit", "newton"])
