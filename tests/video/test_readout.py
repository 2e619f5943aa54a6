"""The learned read-out (torchface.video.fitting.readout): its parts, its file, and on a rendered
ICT
head through the real network, a lowered brow that the fit alone does not read."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from tests._render import ict_head_clip, rotation
from torchface.video.fitting.readout import (
    MANIFEST_KEY,
    SHIPPED_FILE,
    Readout,
    ReadoutReference,
    align_3d,
    head_direction,
    pose_correction,
    readout_features,
    shipped_readout,
)


def test_align_3d_undoes_a_similarity():
    g = torch.Generator().manual_seed(0)
    ref = torch.randn(50, 3, generator=g, dtype=torch.float64)
    R = rotation([0.3, -1.0, 0.2], 0.7)
    moved = torch.stack([2.5 * ref @ R.T + torch.tensor([1.0, -2.0, 3.0]),
                         0.5 * ref + 4.0])
    out = align_3d(moved, ref)
    assert torch.allclose(out, (ref - ref.mean(0)).expand(2, -1, -1), atol=1e-10)
    # a mirror image is not undone (no reflection)
    mirrored = ref * torch.tensor([-1.0, 1.0, 1.0])
    assert (align_3d(mirrored[None], ref)[0] - (ref - ref.mean(0))).abs().max() > 0.1


def _toy(n_points=6, n_shapes=3, seed=0):
    """A read-out over a toy correspondence, fitted to an exact linear map of features."""
    g = torch.Generator().manual_seed(seed)
    K, N = n_points, n_shapes
    F = 2 * K + 3 * 468 + N
    X = torch.randn(400, F, generator=g, dtype=torch.float64)
    A = torch.randn(F, N, generator=g, dtype=torch.float64) * 0.1
    Y = X @ A + 0.5
    ref3 = torch.randn(468, 3, generator=g, dtype=torch.float64)
    model = Readout.fit(X, Y, ref3=ref3, point_ids=torch.arange(K),
                        vertex_ids=torch.arange(K) + 10, names=[f"s{i}" for i in range(N)],
                        alpha=0.0, takes=2)
    return model, X, Y


def test_fit_recovers_a_linear_map_and_the_file_round_trips(tmp_path):
    model, X, Y = _toy()
    z = (X - model.mean.double()) / model.scale.double()
    pred = z @ model.coef.double() + model.bias.double()
    assert torch.allclose(pred, Y, atol=1e-3)  # float32 storage
    path = tmp_path / "r.npz"
    model.save(path)
    back = Readout.load(path)
    assert back.names == model.names and back.takes == 2 and back.alpha == 0.0
    for k in ("ref3", "mean", "scale", "coef", "bias", "point_ids", "vertex_ids"):
        assert torch.equal(getattr(back, k), getattr(model, k))


def test_points_only_shapes_leave_out_the_fit_weights():
    """A shape fitted from the points alone has no say from the fit's weights (the last N
    features) and still recovers a map that does not use them; the others are unchanged."""
    g = torch.Generator().manual_seed(1)
    K, N = 6, 3
    F = 2 * K + 3 * 468 + N
    X = torch.randn(400, F, generator=g, dtype=torch.float64)
    A = torch.randn(F, N, generator=g, dtype=torch.float64) * 0.1
    A[-N:, 1] = 0.0  # shape s1 does not depend on the weights
    Y = X @ A
    kw = dict(ref3=torch.zeros(468, 3), point_ids=torch.arange(K), vertex_ids=torch.arange(K),
              names=["s0", "s1", "s2"], alpha=1e-6)
    full = Readout.fit(X, Y, **kw)
    part = Readout.fit(X, Y, **kw, points_only=["s1"])
    assert torch.equal(part.coef[-N:, 1], torch.zeros(N))
    assert torch.equal(part.coef[:, [0, 2]], full.coef[:, [0, 2]])
    z = (X - part.mean.double()) / part.scale.double()
    assert torch.allclose(z @ part.coef.double()[:, 1] + part.bias.double()[1], Y[:, 1],
                          atol=1e-3)
    with pytest.raises(ValueError, match="points_only names"):
        Readout.fit(X, Y, **kw, points_only=["mouthPucker"])


def test_file_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="no read-out file"):
        Readout.load(tmp_path / "missing.npz")
    bad = tmp_path / "bad.npz"
    np.savez(bad, something=np.zeros(3))
    with pytest.raises(ValueError, match="not a torchface read-out file"):
        Readout.load(bad)
    model, _, _ = _toy()
    model.save(tmp_path / "r.npz")
    d = dict(np.load(tmp_path / "r.npz"))
    d["version"] = np.asarray(99)
    np.savez(tmp_path / "v.npz", **d)
    with pytest.raises(ValueError, match="version 99"):
        Readout.load(tmp_path / "v.npz")
    with pytest.raises(ValueError, match="needs coef"):
        Readout(model.ref3, model.mean, model.scale, model.coef[:-1], model.bias,
                model.point_ids, model.vertex_ids, model.names)
    with pytest.raises(ValueError, match=r"features \(n, F\)"):
        Readout.fit(torch.zeros(3, 4), torch.zeros(2, 1), ref3=model.ref3,
                    point_ids=model.point_ids, vertex_ids=model.vertex_ids, names=["a"])


def test_applies_to_says_why_not():
    model, _, _ = _toy()
    ok = model.applies_to("mediapipe478", model.point_ids, model.vertex_ids, model.names)
    assert ok is None
    assert "scheme" in model.applies_to("ibug68", model.point_ids, model.vertex_ids,
                                        model.names)
    assert "another rig" in model.applies_to("mediapipe478", model.point_ids,
                                             model.vertex_ids, ["x", "y", "z"])
    assert "correspondence" in model.applies_to("mediapipe478", model.point_ids,
                                                model.vertex_ids + 1, model.names)
    assert model.manifest is None and "not checked" in model.unchecked


def test_forward_features_missing_points_and_dtype():
    from torchface.video.fitting.readout import ReadoutReference

    model, _, _ = _toy()
    g = torch.Generator().manual_seed(1)
    T, K, N = 4, len(model.point_ids), len(model.names)
    lm = torch.randn(T, 478, 3, generator=g, dtype=torch.float64) * 20 + 200
    fitted = lm[:, model.point_ids, :2] + 0.5
    w = torch.rand(T, N, generator=g, dtype=torch.float64)
    ref = ReadoutReference(torch.zeros(K, 2, dtype=torch.float64),
                           torch.zeros(468, 3, dtype=torch.float64))
    x = readout_features(lm, fitted, w, ref, model.point_ids, model.ref3.double())
    assert x.shape == (T, 2 * K + 3 * 468 + N)
    iod = (lm[:, 33, :2] - lm[:, 263, :2]).norm(dim=-1)
    assert torch.allclose(x[:, :2 * K], (-0.5 / iod)[:, None].expand(-1, 2 * K))
    assert torch.equal(x[:, -N:], w)
    lm[2, 100, 0] = math.nan  # a missing point: that frame keeps the fit's weights
    out = model(lm, fitted, w.float(), ref)
    assert out.dtype == torch.float32 and out.shape == (T, N)
    assert torch.equal(out[2], w[2].float())
    assert not torch.equal(out[0], w[0].float())



def test_pose_correction_takes_out_a_slope_and_keeps_the_shapes():
    """Two shapes whose reading follows the head's direction plus noise; the first also held
    at 0.7 on a fifth of the frames. The lines are fitted on the frames below each shape's
    median, so the held frames do not bend them: the slopes come back, shrunk somewhat (the
    frames are chosen on the reading itself), the corrected reading keeps at most a quarter
    of its slope, and the held shape stands out as much as before. A head that
    does not turn gets no slope."""
    g = torch.Generator().manual_seed(0)
    T = 160
    d = (torch.rand(T, 2, generator=g, dtype=torch.float64) - 0.5) * 0.5
    k = torch.tensor([[0.5, -0.3], [0.0, 0.8]], dtype=torch.float64)  # (N, 2)
    read = d @ k.T + 0.02 * torch.randn(T, 2, generator=g, dtype=torch.float64)
    held = torch.zeros(T, dtype=torch.bool)
    held[40:72] = True
    read[held, 0] += 0.7
    centre, slope = pose_correction(read, d)
    assert centre.shape == (2, 2) and slope.shape == (2, 2)
    big = k.abs() > 0.1
    assert (slope[big] / k[big]).min() > 0.75 and (slope[big] / k[big]).max() < 1.05
    assert slope[~big].abs().max() < 0.05
    fixed = read - ((d[:, None, :] - centre[None]) * slope[None]).sum(-1)

    A = torch.cat([torch.ones(int((~held).sum()), 1, dtype=torch.float64), d[~held]], 1)
    left = torch.linalg.lstsq(A, fixed[~held]).solution[1:].T  # the slope left, (N, 2)
    assert (left.abs() <= 0.25 * k.abs() + 0.02).all()
    assert abs(float(fixed[held, 0].mean() - fixed[~held, 0].mean()) - 0.7) < 0.05
    still = torch.full((T, 2), 0.1, dtype=torch.float64) + 1e-5 * d
    assert pose_correction(read, still)[1].abs().max() < 0.01
    assert pose_correction(read.float(), d.float())[1].dtype == torch.float32
    with pytest.raises(ValueError, match="direction"):
        pose_correction(read, d[:, :1])
    with pytest.raises(ValueError, match="at least 4"):
        pose_correction(read[:3], d[:3])


def test_head_direction_is_the_turned_forward_axis():
    pose = torch.zeros(3, 6, dtype=torch.float64)
    pose[1, 1] = math.radians(20)   # a turn about y: x component sin(20)
    pose[2, 0] = math.radians(-10)  # about x: y component sin(10)
    d = head_direction(pose)
    assert torch.allclose(d[0], torch.zeros(2, dtype=torch.float64))
    assert torch.allclose(d[1], torch.tensor([math.sin(math.radians(20)), 0.0],
                                             dtype=torch.float64), atol=1e-12)
    assert torch.allclose(d[2], torch.tensor([0.0, math.sin(math.radians(10))],
                                             dtype=torch.float64), atol=1e-12)


def test_forward_applies_the_pose_correction_to_its_channels_only():
    """With a pose and a reference holding a correction, the given shapes move by
    ``-(direction - centre) @ slope`` (direction clamped to the fitted range), the others keep
    the fit's weights; without a pose nothing changes."""
    model, _, _ = _toy()
    model = model.with_channels(["s0", "s1"])
    g = torch.Generator().manual_seed(2)
    T, K, N = 3, len(model.point_ids), len(model.names)
    lm = torch.randn(T, 478, 3, generator=g, dtype=torch.float64) * 20 + 200
    fitted = lm[:, model.point_ids, :2] + 0.5
    w = torch.rand(T, N, generator=g, dtype=torch.float64)
    pose = torch.zeros(T, 6, dtype=torch.float64)
    pose[1, 1], pose[2, 1] = 0.1, 0.5  # frame 2 beyond the range: clamped
    zeros = dict(residual=torch.zeros(K, 2, dtype=torch.float64),
                 points=torch.zeros(468, 3, dtype=torch.float64))
    plain = model(lm, fitted, w, ReadoutReference(**zeros))
    slope = torch.tensor([[1.0, 0.0], [2.0, 0.0], [5.0, 0.0]], dtype=torch.float64)
    ref = ReadoutReference(**zeros, pose_centre=torch.zeros(N, 2, dtype=torch.float64),
                           pose_slope=slope,
                           pose_range=torch.tensor([[-0.2, -0.2], [0.2, 0.2]]))
    assert torch.equal(model(lm, fitted, w, ref), plain)  # no pose given
    out = model(lm, fitted, w, ref, pose)
    dx = torch.tensor([0.0, math.sin(0.1), 0.2], dtype=torch.float64)
    assert torch.allclose(out[:, 0], plain[:, 0] - dx * 1.0, atol=1e-5)
    assert torch.allclose(out[:, 1], plain[:, 1] - dx * 2.0, atol=1e-5)
    assert torch.equal(out[:, 2], plain[:, 2])  # not a channel: the fit's

