"""One TrackOptions (checked, shared by track(), SequenceTracker and the command's flags) and
one Calibration (fitted once, saved as track_state.npz, given back to a later run)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from torchface.video.tracking.calibration import Calibration
from torchface.video.tracking.options import TrackOptions


@pytest.mark.parametrize("bad,message", [
    (dict(smooth=-1), "smooth must be >= 0"),
    (dict(smooth=float("nan")), "smooth must be a finite number"),
    (dict(fit="newton"), "fit must be one of"),
    (dict(focal=0.0), "focal must be > 0"),
    (dict(iterations=2.5), "iterations must be an integer"),
    (dict(focal=800.0, fov=60.0), "focal or fov, not both"),
    (dict(neutral_frames="9:3"), "0 <= A < B"),
    (dict(neutral_frames="a:b"), "two frame numbers"),
    (dict(calibration_frames=0), "calibration_frames must be >= 1"),
])
def test_options_refuse_what_is_out_of_range(bad, message):
    with pytest.raises(ValueError, match=message):
        TrackOptions(**bad)


def test_options_parse_spans_and_name_unknown_fields():
    assert TrackOptions(neutral_frames="2:7").neutral_frames == (2, 7)
    assert TrackOptions.of(None, smooth=3).smooth == 3
    with pytest.raises(TypeError, match="smoth"):
        TrackOptions.of(None, smoth=3)
    # what decides the numbers goes to run.json; the batch size does not
    js = TrackOptions().to_json()
    assert "chunk_size" not in js and js["fit"] == "joint"


def test_every_option_is_a_flag_of_track_with_the_same_default():
    """The command's flags are made from the fields: each field has one, and parsing no flag
    gives the defaults; a flag sets its field."""
    from torchface.cli import build_parser
    from torchface.cli.track import track_job

    parser = build_parser()
    args = parser.parse_args(["track", "clip.mp4", "--out", "o"])
    assert track_job(args).options == TrackOptions()
    argv = ["track", "clip.mp4", "--out", "o", "--smooth", "2.5", "--no-refit", "--fit",
            "blocks", "--readout-pose", "off", "--neutral-frames", "3:9", "--chunk", "64",
            "--no-focal-estimate", "--fov", "55"]
    got = track_job(parser.parse_args(argv)).options
    assert got == TrackOptions(smooth=2.5, refit=False, fit="blocks", readout_pose=False,
                               neutral_frames=(3, 9), chunk_size=64, estimate_focal=False,
                               fov=55.0)
    flags = {a.dest for a in parser._subparsers._group_actions[0].choices["track"]._actions}
    assert {f.name for f in dataclasses.fields(TrackOptions)} <= flags


def _clip(ict_rig, T=60, seed=3):
    from torchface.synthetic import synthesize_landmarks

    g = torch.Generator().manual_seed(seed)
    W = torch.zeros(T, ict_rig.num_shapes)
    W[20:45, :8] = 0.6 * torch.rand(8, generator=g)
    pose = torch.zeros(T, 6)
    pose[:, 1] = torch.linspace(-0.2, 0.2, T)
    pose[:, 5] = -60.0
    return synthesize_landmarks(ict_rig, W, pose, image_size=(640, 480), noise_px=0.5, seed=seed)


def test_options_value_and_overrides_track_the_same(ict_rig):
    from torchface import track

    lm = _clip(ict_rig)
    a = track(lm, ict_rig, TrackOptions(smooth=2.0, rotation="fit"))
    b = track(lm, ict_rig, smooth=2.0, rotation="fit")
    assert torch.equal(a.weights, b.weights) and torch.equal(a.pose, b.pose)
    c = track(lm, ict_rig, TrackOptions(smooth=2.0), rotation="fit")
    assert torch.equal(a.weights, c.weights)


def test_calibration_saved_and_given_back_tracks_the_same(ict_rig, tmp_path):
    """A run's calibration, written as track_state.npz and read back, tracks the clip to the
    same weights without calibrating again."""
    from torchface import track

    lm = _clip(ict_rig)
    first = track(lm, ict_rig, rotation="fit")
    cal = first.info.calibration
    assert isinstance(cal, Calibration) and cal.neutral.shape == first.neutral.shape
    assert cal.focal_source in ("estimated", "prior")
    path = tmp_path / "track_state.npz"
    cal.save(path, scheme=first.info.scheme, fps=first.info.fps,
             image_size=first.info.image_size, options=TrackOptions().to_json())
    back = Calibration.load(path, ict_rig.dtype)
    assert torch.equal(back.neutral, cal.neutral) and torch.equal(back.camera, cal.camera)
    again = track(lm, ict_rig, rotation="fit", calibration=back)
    assert again.info.neutral_frames is None  # nothing re-estimated
    assert float((again.weights - first.weights).abs().max()) < 1e-5
    # a neutral from another clip: its camera left out, so this clip's own is used
    other = Calibration.load(path, ict_rig.dtype, camera=False)
    assert other.camera is None and other.rotation_offset is None
    with np.load(path) as st:
        assert {"neutral", "camera", "options_json", "scheme"} <= set(st.files)
