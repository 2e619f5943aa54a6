"""The new surfaces under the same rules: avatars given to ``--rig`` when they are driven
(units, names that match nothing, a mesh without triangles), their names fuzzed, the driver's
inputs; each mistake one line naming what is wrong."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import torchface
from torchface.cli import main
from torchface.names import ARKIT_SHAPES, arkit_key, parse_name
from torchface.retarget.drive import AvatarDriver, arkit_map, choose_mode, plan_drive


@pytest.fixture(scope="module")
def tracking():
    return torchface.load_rig("ict")


@pytest.fixture(scope="module")
def still_face(tracking, tmp_path_factory):
    from torchface.synthetic import synthesize_landmarks
    from torchface.video import write_landmarks

    pose = torch.zeros(12, 6)
    pose[:, 5] = -60.0
    lt = synthesize_landmarks(tracking, torch.zeros(12, tracking.num_shapes), pose,
                              noise_px=0.5, seed=1)
    return write_landmarks(tmp_path_factory.mktemp("lm") / "still.npz", lt)


def _avatar(tmp_path, tracking, name, *, names=None, faces=True, scale=1.0, units="cm"):
    arrays = {"neutral": tracking.neutral.numpy() * scale,
              "deltas": tracking.deltas.numpy() * scale,
              "names": np.array(names or [f"Face:{n}" for n in tracking.names]),
              "units": units}
    if faces:
        arrays["faces"] = tracking.faces.numpy()
    path = tmp_path / f"{name}.npz"
    np.savez(path, **arrays)
    return path


def _track(capsys, *argv):
    code = main(["track", *map(str, argv)])
    cap = capsys.readouterr()
    return code, cap.out, cap.err


def _one_error_line(err):
    lines = [ln for ln in err.splitlines() if not ln.startswith("torchface: tracking")]
    errors = [ln for ln in lines if ": error: " in ln]
    assert len(errors) == 1 and lines[-1] == errors[0] and "Traceback" not in err, err
    return errors[0]


def test_driven_avatar_mistakes_are_one_line(tmp_path, capsys, tracking, still_face):
    out = tmp_path / "o"
    # no triangles and no known names: the transfer cannot register it
    bare = _avatar(tmp_path, tracking, "bare", names=[f"s{k}" for k in range(53)],
                   faces=False)
    code, _, err = _track(capsys, still_face, "--rig", bare, "--out", out, "--no-preview")
    assert code == 2 and "no triangles" in _one_error_line(err) and "--drive direct" in err
    # names that match nothing, asked to drive by name
    code, _, err = _track(capsys, still_face, "--rig", bare, "--drive", "names", "--out", out,
                          "--no-preview")
    assert code == 2 and "ARKit name" in _one_error_line(err)
    code, _, err = _track(capsys, still_face, "--rig", bare, "--drive", "facs", "--out", out,
                          "--no-preview")
    assert code == 2 and "FACS name" in _one_error_line(err)
    with pytest.raises(SystemExit) as exc:  # argparse's own usage line and error
        _track(capsys, still_face, "--rig", bare, "--drive", "bones", "--out", out)
    assert exc.value.code == 2 and "invalid choice: 'bones'" in capsys.readouterr().err
    assert not out.exists()  # nothing was made for a refused run


def test_driven_avatar_in_wrong_units_warns_once_and_runs(tmp_path, capsys, tracking,
                                                          still_face):
    mm = _avatar(tmp_path, tracking, "mm", scale=10.0, units="m")  # mm numbers, said metres
    out = tmp_path / "o"
    code, _, err = _track(capsys, still_face, "--rig", mm, "--out", out, "--no-preview")
    assert code == 0, err
    warns = [ln for ln in err.splitlines() if "warning" in ln]
    assert len(warns) == 1 and "millimetres" in warns[0] and "--units mm" in warns[0]
    code, _, err = _track(capsys, still_face, "--rig", mm, "--units", "mm", "--out",
                          tmp_path / "o2", "--no-preview")
    assert code == 0 and "warning" not in err
    from torchface.export.csv import read_weights_csv

    a = read_weights_csv(tmp_path / "o2" / "weights.csv")
    f = read_weights_csv(tmp_path / "o2" / "face_weights.csv")
    np.testing.assert_allclose(a["pose"][:, 3:], 10 * f["pose"][:, 3:], rtol=1e-5)  # cm -> mm


names = st.one_of(
    st.text(max_size=40),
    st.sampled_from(ARKIT_SHAPES).map(str.upper),
    st.tuples(st.sampled_from(["", "blendShape1.", "Face:", "BS_", "mesh|", "x.y."]),
              st.sampled_from(ARKIT_SHAPES)).map("".join),
)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(names, min_size=1, max_size=30))
def test_any_avatar_names_give_a_sound_map(tracking, avatar_names):
    """Whatever the avatar calls its shapes: no crash, each row of the name map sums to 1
    (matched) or 0 (not), weights stay in [0, 1], and a prefix never changes a match."""
    for n in avatar_names:
        p = parse_name(n)
        assert p is None or p[0] in ("arkit", "facs")
        k = arkit_key(n)
        if k is not None:
            assert arkit_key("blendShape1." + n) == k
    M = arkit_map(tracking.names, avatar_names)
    rows = M.sum(1)
    assert torch.all(((rows - 1).abs() < 1e-9) | (rows == 0))
    assert choose_mode(avatar_names) in ("names", "facs", "transfer")
    w = torch.rand(5, tracking.num_shapes, generator=torch.Generator().manual_seed(0))
    out = w.double() @ M.T
    assert out.min() >= 0 and out.max() <= 1 + 1e-12


def test_driver_refuses_inconsistent_parts(tracking):
    builtin = torchface.load_rig("builtin")
    with pytest.raises(ValueError, match="matrix must be"):
        AvatarDriver("names", builtin, tracking.names, torch.zeros(3, 3))
    with pytest.raises(ValueError, match="needs its gram"):
        AvatarDriver("transfer", builtin, tracking.names,
                     torch.zeros(builtin.num_shapes, tracking.num_shapes))
    with pytest.raises(ValueError, match="unknown drive mode"):
        AvatarDriver("bones", builtin, tracking.names,
                     torch.zeros(builtin.num_shapes, tracking.num_shapes))
    driver = plan_drive(tracking, builtin)
    for bad in (torch.zeros(()), torch.zeros(4, 52), torch.zeros(2, 3, 54)):
        with pytest.raises(ValueError, match="53"):
            driver(bad)
    assert driver(torch.zeros(0, 53)).shape == (0, builtin.num_shapes)
    assert driver(torch.zeros(53, dtype=torch.int64)).dtype == torch.float32


def _avi(path, frames, feat_media):
    import cv2

    cap = cv2.VideoCapture(str(feat_media / "single_face.mp4"))
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30, (640, 360))
    for _ in range(frames):
        out.write(cap.read()[1])
    out.release()
    return path


@pytest.mark.slow
def test_live_source_that_vanishes_keeps_what_was_tracked(tmp_path, capsys, feat_media,
                                                          models_dir):
    """A live file cut off half-way (a stream that ends mid-play): the frames that came are
    tracked and written, the run ends with its summary; one whose bytes hold no frame at all
    is one line and leaves nothing behind."""
    from torchface.export.csv import read_weights_csv

    clip = _avi(tmp_path / "clip.avi", 24, feat_media)
    data = clip.read_bytes()
    cut = tmp_path / "cut.avi"
    cut.write_bytes(data[: len(data) // 2])
    out = tmp_path / "live"
    code, stdout, err = _track(capsys, cut, "--live", "--rig", "builtin", "--out", out)
    assert code == 0, err
    rows = read_weights_csv(out / "weights.csv")
    live = (out / "live.csv").read_text().splitlines()[1:]
    assert 6 <= len(rows["frame"]) == len(live) <= 12 and "latency median" in stdout
    assert len(read_weights_csv(out / "face_weights.csv")["frame"]) == len(rows["frame"])

    empty = tmp_path / "empty.avi"
    empty.write_bytes(data[:4096])  # the header, no whole frame
    out = tmp_path / "none"
    code, _, err = _track(capsys, empty, "--live", "--out", out)
    line = _one_error_line(err)
    assert code == 2 and str(empty) in line and ("no frames" in line or "cannot open" in line)
    assert not out.exists()


manifest_cells = st.one_of(st.text(max_size=12), st.sampled_from(
    ["v/a.npz", "../x", "", "yes", "0", "nan", "1e999", "-3", "all", "transfer", "bones", "\t"]))


@settings(max_examples=150, deadline=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(st.lists(st.sampled_from(["path", "id", "focal", "drive", "rig", "smooth", "faces",
                                 "no_preview", "x", "PATH", ""]), min_size=1, max_size=5),
       st.lists(st.lists(manifest_cells, max_size=6), max_size=4),
       st.sampled_from(["csv", "jsonl"]))
def test_fuzzed_manifests_are_clips_or_one_line(tmp_path_factory, columns, rows, kind):
    """Any manifest, CSV or JSON lines, with any columns and cells: the batch's clips and
    their track options, or one ``ValueError`` / ``CommandError`` line naming the manifest;
    never another exception."""
    import json

    from torchface.batch.clips import collect_clips
    from torchface.cli import CommandError, build_parser
    from torchface.cli.batch import _tasks

    root = tmp_path_factory.mktemp("m")
    (root / "v").mkdir()
    (root / "v" / "a.npz").write_bytes(b"")
    path = root / f"m.{kind}"
    if kind == "csv":
        path.write_text("\n".join([",".join(columns)] + [",".join(r) for r in rows]) + "\n")
    else:
        path.write_text("\n".join(json.dumps(dict(zip(columns, r, strict=False)))
                                  for r in rows) + "\n")
    try:
        collect_clips([path])
        args = build_parser().parse_args(["batch", str(path), "--out", str(root / "out")])
        _tasks(args, root / "out", "ict")
    except (ValueError, CommandError) as exc:
        text = str(exc)
        assert "\n" not in text.strip() and text


@pytest.mark.slow
def test_live_stream_that_stalls_ends_and_keeps_its_frames(tmp_path, capsys, feat_media,
                                                           models_dir):
    """A local MJPEG stream (loopback only) that sends 12 frames and then goes silent: the
    live run does not hang on it; it ends after the stall limit with a note, the frames that
    came tracked and written."""
    import threading
    import time
    from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

    import cv2

    from torchface.export.csv import read_weights_csv

    cap = cv2.VideoCapture(str(feat_media / "single_face.mp4"))
    jpegs = [cv2.imencode(".jpg", cap.read()[1])[1].tobytes() for _ in range(12)]
    quiet = threading.Event()

    class Stream(BaseHTTPRequestHandler):
        def do_GET(self):  # noqa: N802 - http.server's name
            self.send_response(200)
            self.send_header("Content-Type", "multipart/x-mixed-replace; boundary=frame")
            self.end_headers()
            for j in jpegs:
                self.wfile.write(b"--frame\r\nContent-Type: image/jpeg\r\nContent-Length: "
                                 + str(len(j)).encode() + b"\r\n\r\n" + j + b"\r\n")
                self.wfile.flush()
                time.sleep(1 / 30)
            quiet.wait(60)  # silent, the connection open

        def log_message(self, *args):
            pass

    server = ThreadingHTTPServer(("127.0.0.1", 0), Stream)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        url = f"http://127.0.0.1:{server.server_address[1]}/face.mjpg"
        out = tmp_path / "live"
        t0 = time.perf_counter()
        code, stdout, err = _track(capsys, url, "--live", "--out", out)
        took = time.perf_counter() - t0
    finally:
        quiet.set()
        server.shutdown()
    assert code == 0, err
    assert took < 30, took  # the stall limit (5 s) ends it, not FFmpeg's own wait
    assert "stopped sending frames" in err and "latency median" in stdout
    rows = read_weights_csv(out / "weights.csv")
    assert 6 <= len(rows["frame"]) <= 12