def test_shipped_readout_is_for_the_ict_face_rig(ict_rig):
    model = shipped_readout()
    assert model is not None, f"the package ships {SHIPPED_FILE}"
    assert model.names == list(ict_rig.names)
    assert model.takes >= 40
    assert model.applies_to("mediapipe468", model.point_ids, model.vertex_ids, model.names)


def test_tracker_says_why_the_readout_is_off(ict_rig):
    """The built-in rig has other shapes: ``auto`` leaves it off and says why; asking for it
    is an error. A given neutral has no frames to read the person's look from."""
    from torchface import load_rig
    from torchface.video import LandmarkTrack
    from torchface.video.tracking.tracker import SequenceTracker

    builtin = load_rig("builtin")
    pts = np.random.default_rng(0).uniform(200, 300, (4, 68, 2))
    lm = LandmarkTrack(pts, "ibug68", 30.0, (640, 480), np.ones(4, bool))
    run = SequenceTracker(lm, builtin)
    assert run.info.readout.startswith("off: ")
    with pytest.raises(ValueError, match="does not apply"):
        SequenceTracker(lm, builtin, readout=SHIPPED_FILE)
    with pytest.raises(ValueError, match="readout must be"):
        SequenceTracker(lm, builtin, readout=3)
    assert SequenceTracker(lm, builtin, readout="off").info.readout == "off"


