"""``torchface batch``: real clips plus a corrupt file, on the local pool and on a local Ray,
against single ``torchface track`` runs; skipping, resuming, manifests, clip ids."""

from __future__ import annotations

import csv
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from torchface.cli import main

ROOT = Path(__file__).resolve().parents[2]


def _need_models():
    from torchface.video import models_installed

    if not models_installed():
        pytest.skip("face models not installed (run `torchface models install`)")


def _summary(out: Path) -> dict:
    with open(out / "summary.csv", newline="") as f:
        return {r["id"]: r for r in csv.DictReader(f)}


def _batch(capsys, *argv):
    code = main(["batch", *map(str, argv)])
    cap = capsys.readouterr()
    return code, cap.out, cap.err


@pytest.fixture(scope="module")
def clips(tmp_path_factory, feat_media, ict_face_path):
    """A folder of real clips: ``single_face.mp4`` (72 frames) and a copy in a sub-folder, a
    landmark file detected on the first 30 frames of ``WolfgangLanger_Pexels.mp4``, and a
    corrupt ``.mp4``; plus single ``torchface track`` runs of the first two as references."""
    _need_models()
    from torchface.video import detect_landmarks, write_landmarks

    d = tmp_path_factory.mktemp("clips")
    (d / "again").mkdir()
    shutil.copy(feat_media / "single_face.mp4", d / "single_face.mp4")
    shutil.copy(feat_media / "single_face.mp4", d / "again" / "single_face.mp4")
    lt = detect_landmarks(feat_media / "WolfgangLanger_Pexels.mp4", stop=30)
    write_landmarks(d / "wolfgang.npz", lt)
    (d / "corrupt.mp4").write_bytes(np.random.default_rng(0).bytes(4000))
    refs = {}
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as a batch worker runs: a sum's order (its last digit) follows it
    try:
        for name in ("single_face.mp4", "wolfgang.npz"):
            out = tmp_path_factory.mktemp("ref") / name
            assert main(["track", str(d / name), "--rig", str(ict_face_path), "--out",
                         str(out), "--no-preview"]) == 0
            refs[name] = out
    finally:
        torch.set_num_threads(threads)
    return d, refs


def _check_batch(out: Path, clips_dir: Path, refs: dict):
    from torchface.batch import clip_id

    rows = _summary(out)
    assert len(rows) == 4
    bad = rows[clip_id(clips_dir / "corrupt.mp4")]
    assert bad["status"] == "failed" and "corrupt.mp4" in bad["reason"], bad
    assert "\n" not in bad["reason"]
    for path, ref in ((clips_dir / "single_face.mp4", "single_face.mp4"),
                      (clips_dir / "again" / "single_face.mp4", "single_face.mp4"),
                      (clips_dir / "wolfgang.npz", "wolfgang.npz")):
        row = rows[clip_id(path)]
        assert row["status"] == "done" and row["reason"] == "", row
        clip_out = out / clip_id(path)
        # the same code path as `torchface track`: the same bytes
        for name in ("weights.csv", "live_link.csv", "animation.glb"):
            assert (clip_out / name).read_bytes() == (refs[ref] / name).read_bytes(), \
                (path, name)
        frames = 72 if ref == "single_face.mp4" else 30
        assert int(row["frames"]) == frames and int(row["faces"]) >= frames - 2
        assert float(row["seconds"]) > 0
    return rows


@pytest.mark.slow
def test_batch_local(tmp_path, capsys, clips, ict_face_path):
    from torchface.batch import clip_id
    from torchface.export.csv import read_weights_csv

    d, refs = clips
    out = tmp_path / "out"
    args = [d, "--rig", ict_face_path, "--out", out, "--no-preview", "--workers", "1"]
    # one worker tracks every clip in turn: the rig and face tracker it keeps between clips
    # must not change a clip's weights
    code, stdout, err = _batch(capsys, *args)
    assert code == 1, err  # the corrupt clip failed, the others did not stop
    _check_batch(out, d, refs)
    assert "2 done" not in stdout and "3 done, 1 failed, 0 skipped" in stdout

    # a re-run skips everything, without starting a worker
    t0 = time.perf_counter()
    code, stdout, err = _batch(capsys, *args)
    assert time.perf_counter() - t0 < 5.0
    assert code == 0, err
    rows = _summary(out)
    assert {r["status"] for r in rows.values()} == {"skipped"}
    assert rows[clip_id(d / "single_face.mp4")]["frames"] == "72"
    assert rows[clip_id(d / "corrupt.mp4")]["reason"].startswith("failed earlier: ")

    # an interrupted clip (a torn weights.csv, no record) is resumed, the rest skipped
    lm_out = out / clip_id(d / "wolfgang.npz")
    lines = (lm_out / "weights.csv").read_text().splitlines(keepends=True)
    (lm_out / "weights.csv").write_text("".join(lines[:12]) + lines[12][:20])
    (lm_out / "batch.json").unlink()
    code, _, err = _batch(capsys, *args)
    assert code == 0, err
    rows = _summary(out)
    assert rows[clip_id(d / "wolfgang.npz")]["status"] == "done"
    assert sum(r["status"] == "skipped" for r in rows.values()) == 3
    again = read_weights_csv(lm_out / "weights.csv")
    ref = read_weights_csv(refs["wolfgang.npz"] / "weights.csv")
    np.testing.assert_array_equal(again["frame"], np.arange(30))
    np.testing.assert_allclose(again["weights"], ref["weights"], atol=2e-3)

    # other settings: the clips are tracked again, not skipped
    code, _, err = _batch(capsys, d / "wolfgang.npz", "--rig", ict_face_path, "--out", out,
                          "--no-preview", "--workers", "1", "--smooth", "0")
    assert code == 0, err
    assert _summary(out)[clip_id(d / "wolfgang.npz")]["status"] == "done"
    assert json.loads((lm_out / "batch.json").read_text())["key"]["settings"]["smooth"] == 0.0


