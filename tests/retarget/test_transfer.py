"""Deformation transfer of the 53 ICT blendshapes onto new faces."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from torchface.core.rig import BlendshapeRig
from torchface.retarget.transfer import (
    deformation_gradients,
    gradient_operator,
    transfer_blendshapes,
)


def _identity(rig, ict_face_path, seed):
    d = np.load(ict_face_path)
    c = np.random.default_rng(seed).standard_normal(d["identity_modes"].shape[0])
    return rig.neutral.double().numpy() + np.einsum("k,kvd->vd", c, d["identity_modes"])


def _magnitude_correlations(src, dst):
    a, b = np.linalg.norm(src, axis=-1), np.linalg.norm(dst, axis=-1)
    return np.array([np.corrcoef(x, y)[0, 1] for x, y in zip(a, b, strict=True)])


def test_onto_the_source_itself_is_the_identity(ict_rig64):
    out = transfer_blendshapes(ict_rig64, ict_rig64.neutral)
    assert out.names == ict_rig64.names and torch.equal(out.faces, ict_rig64.faces)
    assert torch.equal(out.landmarks["ibug68"], ict_rig64.landmarks["ibug68"])
    assert (out.deltas - ict_rig64.deltas).abs().max() < 1e-9


@pytest.mark.slow
def test_new_identity_keeps_the_source_character(ict_rig64, ict_face_path):
    for seed in (0, 1):
        ident = _identity(ict_rig64, ict_face_path, seed)
        out = transfer_blendshapes(ict_rig64, ident)
        src = ict_rig64.deltas.numpy()
        new = out.deltas.numpy()
        corr = _magnitude_correlations(src, new)
        assert corr.min() >= 0.9, ict_rig64.names[int(corr.argmin())]
        # a transfer, not a copy: the shapes follow the new face
        rel = np.linalg.norm(new - src) / np.linalg.norm(src)
        assert 1e-3 < rel < 0.2
        # the deformation gradients of the new shapes are the source's (where the face
        # is smooth): compare the median triangle
        f = ict_rig64.faces.numpy()
        x0 = ict_rig64.neutral
        q_src = deformation_gradients(x0, x0 + ict_rig64.deltas[26], f)
        q_new = deformation_gradients(ident, ident + new[26], f)
        assert np.median(np.linalg.norm(q_src - q_new, axis=(-2, -1))) < 0.05


@pytest.mark.slow
def test_any_frame_and_units(ict_rig64, ict_face_path):
    ident = _identity(ict_rig64, ict_face_path, 3)
    R = Rotation.from_rotvec([0.4, -0.3, 0.2]).as_matrix()
    plain = transfer_blendshapes(ict_rig64, ident)
    moved = transfer_blendshapes(ict_rig64, 10.0 * ident @ R.T + np.array([5.0, -40.0, 2.0]))
    # the same shapes, rotated and in mm
    expect = 10.0 * plain.deltas.numpy() @ R.T
    assert np.abs(moved.deltas.numpy() - expect).max() < 1e-6 * np.abs(expect).max() + 1e-9
    assert moved.units == "unknown" and plain.units == ict_rig64.units


def test_dtype_and_speed_of_the_53_shapes(ict_rig, ict_face_path):
    import time

    ident = torch.tensor(_identity(ict_rig, ict_face_path, 4), dtype=torch.float32)
    t0 = time.perf_counter()
    out = transfer_blendshapes(ict_rig, ident)
    seconds = time.perf_counter() - t0
    assert out.dtype == torch.float32 and out.deltas.shape == ict_rig.deltas.shape
    assert seconds < 30  # seconds, not minutes (about 0.5 s here; benchmarks/transfer.py)


def test_gradient_operator_differentiates_linear_functions(ict_rig64):
    v, f = ict_rig64.neutral.numpy(), ict_rig64.faces.numpy()
    G, area = gradient_operator(v, f)
    a = np.array([0.3, -1.2, 2.0])
    grad = (G @ (v @ a)).reshape(-1, 3)
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    tangential = a - (n @ a)[:, None] * n  # the gradient on a triangle is the tangent part
    ok = area > 1e-6
    assert np.abs(grad[ok] - tangential[ok]).max() < 1e-6


def test_bad_input(ict_rig64):
    with pytest.raises(ValueError, match="9409"):
        transfer_blendshapes(ict_rig64, np.zeros((100, 3)))
    bad = ict_rig64.neutral.clone()
    bad[0, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        transfer_blendshapes(ict_rig64, bad)
    no_faces = BlendshapeRig(ict_rig64.neutral, ict_rig64.deltas[:2])
    with pytest.raises(ValueError, match="triangles"):
        transfer_blendshapes(no_faces, ict_rig64.neutral)