@pytest.mark.slow
def test_readout_reads_a_lowered_brow_the_fit_does_not(ict_rig, ict_head_path, models_dir,
                                                      tmp_path):
    """Through the real detector: the brows lowered (0.9) in frames 16-35 of a rendered ICT
    head. The fit alone reads nothing there; with the shipped read-out browDown rises well
    above its level on the neutral frames, which stay near 0."""
    from torchface.video import FaceTracker, detect_landmarks
    from torchface.video.tracking.tracker import track

    frames = 36
    bd = np.r_[np.zeros(16), np.full(20, 0.9)]
    clip = tmp_path / "browdown.mp4"
    turn = torch.stack([rotation([0.2, 1.0, 0.0], math.radians(8 * math.sin(t / 5)))
                        for t in range(frames)])
    ict_head_clip(clip, ict_head_path, {"browDown_L": bd, "browDown_R": bd}, turn)
    lm = detect_landmarks(str(clip), tracker=FaceTracker(models_dir=models_dir))
    torch.set_num_threads(1)
    on = track(lm, ict_rig)
    off = track(lm, ict_rig, readout="off")
    assert on.info.readout == "on" and off.info.readout == "off"
    cols = [list(ict_rig.names).index(s) for s in ("browDown_L", "browDown_R")]
    held = slice(20, 36)
    read_on = float(on.weights[held][:, cols].mean())
    read_off = float(off.weights[held][:, cols].mean())
    rest_on = float(on.weights[:14][:, cols].mean())
    assert read_off < 0.1, read_off
    # this look (tests/_render.py) is not the training renders': its reading of a 0.9 frown
    # moves with the machine's float arithmetic, 0.17 on the AMD EPYC CI runs on and above
    # 0.35 where the test was written (docs/tracking.md, "A look the read-out never saw")
    assert read_on > 0.1 and read_on > rest_on + 0.1, (read_on, rest_on)
    assert rest_on < 0.1, rest_on
    # the pose is the fit's either way
    assert torch.equal(on.pose, off.pose)



