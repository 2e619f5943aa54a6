"""Peak memory of ``torchface track --no-preview`` on a landmark file does not grow with its
length: the landmark file is read frame by frame and the exports are written from weights.csv
block by block.

Run as a script for the numbers at 10k, 50k and 100k frames::

    PYTHONPATH=. python tests/io/test_hardening_memory.py 10000 50000 100000
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]


def make_track(path: Path, T: int) -> Path:
    """A known-truth iBUG-68 track of the built-in rig, ``T`` frames."""
    from torchface.builtin import load_builtin_rig
    from torchface.synthetic import synthesize_landmarks
    from torchface.video import write_landmarks

    rig = load_builtin_rig()
    t = np.arange(T) / 30.0
    W = np.zeros((T, rig.num_shapes))
    for j in range(6):
        W[:, 5 * j] = 0.5 + 0.5 * np.sin(t * (0.3 + 0.17 * j))
    pose = np.zeros((T, 6))
    pose[:, 1] = 0.2 * np.sin(0.5 * t)
    pose[:, 5] = -55.0
    return write_landmarks(path, synthesize_landmarks(rig, W, pose, image_size=(640, 480),
                                                      noise_px=0.3))


def peak_rss_mb(source: Path, out: Path, *extra: str) -> float:
    """Peak resident memory (MB) of one ``torchface track --no-preview`` process."""
    code = ("import resource, subprocess, sys; "
            "r = subprocess.run(sys.argv[1:]); "
            "print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss); "
            "sys.exit(r.returncode)")
    cmd = [sys.executable, "-c", code, sys.executable, "-m", "torchface", "track", str(source),
           "--out", str(out), "--no-preview", *extra]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
    return int(r.stdout.strip().splitlines()[-1]) / 1024.0


@pytest.mark.slow
def test_peak_memory_flat_in_track_length(tmp_path):
    # the fixed alternation, one pass, no smoothing: the same memory path at a fraction of the
    # joint fit's compute
    fast = ("--fit", "alternate", "--iterations", "1", "--smooth", "0")
    short = peak_rss_mb(make_track(tmp_path / "a.npz", 2_000), tmp_path / "a", *fast)
    long = peak_rss_mb(make_track(tmp_path / "b.npz", 20_000), tmp_path / "b", *fast)
    # before streaming, 18,000 more frames cost ~30 MB (~10 %); now ~1 MB
    assert long <= 1.05 * short, (short, long)


if __name__ == "__main__":
    sizes = [int(a) for a in sys.argv[1:]] or [10_000, 50_000, 100_000]
    with tempfile.TemporaryDirectory() as d:
        for T in sizes:
            src = make_track(Path(d) / f"lm{T}.npz", T)
            print(f"{T} frames: peak RSS {peak_rss_mb(src, Path(d) / f'out{T}'):.0f} MB",
                  flush=True)
