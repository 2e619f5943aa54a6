"""The focal estimate knows when it cannot see: a moving head's frames give the focal length,
a still head's give the field-of-view prior's median, and a clip and its mirror the same
(docs/tracking.md, "The focal estimate when the head barely moves").

Known truth: the ICT rig driven by the tests' weight bumps
(``tests/video/test_sequence.py``'s
``truth_curves``), a different identity, 68 iBUG points through a 1280 x 720 pinhole camera of
known focal length, 1.5 px noise; the calibration frames as the tracker picks them."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from tests.video.test_sequence import truth_curves
from torchface.synthetic import synthesize_landmarks
from torchface.video.tracking.calibration import (
    FOCAL_MIN_INFORMATION,
    FOCAL_PRIOR_MEDIAN,
    FOCAL_PRIOR_SIGMA,
    FocalEvidence,
    calibration_window,
    estimate_focal,
    focal_evidence,
    focal_from_fov,
    focal_prior,
    fov_of_focal,
)
from torchface.video.tracking.tracker import SequenceTracker

SIZE = (1280, 720)
T = 180

#: the iBUG-68 points' left / right counterparts (jaw, brows, nose, eyes, lips)
IBUG68_MIRROR = np.array(
    list(range(16, -1, -1)) + list(range(26, 16, -1)) + [27, 28, 29, 30]
    + [35, 34, 33, 32, 31] + [45, 44, 43, 42, 47, 46] + [39, 38, 37, 36, 41, 40]
    + [54, 53, 52, 51, 50, 49, 48, 59, 58, 57, 56, 55] + [64, 63, 62, 61, 60, 67, 66, 65])


def mirror_track(lt):
    """The landmark track a mirrored camera sees: ``u -> W - u``, left and right swapped."""
    from torchface.video import LandmarkTrack

    lm = np.array(lt.landmarks)[:, IBUG68_MIRROR].copy()
    lm[..., 0] = lt.image_size[0] - lm[..., 0]
    return LandmarkTrack(lm, lt.scheme, lt.fps, lt.image_size, np.array(lt.valid))


@pytest.fixture(scope="module")
def person(ict_rig):
    """Another identity: the ICT neutral plus its identity modes with N(0, 1) coefficients."""
    modes = ict_rig.identity_modes.double().numpy()
    c = np.random.default_rng(1).standard_normal(modes.shape[0])
    return ict_rig.neutral.double().numpy() + np.einsum("k,kvc->vc", c, modes)


def synthetic(rig, person, focal_x: float, motion: float = 1.0, still: bool = False):
    """The tests' weight bumps seen at ``focal_x`` x max(W, H), the head's turns scaled by
    ``motion`` (none: ``still``), its distance by ``focal_x`` (the same face size)."""
    W, pose = truth_curves(rig, T)
    pose = pose.copy()
    if still:
        pose[:, :5] = 0.0
        pose[:, 5] = -60.0
    pose[:, :3] *= motion
    pose[:, 3:] *= focal_x
    return synthesize_landmarks(rig, W, pose, focal=focal_x * max(SIZE), noise_px=1.5,
                                neutral=person, seed=2)


@pytest.fixture(scope="module")
def case(ict_rig, person):
    """``case(focal_x, motion=1.0, still=False, mirrored=False) -> (focal, evidence, run)``
    of the synthetic track (each estimated once per module)."""
    done = {}

    def get(focal_x, motion=1.0, still=False, mirrored=False):
        key = (focal_x, motion, still, mirrored)
        if key not in done:
            lt = synthetic(ict_rig, person, focal_x, motion, still)
            done[key] = evidence(ict_rig, mirror_track(lt) if mirrored else lt)
        return done[key]

    return get


def evidence(rig, lt) -> tuple[float, FocalEvidence, SequenceTracker]:
    """The tracker's calibration frames of ``lt`` through :func:`estimate_focal`."""
    run = SequenceTracker(lt, rig)
    pending = calibration_window(run.stream.points(0), run.options)
    P, valid = run._stack(pending)
    f = estimate_focal(run.solver, torch.from_numpy(P)[torch.from_numpy(valid)],
                       run.stream.image_size)
    return f, run.solver.focal_evidence, run