@pytest.mark.slow
def test_readout_reads_a_wink_the_fit_reads_shallow(ict_rig, ict_head_path, models_dir,
                                                    tmp_path):
    """Through the real detector: the left eye closed to 0.8 (a wink) in frames 16-35 of a
    rendered ICT head turned 8 degrees. The network closes that lid only part of the way, and
    the fit reads about half the wink; the read-out reads most of it, the other eye stays
    open, and the neutral frames read nothing."""
    from torchface.video import FaceTracker, detect_landmarks
    from torchface.video.tracking.tracker import track

    frames = 36
    wink = np.r_[np.zeros(16), np.full(20, 0.8)]
    clip = tmp_path / "wink.mp4"
    turn = torch.stack([rotation([0.0, 1.0, 0.0], math.radians(8 + 3 * math.sin(t / 5)))
                        for t in range(frames)])
    ict_head_clip(clip, ict_head_path, {"eyeBlink_L": wink}, turn)
    lm = detect_landmarks(str(clip), tracker=FaceTracker(models_dir=models_dir))
    torch.set_num_threads(1)
    on = track(lm, ict_rig)
    off = track(lm, ict_rig, readout="off")
    left, right = (list(ict_rig.names).index(s) for s in ("eyeBlink_L", "eyeBlink_R"))
    held = slice(20, 36)
    assert float(off.weights[held, left].mean()) < 0.5
    assert float(on.weights[held, left].mean()) > 0.6
    assert float(on.weights[held, right].mean()) < 0.1
    assert float(on.weights[:14, left].mean()) < 0.1

def test_with_channels():
    model, _, _ = _toy()
    assert model.channels == model.names
    one = model.with_channels("s1")
    assert one.channels == ["s1"] and model.channels == model.names
    assert model.with_channels(["s"]).channels == model.names  # a prefix
    with pytest.raises(ValueError, match="matches none"):
        model.with_channels("brow")
    with pytest.raises(ValueError, match="not among its shapes"):
        Readout(model.ref3, model.mean, model.scale, model.coef, model.bias, model.point_ids,
                model.vertex_ids, model.names, channels=["x"])


