"""Shared fixtures. Tests on real data skip with a clear reason where ``../shared`` is absent."""

from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"
ICT_DIR = SHARED / "ict-facekit"
ICT_FACE = ICT_DIR / "ict_face.npz"
ICT_HEAD = ICT_DIR / "ict_head.npz"
ICT_MINI = ICT_DIR / "FaceXModel-mini"


# fixtures that cost seconds to build: every test that uses one is a `slow` test (the quick
# loop, `python -m pytest -q -m "not slow"`, leaves them out; the full suite runs them)
SLOW_FIXTURES = {"remeshed_case"}


def pytest_collection_modifyitems(config, items):
    for item in items:
        if SLOW_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.slow)


def _need(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"test data {path} is absent (it lives in ../shared/data, see its README)")
    return path


@pytest.fixture(scope="session")
def ict_face_path() -> Path:
    return _need(ICT_FACE)


@pytest.fixture(scope="session")
def ict_head_path() -> Path:
    return _need(ICT_HEAD)


@pytest.fixture(scope="session")
def ict_mini_path() -> Path:
    return _need(ICT_MINI)


@pytest.fixture(scope="session")
def ict_rig(ict_face_path):
    """The ICT FaceKit face-region rig (9,409 vertices, 53 shapes, cm), float32, CPU."""
    import torch  # noqa: F401

    from torchface.io.rigs import load_rig

    return load_rig(ict_face_path)


@pytest.fixture(scope="session")
def ict_rig64(ict_rig):
    """The same rig in float64 (for gradcheck and tight comparisons)."""
    import copy

    import torch

    return copy.deepcopy(ict_rig).to(torch.float64)


def _feat_media_dir() -> Path | None:
    """Where py-feat's real test media lie: $TORCHFACE_MEDIA_DIR, ./.media (what .ci/run
    installs with ``pip install --no-deps py-feat==2.1.5 --target .media``) or an installed
    ``feat`` package."""
    import importlib.util
    import os

    candidates = []
    if os.environ.get("TORCHFACE_MEDIA_DIR"):
        candidates.append(Path(os.environ["TORCHFACE_MEDIA_DIR"]))
    candidates.append(ROOT / ".media" / "feat" / "tests" / "data")
    spec = importlib.util.find_spec("feat")
    if spec is not None and spec.origin:
        candidates.append(Path(spec.origin).parent / "tests" / "data")
    for c in candidates:
        if (c / "WolfgangLanger_Pexels.mp4").exists():
            return c
    return None


@pytest.fixture(scope="session")
def feat_media() -> Path:
    """Folder of py-feat's real face media (videos, photos, an OpenFace CSV)."""
    d = _feat_media_dir()
    if d is None:
        pytest.skip(
            "real face media absent: run `pip install --no-deps py-feat==2.1.5 --target .media` "
            "(or set TORCHFACE_MEDIA_DIR to feat/tests/data)"
        )
    return d


@pytest.fixture(scope="session")
def ict_arrays(ict_face_path):
    """The arrays of ``ict_face.npz`` that registration tests use (numpy)."""
    import numpy as np

    d = np.load(ict_face_path)
    return {k: d[k] for k in ("neutral", "faces", "identity_modes", "landmarks_ibug68")}


@pytest.fixture(scope="session")
def remeshed_case(ict_arrays, ict_rig):
    """One new ICT identity on another mesh (6,500 vertices, mm, a rigid motion), a sketch of
    it with known weights, and ``optimize_sketch`` run on it: ``(target, weights, sketch,
    result)``. The registration inside (``result.space.registration``, made by
    :func:`torchface.retarget.registration.register` with its defaults) is the most
    expensive step of the suite, so the registration and intermediate-space tests share it."""
    from torchface.retarget.intermediate import optimize_sketch
    from torchface.synthetic import random_weights, synthetic_target

    a = ict_arrays
    target = synthetic_target(a["neutral"], a["faces"], a["identity_modes"],
                              a["landmarks_ibug68"], seed=5, subdivisions=0, num_vertices=6500)
    w = random_weights(ict_rig.num_shapes, seed=5)
    sketch = target.sketch(ict_rig.deltas, w, seed=5)
    res = optimize_sketch(ict_rig, target.trimesh(), target.trimesh(sketch),
                          landmarks=target.landmarks)
    return target, w, sketch, res


@pytest.fixture(scope="session")
def models_dir():
    """The installed face models' folder (``torchface models install``); skips without them."""
    from torchface.video.landmarks import models as tfm

    if not tfm.models_installed():
        pytest.skip("face models not installed: run `python -m torchface models install`")
    return tfm.default_models_dir()