@pytest.mark.parametrize("focal_x", [0.7, 1.6])
def test_a_moving_head_gives_the_focal_length(case, focal_x):
    truth = focal_x * max(SIZE)
    f, ev, run = case(focal_x, motion=2.0)
    assert ev.source == "data" and ev.information >= FOCAL_MIN_INFORMATION, ev
    assert abs(f / truth - 1) < 0.10, (f, truth)
    assert f == ev.focal and float(run.solver.camera[0, 0]) == pytest.approx(f, rel=1e-6)
    assert ev.sigma_log < FOCAL_PRIOR_SIGMA and len(ev.errors) == len(ev.grid) == 9


def test_the_tests_track_gives_the_focal_length(case):
    # the head motion of tests/video/test_sequence.py (yaw +-17, pitch +-9 degrees)
    f, ev, _ = case(1.0)
    assert ev.source == "data", ev
    assert abs(f / 1280 - 1) < 0.10, f


@pytest.mark.parametrize("focal_x", [0.7, 1.0])
def test_a_still_head_takes_the_prior(case, focal_x):
    f, ev, _ = case(focal_x, still=True)
    assert ev.source == "prior" and ev.information < FOCAL_MIN_INFORMATION, ev
    assert f == focal_prior(SIZE) == FOCAL_PRIOR_MEDIAN * 1280
    assert ev.sigma_log == FOCAL_PRIOR_SIGMA


@pytest.mark.parametrize("head", ["moving", "still"])
def test_a_clip_and_its_mirror_agree(case, head):
    args = (1.6, 2.0, False) if head == "moving" else (1.0, 1.0, True)
    f, ev, _ = case(*args)
    fm, evm, _ = case(*args, mirrored=True)
    assert ev.source == evm.source == ("data" if head == "moving" else "prior")
    assert abs(fm / f - 1) < 0.05, (f, fm)


def test_mirror_track_is_a_mirror(ict_rig, person):
    lt = synthetic(ict_rig, person, 1.0, motion=2.0)
    twice = mirror_track(mirror_track(lt))
    np.testing.assert_allclose(twice.landmarks, lt.landmarks, atol=1e-3)
    assert sorted(IBUG68_MIRROR) == list(range(68))
    assert (IBUG68_MIRROR[IBUG68_MIRROR] == np.arange(68)).all()
    m = mirror_track(lt).landmarks
    # the left eye's outer corner of the mirror is where the right one's was, flipped
    assert abs(m[0, 36, 0] - (1280 - lt.landmarks[0, 45, 0])) < 1e-3


def test_no_frames_and_the_field_of_view(ict_rig):
    from torchface.video.fitting.solver import SequenceSolver

    sol = SequenceSolver(ict_rig, "ibug68", SIZE)
    ev = focal_evidence(sol, torch.zeros(0, 68, 2), SIZE)
    assert ev.source == "prior" and ev.focal == focal_prior(SIZE) and ev.frames == 0
    assert float(sol.camera[0, 0]) == pytest.approx(focal_prior(SIZE))
    assert math.isnan(ev.least_error) and ev.as_dict()["grid"] == list(ev.grid)
    for fov in (30.0, 53.0, 75.0):
        assert fov_of_focal(focal_from_fov(fov, SIZE), SIZE) == pytest.approx(fov)
    assert ev.fov(SIZE) == pytest.approx(2 * math.degrees(math.atan(0.5 / FOCAL_PRIOR_MEDIAN)))


def test_a_real_clip_and_its_flipped_frames_agree(feat_media, models_dir, ict_rig):
    """py-feat's ``single_face.mp4`` (a still, frontal head) and the same frames flipped
    before the landmark network: the prior, both."""
    import cv2

    from torchface.video import detect_landmarks, open_frames

    clip = feat_media / "single_face.mp4"
    frames = open_frames(clip)
    flipped = np.stack([cv2.flip(image, 1) for _, _, image in frames])
    out = []
    for source in (clip, flipped):
        lt = detect_landmarks(source, progress=False)
        lt.fps = frames.fps
        out.append(evidence(ict_rig, lt)[:2])
    (f, ev), (fm, evm) = out
    assert ev.source == evm.source == "prior", (ev, evm)
    assert abs(fm / f - 1) < 0.05, (f, fm)