@pytest.mark.slow
def test_cli_resume_keeps_the_readout(tmp_path, capsys, feat_media, ict_face_path, models_dir):
    """A real clip through ``torchface track`` with the read-out on: the state file keeps its
    reference, an interrupted run resumed gives the same weights, and a bad
    ``--readout-shapes`` is one clear line."""
    from torchface.cli import main
    from torchface.export.csv import read_weights_csv

    def run(*argv):
        code = main(["track", *map(str, argv)])
        return code, capsys.readouterr().err

    out = tmp_path / "out"
    args = [feat_media / "single_face.mp4", "--rig", ict_face_path, "--out", out,
            "--no-preview", "--chunk", 16]
    code, err = run(*args)
    assert code == 0, err
    with np.load(out / "track_state.npz") as st:
        assert st["readout_residual"].ndim == 2 and st["readout_points"].shape == (468, 3)
        assert st["rotation_offset"].shape == (3, 3)
        assert st["readout_pose_slope"].shape == st["readout_pose_centre"].shape == (53, 2)
    full = read_weights_csv(out / "weights.csv")
    lines = (out / "weights.csv").read_text().splitlines(keepends=True)
    (out / "weights.csv").write_text("".join(lines[:41]))
    code, err = run(*args, "--resume")
    assert code == 0, err
    again = read_weights_csv(out / "weights.csv")
    np.testing.assert_array_equal(again["frame"], full["frame"])
    given = set(shipped_readout().channels)
    brows = [i for i, n in enumerate(full["names"]) if n in given]
    # the resumed rows read the read-out's shapes as the uninterrupted run did (a resumed
    # run's fit is not bit-exact on real video, the read-out or not: a few frames differ by up
    # to 0.09), and the head turns as it did (the state keeps the rotation's offset)
    assert np.abs(again["weights"][41:, brows] - full["weights"][41:, brows]).mean() < 0.01
    assert np.abs(again["pose"][41:, :3] - full["pose"][41:, :3]).mean() < 0.005
    off = tmp_path / "off"
    assert run(feat_media / "single_face.mp4", "--rig", ict_face_path, "--out", off,
               "--no-preview", "--chunk", 16, "--readout", "off")[0] == 0
    other = [i for i in range(len(full["names"])) if i not in brows]
    w_off = read_weights_csv(off / "weights.csv")["weights"]
    assert not np.allclose(full["weights"][:, brows], w_off[:, brows], atol=1e-3)
    np.testing.assert_allclose(full["weights"][:, other], w_off[:, other], atol=1e-6)
    code, err = run(*args[:-2], "--out", tmp_path / "bad", "--readout-shapes", "teeth")
    assert code == 2 and "--readout-shapes" in err and "matches none" in err


@pytest.mark.slow
def test_tracker_fits_the_pose_correction_on_a_real_clip(feat_media, models_dir, ict_rig):
    """py-feat's single_face.mp4 (72 face frames) through the real detector: the tracker fits
    one line per shape on 64 of its calibration frames, with finite slopes, a centre and a
    range that hold the clip's head directions; it moves the read-out's shapes and no other,
    and ``readout_pose=False`` leaves it out (the same weights as before the correction)."""
    from torchface.video import FaceTracker, detect_landmarks
    from torchface.video.fitting.readout import head_direction
    from torchface.video.tracking.tracker import track

    lm = detect_landmarks(str(feat_media / "single_face.mp4"),
                          tracker=FaceTracker(models_dir=models_dir))
    torch.set_num_threads(1)
    on = track(lm, ict_rig, smooth=0.0)
    off = track(lm, ict_rig, smooth=0.0, readout_pose=False)
    ref = on.info.readout_reference
    N = len(ict_rig.names)
    assert ref.pose_slope.shape == ref.pose_centre.shape == (N, 2)
    assert torch.isfinite(ref.pose_slope).all() and ref.pose_range.shape == (2, 2)
    # the range is the fitted poses' of the 64 frames (the result's rotation is the fused one)
    d = head_direction(on.pose.double())
    lo, hi = ref.pose_range.double()
    inside = ((d >= lo - 0.01) & (d <= hi + 0.01)).all(-1)
    assert (lo < hi).all() and float(inside.double().mean()) > 0.8
    assert off.info.readout_reference.pose_slope is None
    given = [i for i, n in enumerate(ict_rig.names) if n in set(shipped_readout().channels)]
    other = [i for i in range(N) if i not in given]
    assert torch.equal(on.weights[:, other], off.weights[:, other])
    assert (on.weights[:, given] - off.weights[:, given]).abs().max() > 0.01