@pytest.mark.slow
def test_batch_ray(tmp_path, capsys, clips, ict_face_path):
    ray = pytest.importorskip("ray", reason='Ray not installed (pip install "torchface[ray]")')
    d, refs = clips
    out = tmp_path / "out"
    args = [d, "--rig", ict_face_path, "--out", out, "--no-preview", "--engine", "ray"]
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        code, stdout, err = _batch(capsys, *args)
        assert code == 1, err
        _check_batch(out, d, refs)
        assert "3 done, 1 failed" in stdout
        code, stdout, err = _batch(capsys, *args)
        assert code == 0 and "0 done, 0 failed, 4 skipped" in stdout, err
    finally:
        ray.shutdown()


def test_manifest(tmp_path, capsys, ict_face_path):
    """A CSV and a JSONL manifest: relative paths, ids, per-clip options over the batch's."""
    from torchface.batch.clips import clip_id, collect_clips
    from torchface.cli import build_parser
    from torchface.cli.batch import _tasks

    (tmp_path / "v").mkdir()
    a, b = tmp_path / "v" / "a.npz", tmp_path / "v" / "b.npz"
    a.write_bytes(b"")
    b.write_bytes(b"")
    (tmp_path / "m.csv").write_text("path,id,focal,neutral_frame,no_preview\n"
                                    "v/a.npz,first,800,,yes\nv/b.npz,,,3,0\n")
    (tmp_path / "m.jsonl").write_text('{"path": "v/a.npz", "smooth": 2.5}\n\n'
                                      '{"path": "v/b.npz", "id": "bee", "no-preview": true}\n')
    clips = collect_clips([tmp_path / "m.csv"])
    assert [c.id for c in clips] == ["first", clip_id(b)]
    assert clips[0].source == str(a)
    out = tmp_path / "out"
    args = build_parser().parse_args(["batch", str(tmp_path / "m.csv"), str(tmp_path / "m.jsonl"),
                                      "--rig", str(ict_face_path), "--out", str(out),
                                      "--focal", "500"])
    tasks = {t["id"]: t["args"] for t in _tasks(args, out, str(ict_face_path))}
    assert sorted(tasks) == sorted(["first", clip_id(b), clip_id(a), "bee"])
    assert tasks["first"]["focal"] == 800.0 and tasks["first"]["no_preview"] is True
    assert tasks["first"]["out"] == str(out / "first") and tasks["first"]["source"] == str(a)
    tb = tasks[clip_id(b)]
    assert tb["focal"] == 500.0 and tb["neutral_frame"] == 3 and tb["no_preview"] is False
    assert tasks[clip_id(a)]["smooth"] == 2.5 and tasks[clip_id(a)]["focal"] == 500.0
    assert tasks["bee"]["no_preview"] is True and tasks["bee"]["smooth"] == 1.0

    # mistakes are one line naming the manifest and row
    for text, expect in (("path,focus\nv/a.npz,3\n", "m2.csv:2: column 'focus'"),
                         ("path,focal\nv/a.npz,wide\n", "m2.csv:2: argument --focal"),
                         ("path,no_preview\nv/a.npz,maybe\n", "true/false"),
                         ("path,id\nv/a.npz,../up\n", "id '../up'"),
                         ("path,id\nv/a.npz,x\nv/b.npz,x\n", "listed twice"),
                         ("path,faces\nv/a.npz,all\n", "--faces all is not for batch"),
                         ("path,live\nv/a.npz,1\n", "column 'live'"),
                         ("path,drive\nv/a.npz,bones\n", "m2.csv:2: argument --drive")):
        (tmp_path / "m2.csv").write_text(text)
        code, _, err = _batch(capsys, tmp_path / "m2.csv", "--rig", ict_face_path, "--out",
                              tmp_path / "out2")
        assert code == 2 and expect in err and err.count("\n") == 1, (text, err)
        assert "Traceback" not in err


