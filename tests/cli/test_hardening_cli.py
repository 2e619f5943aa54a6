"""Hardening of the command line: bad numbers in every numeric option of every command, OS
errors, the output-folder lock (two runs, one folder), ``--resume`` of another source, rig or
options, edited or damaged state, and no traceback without ``--debug``.

The runs use the built-in rig (no test data needed) and landmark tracks made from it with
known truth (:func:`torchface.synthetic.synthesize_landmarks`).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from torchface.cli import build_parser, main
from torchface.cli._safety import number
from torchface.jobs.outputs import LOCK_NAME

ROOT = Path(__file__).resolve().parents[2]


# --------------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------------
def _run(capsys, *argv):
    try:
        code = main([str(a) for a in argv])
    except SystemExit as exc:  # argparse
        code = exc.code
    cap = capsys.readouterr()
    return code, cap.out, cap.err


def _one_line_error(err: str, command: str):
    assert err.startswith(f"torchface {command}: error:"), err
    assert err.count("\n") == 1, err
    assert "Traceback" not in err


def _cli(*argv, **kw):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.Popen([sys.executable, "-m", "torchface", *map(str, argv)], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


@pytest.fixture(scope="module")
def rig():
    from torchface.builtin import load_builtin_rig

    return load_builtin_rig()


def _track_file(rig, path, T, seed=0, amplitude=0.5):
    from torchface.synthetic import synthesize_landmarks
    from torchface.video import write_landmarks

    t = np.arange(T) / 30.0
    W = np.zeros((T, rig.num_shapes))
    for j in range(5):
        W[:, 3 * j] = amplitude * (0.5 + 0.5 * np.sin(t * (0.7 + 0.3 * j) + seed))
    pose = np.zeros((T, 6))
    pose[:, 1] = 0.2 * np.sin(0.5 * t)
    pose[:, 5] = -55.0
    lt = synthesize_landmarks(rig, W, pose, image_size=(640, 480), noise_px=0.3, seed=seed)
    return write_landmarks(path, lt)


@pytest.fixture(scope="module")
def short_track(rig, tmp_path_factory):
    return _track_file(rig, tmp_path_factory.mktemp("lm") / "short.npz", 60)


@pytest.fixture(scope="module")
def sketch_obj(rig, tmp_path_factory):
    import torch

    from torchface.io.obj import write_obj

    w = torch.zeros(rig.num_shapes)
    w[rig.index("AU12L")], w[rig.index("AU26")] = 0.7, 0.4
    path = tmp_path_factory.mktemp("sketch") / "smile.obj"
    write_obj(path, rig(w), rig.faces)
    return path


# --------------------------------------------------------------------------------------------
# numbers at the door
# --------------------------------------------------------------------------------------------
def _numeric_options():
    """(command path, option, number type) for every numeric option of every command."""
    found = []

    def walk(parser, path):
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                for name, sub in action.choices.items():
                    walk(sub, [*path, name])
            elif action.option_strings and isinstance(action.type, number):
                found.append((tuple(path), action.option_strings[-1], action.type))
            elif action.option_strings and action.type in (int, float):
                found.append((tuple(path), action.option_strings[-1], action.type))
    walk(build_parser(), [])
    return found


NUMERIC = _numeric_options()


def _bad_values(t):
    if not isinstance(t, number):  # a bare int: only what int() refuses
        return ["nan", "1.5", "abc"]
    vals = ["nan", "inf", "-inf", "abc", ""]
    if t.kind is int:
        vals.append("1.5")
    if t.min is not None:
        vals.append(repr(t.min) if t.min_open else repr(t.min - 1))
    if t.max is not None:
        vals.append(repr(t.max * 10 + 1))
    return vals


CASES = [(cmd, opt, v) for cmd, opt, t in NUMERIC for v in _bad_values(t)]


def test_every_numeric_option_is_checked():
    # every float option refuses NaN/Inf at the door (argparse type), every command is covered
    assert {c[0][0] for c in NUMERIC} >= {"fit", "track", "demo"}
    assert all(isinstance(t, number) for _, _, t in NUMERIC if t is not int), NUMERIC
    # the options that must not be negative say so
    bounds = {(c[0], o): t for c, o, t in NUMERIC}
    for key in [("fit", "--lam"), ("fit", "--gamma"), ("fit", "--alpha"), ("fit", "--top"),
                ("track", "--smooth"), ("track", "--lam"), ("track", "--gamma"),
                ("track", "--focal"), ("track", "--chunk"), ("track", "--iterations"),
                ("track", "--neutral-frame"), ("demo", "--size"), ("demo", "--frames"),
                ("demo", "--seed")]:
        assert bounds[key].min is not None and bounds[key].min >= 0, key


@pytest.mark.parametrize("cmd,opt,value", CASES,
                         ids=[f"{' '.join(c)} {o} {v}" for c, o, v in CASES])
def test_bad_number_is_one_line(capsys, cmd, opt, value):
    code, out, err = _run(capsys, *cmd, f"{opt}={value}")
    assert code == 2, (out, err)
    assert err.startswith(f"torchface {' '.join(cmd)}: error: argument {opt}"), err
    assert err.count("\n") == 1 and "Traceback" not in err, err


BAD_GAMMAS = ["nan", "inf", "0:nan:1", "0:inf:1", "0:1e5:1", "0:1:0", "5:1:1", "-1", "1e300",
              "1,nan", "", "a:b:c", ",".join(["1"] * 2000)]


@pytest.mark.parametrize("text", BAD_GAMMAS)
def test_bad_gammas(capsys, tmp_path, sketch_obj, text):
    code, _, err = _run(capsys, "fit", "--rig", "builtin", "--sketch", sketch_obj,
                        "--out", tmp_path / "o", f"--gammas={text}")
    assert code == 2
    _one_line_error(err, "fit")
    assert "--gammas" in err
    assert not (tmp_path / "o").exists()  # refused before anything was made


@pytest.mark.parametrize("text", ["0x480", "640", "abc", "640x480x3", "99999999x2", "-640x480"])
def test_bad_image_size(capsys, tmp_path, short_track, text):
    code, _, err = _run(capsys, "track", short_track, "--out", tmp_path / "o",
                        f"--image-size={text}")
    assert code == 2 and "--image-size" in err and err.count("\n") == 1


def test_lower_above_upper(capsys, tmp_path, sketch_obj):
    code, _, err = _run(capsys, "fit", "--rig", "builtin", "--sketch", sketch_obj, "--out",
                        tmp_path / "o", "--lower", "1", "--upper", "0")
    assert code == 2 and "--lower" in err
    _one_line_error(err, "fit")


def test_fit_top_zero_and_finite_json(capsys, tmp_path, sketch_obj):
    out = tmp_path / "o"
    code, stdout, err = _run(capsys, "fit", "--rig", "builtin", "--sketch", sketch_obj, "--out",
                             out, "--gammas", "0:4:2", "--top", "0")
    assert code == 0, err
    assert "weights are ~0" not in stdout and "shape" not in stdout
    json.loads((out / "result.json").read_text())  # strict JSON (no NaN)
    assert not list(out.glob(".*"))  # no temporary or lock file left


# --------------------------------------------------------------------------------------------
# OS errors, checked before the work
# --------------------------------------------------------------------------------------------
def test_out_is_a_file(capsys, tmp_path, sketch_obj, short_track):
    f = tmp_path / "afile"
    f.write_text("x")
    for argv, cmd in ((["fit", "--rig", "builtin", "--sketch", sketch_obj, "--out", f], "fit"),
                      (["track", short_track, "--out", f], "track"),
                      (["demo", "--out", f], "demo")):
        code, _, err = _run(capsys, *argv)
        assert code == 2, err
        _one_line_error(err, cmd)
        assert "is a file" in err
    assert f.read_text() == "x"


def test_output_file_that_is_a_folder(capsys, tmp_path, sketch_obj, short_track):
    out = tmp_path / "o"
    (out / "weights.csv").mkdir(parents=True)
    code, _, err = _run(capsys, "track", short_track, "--out", out, "--no-preview")
    assert code == 2 and "weights.csv is a folder" in err
    _one_line_error(err, "track")
    (out / "optimized.obj").mkdir()
    code, _, err = _run(capsys, "fit", "--rig", "builtin", "--sketch", sketch_obj, "--out", out)
    assert code == 2 and "optimized.obj is a folder" in err
    assert sorted(p.name for p in out.iterdir()) == ["optimized.obj", "weights.csv"]


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_read_only_out(capsys, tmp_path, sketch_obj):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        code, _, err = _run(capsys, "fit", "--rig", "builtin", "--sketch", sketch_obj, "--out",
                            ro / "x")
        assert code == 2 and "cannot create" in err
        code, _, err = _run(capsys, "fit", "--rig", "builtin", "--sketch", sketch_obj, "--out",
                            ro)
        assert code == 2 and "cannot write" in err
    finally:
        ro.chmod(0o700)


def _limited(limit_bytes):
    import resource

    def set_limit():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails (EFBIG)
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit_bytes, limit_bytes))
    return set_limit


@pytest.mark.slow
def test_full_disk_leaves_no_half_file(tmp_path, sketch_obj, short_track):
    """Writes that fail part-way (a file-size limit stands in for a full disk): one line, exit
    2, and no truncated output (each goes through a temporary file and a rename)."""
    out = tmp_path / "fit"
    p = _cli("fit", "--rig", "builtin", "--sketch", sketch_obj, "--out", out, "--gammas",
             "0:4:2", preexec_fn=_limited(60_000))
    _, err = p.communicate(timeout=300)
    assert p.returncode == 2, err
    assert err.strip().count("\n") == 0 and "torchface fit: error:" in err, err
    assert "File too large" in err
    assert not (out / "optimized.obj").exists()
    assert not [q for q in out.iterdir() if q.name.startswith(".")]
    # the track: weights.csv rows are whole, no derived file is half-written
    out = tmp_path / "track"
    p = _cli("track", short_track, "--out", out, "--no-preview",
             preexec_fn=_limited(150_000))
    _, err = p.communicate(timeout=300)
    assert p.returncode == 2 and "File too large" in err and "Traceback" not in err, err
    last = err.strip().splitlines()[-1]  # the error names the file it could not write
    assert re.match(rf"torchface track: error: {re.escape(str(out))}/\S+: File too large", last)
    assert "tracking: 60 frames in" in err  # the finished stage, then the error
    assert not (out / "animation.glb").exists()
    assert not [q for q in out.iterdir() if q.name.startswith(".")]


def test_missing_or_broken_source_leaves_nothing(capsys, tmp_path):
    out = tmp_path / "o"
    code, _, err = _run(capsys, "track", tmp_path / "nope.mp4", "--out", out)
    assert code == 2 and "nope.mp4" in err
    _one_line_error(err, "track")
    bad = tmp_path / "broken.mp4"
    bad.write_bytes(b"not a video" * 50)
    code, _, err = _run(capsys, "track", bad, "--out", out, "--no-preview")
    assert code == 2
    _one_line_error(err, "track")
    assert not out.exists()


def test_no_traceback_without_debug(capsys, tmp_path, sketch_obj):
    out = tmp_path / "o"
    (out / "result.json").mkdir(parents=True)
    code, _, err = _run(capsys, "fit", "--rig", "builtin", "--sketch", sketch_obj, "--out", out)
    assert code == 2 and "Traceback" not in err
    # --debug: the exception itself comes through (a traceback at the top level)
    with pytest.raises(Exception):  # noqa: B017 - any exception, not a one-liner
        main(["--debug", "fit", "--rig", "builtin", "--sketch", str(sketch_obj), "--out",
              str(out)])
    with pytest.raises(Exception):  # noqa: B017
        main(["fit", "--rig", "builtin", "--sketch", str(sketch_obj), "--out", str(out),
              "--debug"])


# --------------------------------------------------------------------------------------------
# landmark checks
# --------------------------------------------------------------------------------------------
def _lm_npz(path, lm):
    np.savez(path, landmarks=lm.astype(np.float32), scheme="ibug68", fps=30.0,
             image_size=np.array([640, 480]))
    return path


def test_far_coordinates_refused(capsys, tmp_path, short_track):
    lm = np.load(short_track)["landmarks"].copy()
    lm[7, 3, 0] *= 1e30
    bad = _lm_npz(tmp_path / "far.npz", lm)
    code, _, err = _run(capsys, "track", bad, "--out", tmp_path / "o", "--no-preview")
    assert code == 2 and "frame 7, point 3" in err
    _one_line_error(err, "track")


def test_identical_points_are_not_a_face(capsys, tmp_path, short_track):
    from torchface.export.csv import read_weights_csv

    lm = np.load(short_track)["landmarks"].copy()
    lm[10:13] = lm[10:13, :1]  # 68 copies of one point
    path = _lm_npz(tmp_path / "same.npz", lm)
    out = tmp_path / "o"
    code, _, err = _run(capsys, "track", path, "--out", out, "--no-preview")
    assert code == 0, err
    assert "warning: 3 frames have all their landmarks at one point" in err
    found = read_weights_csv(out / "weights.csv")["face_found"]
    assert not found[10:13].any() and found[:10].all() and found[13:].all()


@pytest.mark.slow
def test_openface_csv_needs_and_takes_image_size(capsys, tmp_path, feat_media):
    csv = feat_media / "OpenFace_Test.csv"
    code, _, err = _run(capsys, "track", csv, "--out", tmp_path / "a", "--no-preview")
    assert code == 2 and "--image-size" in err
    _one_line_error(err, "track")
    code, out, err = _run(capsys, "track", csv, "--out", tmp_path / "b", "--no-preview",
                          "--image-size", "1280x720", "--rig", "builtin")
    assert code == 0, err
    from torchface.export.csv import read_weights_csv
    from torchface.video import read_landmarks

    rows = read_weights_csv(tmp_path / "b" / "weights.csv")
    ref = read_landmarks(csv)
    assert len(rows["frame"]) == len(ref) == 100 and np.isfinite(rows["weights"]).all()
    np.testing.assert_array_equal(rows["face_found"], ref.valid)


# --------------------------------------------------------------------------------------------
# the lock, kill and resume
# --------------------------------------------------------------------------------------------
def _wait_for(path: Path, rows: int = 0, timeout: float = 240.0):
    t0 = time.time()
    while time.time() - t0 < timeout:
        if path.exists() and (rows == 0 or path.read_bytes().count(b"\n") > rows):
            return
        time.sleep(0.05)
    raise AssertionError(f"{path} did not appear")


@pytest.mark.slow
def test_two_runs_one_folder_kill_and_resume(capsys, rig, tmp_path):
    """Two runs into one --out: the second is refused naming the first; a run killed with -9
    leaves a stale lock that the next run takes over; --resume of a changed source, another
    rig with the same names or other options is refused; the resumed run has every frame
    exactly once."""
    from torchface.core.rig import BlendshapeRig
    from torchface.export.csv import read_weights_csv
    from torchface.io.rigs import save_rig

    T = 1200
    src = _track_file(rig, tmp_path / "a.npz", T)
    other = _track_file(rig, tmp_path / "b.npz", 90, seed=5)
    out = tmp_path / "out"
    args = ["--out", out, "--no-preview", "--chunk", "16"]
    first = _cli("track", src, *args)
    try:
        _wait_for(out / LOCK_NAME)
        _wait_for(out / "weights.csv", rows=1)
        # a second run (another input) into the same folder is refused, naming the holder
        code, _, err = _run(capsys, "track", other, *args)
        assert code == 2, err
        _one_line_error(err, "track")
        assert "in use by another run" in err and f"pid {first.pid}" in err
        assert "torchface track" in err and "started" in err
        # and so is a second --resume
        code, _, err = _run(capsys, "track", src, *args, "--resume")
        assert code == 2 and "in use by another run" in err
        _wait_for(out / "weights.csv", rows=20)
    finally:
        first.send_signal(signal.SIGKILL)
        first.wait()
    killed = first.returncode == -signal.SIGKILL
    assert (out / LOCK_NAME).exists() or not killed  # a killed run leaves its lock file
    rows_before = read_weights_csv(out / "weights.csv")["frame"]
    assert 0 < len(rows_before) and (len(rows_before) < T or not killed)

    # another source at the same path: refused
    saved = src.read_bytes()
    _track_file(rig, src, T, seed=9)
    code, _, err = _run(capsys, "track", src, *args, "--resume")
    assert code == 2 and "source file differs" in err
    _one_line_error(err, "track")
    assert not (out / LOCK_NAME).exists()  # the stale lock was taken over (and given back)
    src.write_bytes(saved)
    # another file: refused
    code, _, err = _run(capsys, "track", other, *args, "--resume")
    assert code == 2 and "source file differs" in err
    # another rig with the same names
    alt = tmp_path / "alt.npz"
    save_rig(BlendshapeRig(rig.neutral, rig.deltas * 1.1, rig.faces, rig.names,
                           landmarks=rig.landmarks, units=rig.units), alt)
    code, _, err = _run(capsys, "track", src, *args, "--resume", "--rig", alt)
    assert code == 2 and "rig differs" in err
    # other options, the neutral frame included
    for extra in (["--neutral-frame", "3"], ["--smooth", "2"], ["--lam", "0.05"]):
        code, _, err = _run(capsys, "track", src, *args, "--resume", *extra)
        assert code == 2 and "other settings" in err, (extra, err)
    # the right resume completes every frame once (--chunk does not change the result)
    code, _, err = _run(capsys, "track", src, *args[:-2], "--chunk", "256", "--resume")
    assert code == 0, err
    frames = read_weights_csv(out / "weights.csv")["frame"]
    np.testing.assert_array_equal(frames, np.arange(T))
    assert not (out / LOCK_NAME).exists()


@pytest.mark.slow
def test_resume_refuses_edited_or_damaged(capsys, tmp_path, short_track):
    from torchface.export.csv import read_weights_csv

    out = tmp_path / "o"
    args = [short_track, "--out", out, "--no-preview", "--chunk", "16"]
    assert _run(capsys, "track", *args)[0] == 0
    csv = out / "weights.csv"
    good = csv.read_text()
    # a gap: row 20 removed
    lines = good.splitlines(keepends=True)
    csv.write_text("".join(lines[:21] + lines[22:31]))
    code, _, err = _run(capsys, "track", *args, "--resume")
    assert code == 2 and "frame 21 where frame 20 belongs" in err
    _one_line_error(err, "track")
    # a truncated state file
    csv.write_text("".join(lines[:31]))
    state = out / "track_state.npz"
    state.write_bytes(state.read_bytes()[:100])
    code, _, err = _run(capsys, "track", *args, "--resume")
    assert code == 2 and "track_state.npz is damaged" in err
    _one_line_error(err, "track")
    # no manifest: refused too
    state.unlink()
    (out / "run.json").unlink()
    code, _, err = _run(capsys, "track", *args, "--resume")
    assert code == 2 and "run.json" in err
    # a fresh run in a reused folder removes what the earlier run left (no stale outputs)
    (out / "preview.mp4").write_bytes(b"old")
    (out / "live_link.csv").write_text("old")
    assert _run(capsys, "track", *args)[0] == 0
    assert not (out / "preview.mp4").exists()
    # the built-in rig's FACS units give a Live Link file of their own: the new one, not "old"
    ll = out / "live_link.csv"
    assert not ll.exists() or ll.read_text().startswith("Timecode,")
    assert len(read_weights_csv(csv)["frame"]) == 60


# --------------------------------------------------------------------------------------------
# report.html
# --------------------------------------------------------------------------------------------
def test_report_escapes_names(tmp_path):
    from torchface.export.figures import png_bytes
    from torchface.export.report import GammaSlider, write_report

    img = png_bytes(np.zeros((4, 4, 3), np.uint8))
    evil = ["<img src=x onerror=alert(1)>", "</script><script>alert(2)</script>", "a&b"]
    s = GammaSlider("<b>t</b>", [0, 1], [img, img], np.eye(2, 3), evil, [0.1, 0.2],
                    best_index=0)
    text = write_report(tmp_path / "r.html", title="<t>", sections=[("sliders", "", [])],
                        sliders=[s]).read_text()
    assert "<img src=x" not in text and "alert(2)</script>" not in text
    assert text.count("</script>") == 1 and "<b>t</b>" not in text
    data = json.loads(text.split("var TF_DATA = ", 1)[1].split(";\n", 1)[0])
    assert data[0]["names"][0] == "&lt;img src=x onerror=alert(1)&gt;"