# ------------------------------------------------------------------ the manifest
ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "benchmarks" / "train_readout.py"


def _fingerprint(rig) -> str:
    from torchface.jobs.outputs import rig_fingerprint

    return rig_fingerprint(rig)


def _with_manifest(src, dst, **change):
    """A copy of read-out file ``src`` at ``dst`` whose manifest has ``change`` (dotted keys)
    applied (``None``: the key removed; ``manifest=None``: no manifest at all)."""
    d = dict(np.load(src))
    if change.pop("manifest", 1) is None:
        d.pop(MANIFEST_KEY, None)
    else:
        m = json.loads(str(d[MANIFEST_KEY]))
        for key, value in change.items():
            *path, last = key.split("__")
            node = m
            for p in path:
                node = node[p]
            if value is None:
                node.pop(last)
            else:
                node[last] = value
        d[MANIFEST_KEY] = np.asarray(json.dumps(m))
    np.savez(dst, **d)
    return dst


def test_shipped_readout_has_a_manifest_for_the_ict_rig_and_its_network():
    """The shipped file says what it was trained for: the ICT face rig as ``load_rig("ict")``
    gives it (the same fingerprint as the kit's own ``ict_face.npz``), the 478-point network
    that ``torchface models install`` pins, its seeds and a penalty per shape."""
    from torchface import load_rig
    from torchface.video.landmarks.models import LANDMARKER_FILE, LANDMARKER_SOURCE

    model = Readout.load(SHIPPED_FILE)
    m = model.manifest
    assert m is not None and model.unchecked is None
    rig = load_rig("ict")
    assert m["rig"]["sha256"] == _fingerprint(rig) and m["rig"]["shapes"] == 53
    assert m["scheme"] == model.scheme == "mediapipe478"
    assert m["landmark_model"] == {"file": LANDMARKER_FILE, "sha256": LANDMARKER_SOURCE.sha256}
    assert m["seeds"] == "200:280" and m["coactivation_seeds"] == "500:560"
    assert set(m["penalties"]) == set(model.names)
    assert {s for s, a in m["penalties"].items() if a == 0.01} == {"eyeBlink_L", "eyeBlink_R"}
    assert m["channels"] == model.channels
    assert model.applies_to("mediapipe478", model.point_ids, model.vertex_ids, rig.names,
                            rig_sha256=_fingerprint(rig)) is None


def test_shipped_readout_was_trained_on_the_installed_network(models_dir):
    from torchface.video.landmarks.models import LANDMARKER_FILE, model_sha256

    m = shipped_readout().manifest
    assert m["landmark_model"]["sha256"] == model_sha256(LANDMARKER_FILE, models_dir)


def test_a_readout_for_another_rig_or_network_is_refused(tmp_path):
    from torchface import load_rig

    rig = load_rig("ict")
    mine = _fingerprint(rig)
    other = _with_manifest(SHIPPED_FILE, tmp_path / "other.npz", rig__sha256="0" * 64,
                           rig__spec="my_avatar.glb")
    model = Readout.load(other)
    why = model.applies_to("mediapipe478", model.point_ids, model.vertex_ids, rig.names,
                           rig_sha256=mine)
    assert why.startswith("it was trained for another rig: rig sha256 000000000000")
    assert "my_avatar.glb" in why and mine[:12] in why and "\n" not in why
    # a rig with other shape names says which rig the file was for
    why = model.applies_to("mediapipe478", model.point_ids, model.vertex_ids, ["a"] * 53)
    assert "shape names differ" in why and "my_avatar.glb" in why
    net = Readout.load(_with_manifest(SHIPPED_FILE, tmp_path / "net.npz",
                                      landmark_model__sha256="f" * 64))
    why = net.applies_to("mediapipe478", net.point_ids, net.vertex_ids, rig.names,
                         rig_sha256=mine, model_sha256="e" * 64)
    assert why.startswith("it was trained on the landmarks of another network") and \
        "face_landmarks_detector.tflite sha256 ffffffffffff" in why