def test_inputs_and_ids(tmp_path):
    from torchface.batch.clips import clip_id, collect_clips

    (tmp_path / "in" / "sub").mkdir(parents=True)
    for rel in ("x y!.mp4", "sub/x y!.mp4", "face.npz", "open.csv", ".hidden.mp4", "notes.txt"):
        (tmp_path / "in" / rel).write_bytes(b"")
    (tmp_path / "in" / "open.csv").write_text("frame, x_0\n0, 1\n")  # OpenFace: not a manifest
    (tmp_path / "in" / "out").mkdir()
    (tmp_path / "in" / "out" / "weights.csv").write_text("frame\n")
    clips = collect_clips([tmp_path / "in"], exclude=tmp_path / "in" / "out")
    names = sorted(Path(c.source).relative_to(tmp_path / "in").as_posix() for c in clips)
    assert names == ["face.npz", "open.csv", "sub/x y!.mp4", "x y!.mp4"]
    ids = [c.id for c in clips]
    assert len(set(ids)) == 4
    assert all(i.replace("-", "").replace("_", "").replace(".", "").isalnum() for i in ids)
    assert clip_id(tmp_path / "in" / "x y!.mp4") == clip_id(str(tmp_path / "in" / "x y!.mp4"))
    assert clip_id(tmp_path / "in" / "x y!.mp4").startswith("x_y-")
    # the same file twice is one clip; a folder of images is one image-sequence clip
    assert len(collect_clips([tmp_path / "in" / "face.npz", tmp_path / "in" / "face.npz"])) == 1
    (tmp_path / "img").mkdir()
    for k in range(3):
        (tmp_path / "img" / f"{k}.png").write_bytes(b"")
    assert [c.source for c in collect_clips([tmp_path / "img"])] == [str(tmp_path / "img")]
    with pytest.raises(ValueError, match="no such file"):
        collect_clips([tmp_path / "missing"])
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="no videos"):
        collect_clips([tmp_path / "empty"])


def test_ray_absent_is_one_line(tmp_path, capsys, monkeypatch, ict_face_path):
    monkeypatch.setitem(sys.modules, "ray", None)  # what an environment without Ray sees
    code, _, err = _batch(capsys, tmp_path, "--rig", ict_face_path, "--out", tmp_path / "o",
                          "--engine", "ray")
    assert code == 2 and err.count("\n") == 1
    assert 'pip install "torchface[ray]"' in err
    code, _, err = _batch(capsys, tmp_path, "--out", tmp_path / "o", "--address", "auto",
                          "--engine", "local")
    assert code == 2 and "--engine ray" in err


@pytest.mark.slow
def test_local_engine_never_imports_ray(tmp_path):
    """The driver of a local batch (a clip that fails fast) does not import Ray."""
    (tmp_path / "bad.mp4").write_bytes(b"not a video" * 50)
    code = ("import sys\nfrom torchface.cli import main\n"
            f"rc = main(['batch', {str(tmp_path / 'bad.mp4')!r}, '--out', "
            f"{str(tmp_path / 'out')!r}, '--no-preview', '--workers', '1'])\n"
            "assert rc == 1, rc\nassert 'ray' not in sys.modules\nimport torchface\n"
            "assert 'ray' not in sys.modules\nprint('ok')\n")
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                       timeout=120)
    assert r.returncode == 0 and "ok" in r.stdout, r.stderr[-2000:]
    rows = _summary(tmp_path / "out")
    (row,) = rows.values()
    assert row["status"] == "failed" and "bad.mp4" in row["reason"]


def test_ray_address_nobody_answers(tmp_path, capsys, ict_face_path):
    pytest.importorskip("ray", reason='Ray not installed (pip install "torchface[ray]")')
    (tmp_path / "a.npz").write_bytes(b"")
    t0 = time.perf_counter()
    code, _, err = _batch(capsys, tmp_path / "a.npz", "--rig", ict_face_path, "--out",
                          tmp_path / "o", "--address", "127.0.0.1:1")
    assert code == 2 and "cannot join the Ray cluster at 127.0.0.1:1" in err, err
    assert err.count("\n") == 1 and time.perf_counter() - t0 < 30
    assert not (tmp_path / "o" / "batch.lock").exists()
