"""Tracking against known truth: weight error, false activation, jitter and reprojection.

The setup of ``tests/test_sequence.py``: the ICT face rig on another identity (its identity
modes with N(0, 1) coefficients), 180 frames of smooth known weight curves with rests, a moving
head, the 68 landmarks through a 1280x720 pinhole camera with 1.5 px noise; tracked with
``torchface.track`` under several settings.

Usage::

    python benchmarks/track_known_truth.py
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tests.test_sequence import ACTIVE, truth_curves  # noqa: E402
from torchface import load_rig  # noqa: E402
from torchface.synthetic import synthesize_landmarks  # noqa: E402
from torchface.video.tracker import track  # noqa: E402

SETTINGS = [
    ("`smooth=0`", dict(smooth=0)),
    ("`smooth=1` (default)", dict(smooth=1.0)),
    ("`smooth=2`", dict(smooth=2.0)),
    ("`smooth=1, iterations=2`", dict(smooth=1.0, iterations=2)),
    ("`smooth=1, lam=0.01`", dict(smooth=1.0, lam=0.01)),
    ("`smooth=1, lam=0.005`", dict(smooth=1.0, lam=0.005)),
]


def main() -> None:
    npz = ROOT.parent / "shared/data/ict-facekit/ict_face.npz"
    rig = load_rig(npz)
    d = np.load(npz)
    c = np.random.default_rng(1).standard_normal(d["identity_modes"].shape[0])
    person = d["neutral"] + np.einsum("k,kvc->vc", c, d["identity_modes"])
    W, pose = truth_curves(rig)
    lt = synthesize_landmarks(rig, W, pose, noise_px=1.5, neutral=person, seed=2)
    act = [rig.index(n) for n in ACTIVE]
    inact = [i for i in range(rig.num_shapes) if i not in act]
    print(f"{W.shape[0]} frames, {len(act)} active shapes of {rig.num_shapes}\n")
    print("| setting | weight MAE (active shapes) | MAE (all shapes) | mean weight of inactive "
          "shapes | jitter | reprojection (fraction of inter-ocular distance) |")
    print("| --- | --- | --- | --- | --- | --- |")
    for name, kw in SETTINGS:
        r = track(lt, rig, **kw)
        w = r.weights.double().numpy()
        print(f"| {name} | {np.abs(w - W)[:, act].mean():.3f} | {np.abs(w - W).mean():.3f} | "
              f"{w[:, inact].mean():.3f} | {r.jitter():.4f} | {r.reprojection_error():.4f} |")


if __name__ == "__main__":
    main()