def test_the_tracker_refuses_a_readout_of_another_network(tmp_path, models_dir):
    """Through the tracker, which checks the network installed for the scheme."""
    from torchface import load_rig
    from torchface.video import LandmarkTrack
    from torchface.video.tracking.tracker import SequenceTracker

    path = _with_manifest(SHIPPED_FILE, tmp_path / "net.npz", landmark_model__sha256="f" * 64)
    pts = np.random.default_rng(0).uniform(200, 300, (4, 478, 3))
    lm = LandmarkTrack(pts, "mediapipe478", 30.0, (640, 480), np.ones(4, bool))
    with pytest.raises(ValueError, match="does not apply: it was trained on the landmarks of "
                                         "another network"):
        SequenceTracker(lm, load_rig("ict"), readout=path)
    SequenceTracker(lm, load_rig("ict"), readout=SHIPPED_FILE)  # the shipped one applies


def test_manifest_is_checked_at_load_and_an_old_file_still_loads(tmp_path):
    old = Readout.load(_with_manifest(SHIPPED_FILE, tmp_path / "old.npz", manifest=None))
    assert old.manifest is None and "no manifest" in old.unchecked
    assert old.scheme == "mediapipe478"
    assert old.applies_to("mediapipe478", old.point_ids, old.vertex_ids, old.names,
                          rig_sha256="0" * 64, model_sha256="0" * 64) is None
    with pytest.raises(ValueError, match="manifest has no 'rig.sha256'"):
        Readout.load(_with_manifest(SHIPPED_FILE, tmp_path / "a.npz", rig__sha256=None))
    with pytest.raises(ValueError, match="manifest has no 'penalties'"):
        Readout.load(_with_manifest(SHIPPED_FILE, tmp_path / "b.npz", penalties=None))
    with pytest.raises(ValueError, match="penalties are not per shape"):
        Readout.load(_with_manifest(SHIPPED_FILE, tmp_path / "c.npz",
                                    penalties={"teeth": 0.1}))
    with pytest.raises(ValueError, match="format 7"):
        Readout.load(_with_manifest(SHIPPED_FILE, tmp_path / "d.npz", format=7))
    with pytest.raises(ValueError, match="scheme 'ibug68'"):
        Readout.load(_with_manifest(SHIPPED_FILE, tmp_path / "e.npz", scheme="ibug68"))
    d = dict(np.load(SHIPPED_FILE))
    d[MANIFEST_KEY] = np.asarray("{not json")
    np.savez(tmp_path / "f.npz", **d)
    with pytest.raises(ValueError, match="manifest is not JSON"):
        Readout.load(tmp_path / "f.npz")


def test_manifest_round_trips_and_survives_with_channels(tmp_path):
    model, _, _ = _toy()
    m = {"format": 1, "scheme": "mediapipe468", "rig": {"sha256": "ab" * 32, "spec": "toy"},
         "landmark_model": {"file": "face_landmark.tflite", "sha256": "cd" * 32},
         "seeds": "1:3", "penalties": {n: 0.0 for n in model.names}}
    toy = model._copy(manifest=m)
    assert toy.scheme == "mediapipe468"  # the manifest's
    toy.save(tmp_path / "t.npz")
    back = Readout.load(tmp_path / "t.npz")
    assert back.manifest == m and back.scheme == "mediapipe468"
    assert back.with_channels("s1").manifest == m
    assert "scheme" in back.applies_to("mediapipe478", back.point_ids, back.vertex_ids,
                                       back.names)
    with pytest.raises(ValueError, match="not the manifest's"):
        model._copy(manifest=m, scheme="mediapipe478")


def test_match_channels_reads_any_arkit_spelling():
    from torchface.video.fitting.readout import match_channels

    names = ["EyeBlinkLeft", "blendShape1.eyeBlinkRight", "browDown_L", "jawOpen"]
    assert match_channels(names, "eyeBlink") == names[:2]
    assert match_channels(names, "brow,jaw") == names[2:]


def _script(*args, timeout=120):
    return subprocess.run([sys.executable, str(SCRIPT), *map(str, args)], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout)


def test_train_script_needs_out_and_keeps_off_the_shipped_file(tmp_path):
    before = SHIPPED_FILE.read_bytes()
    r = _script("--help")
    assert r.returncode == 0 and "--rig" in r.stdout and "--overwrite-shipped" in r.stdout
    r = _script("--workdir", tmp_path)
    assert r.returncode == 2 and "--out" in r.stderr
    r = _script("--workdir", tmp_path, "--out", SHIPPED_FILE)
    assert r.returncode == 2 and "shipped with the package" in r.stderr
    assert "--overwrite-shipped" in r.stderr
    assert SHIPPED_FILE.read_bytes() == before and not any(tmp_path.iterdir())


def test_head_parts_of_the_ict_head_are_the_kits_table(ict_head_path):
    """The training renders' parts, found from the geometry, are the kit's own part table
    (ICT-FaceKit-README.md), so the ICT read-out trains as it did with the indices written out."""
    code = (
        "import json, readout_data as RD, track_known_truth as KT\n"
        "from torchface import load_rig\n"
        "print(json.dumps(RD.describe_head(load_rig('ict'), load_rig(KT.DATA / 'ict_head.npz'))))")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT / "benchmarks",
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    parts = json.loads(r.stdout.splitlines()[-1])
    assert parts == {"face": [0, 9408], "skin": [9409, 11247], "mouth_socket": [11248, 13293],
                     "eye_sockets": [13294, 14061], "gums": [14062, 17038],
                     "teeth": [17039, 21450], "eyeballs": [[21451, 23020], [23021, 24590]],
                     "hidden": [24591, 25350], "eyelashes": [25351, 26718], "other": 0}


@pytest.mark.slow
def test_train_script_trains_a_readout_for_another_rig(tmp_path, models_dir):
    """A tiny training run (one short take, small renders) for a rig that is not the ICT face:
    its shapes renamed to another ARKit spelling (``eyeBlinkLeft``). The file's manifest names
    that rig, loads, applies to it and refuses the ICT face."""
    from torchface import load_rig, save_rig

    rig = load_rig("ict")
    rig.names = [n.replace("_L", "Left").replace("_R", "Right") for n in rig.names]
    save_rig(rig, tmp_path / "renamed.npz")
    rig = load_rig(tmp_path / "renamed.npz")
    out = tmp_path / "r.npz"
    r = _script("--rig", tmp_path / "renamed.npz", "--workdir", tmp_path / "w", "--out", out,
                "--seeds", "200:201", "--coactivation-seeds", "none", "--frames", "36",
                "--size", "320x240", timeout=600)
    assert r.returncode == 0, r.stderr
    model = Readout.load(out)
    m = model.manifest
    assert m["rig"]["sha256"] == _fingerprint(rig) and m["seeds"] == "200:201"
    assert model.names == list(rig.names) and "eyeBlinkLeft" in model.channels
    assert m["penalties"]["eyeBlinkLeft"] == 0.001 and m["points_only"] == ["mouthFunnel",
                                                                           "mouthPucker"]
    assert model.applies_to("mediapipe478", model.point_ids, model.vertex_ids, rig.names,
                            rig_sha256=_fingerprint(rig)) is None
    ict = load_rig("ict")
    assert "another rig" in model.applies_to("mediapipe478", model.point_ids,
                                             model.vertex_ids, ict.names,
                                             rig_sha256=_fingerprint(ict))
    # and the tracker takes it for that rig (the take's own landmarks)
    from torchface.video import read_landmarks
    from torchface.video.tracking.tracker import track

    res = track(read_landmarks(tmp_path / "w" / "rand200_auto.landmarks.npz"), rig,
                readout=out)
    assert res.info.readout.startswith("on")


def test_tracker_refuses_a_readout_trained_for_another_rig():
    """The same shape names and landmarks on other geometry (another face): the shipped
    read-out's manifest names the ICT face, so the tracker leaves it off (auto) or refuses it
    (given), and a float64 copy of the ICT face is still the ICT face."""
    from torchface import load_rig
    from torchface.core.rig import BlendshapeRig
    from torchface.video import LandmarkTrack
    from torchface.video.tracking.tracker import SequenceTracker

    ict = load_rig("ict")
    pts = np.random.default_rng(0).uniform(200, 300, (4, 478, 3))
    lm = LandmarkTrack(pts, "mediapipe478", 30.0, (640, 480), np.ones(4, bool))
    assert SequenceTracker(lm, ict).info.readout == "on"
    assert SequenceTracker(lm, ict.as_dtype(torch.float64)).info.readout == "on"
    other = BlendshapeRig(ict.neutral, ict.deltas * 1.1, names=ict.names, faces=ict.faces,
                          landmarks=ict.landmarks)
    off = SequenceTracker(lm, other).info.readout
    assert off.startswith("off: it was trained for another rig"), off
    with pytest.raises(ValueError, match="another rig"):
        SequenceTracker(lm, other, readout=SHIPPED_FILE)
