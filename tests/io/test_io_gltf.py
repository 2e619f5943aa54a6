"""glTF / GLB rigs: morph targets written from the ICT rig (float and KHR_mesh_quantization,
under a node transform) read back exactly and fit as the rig does."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from torchface.io.gltf import gltf_meshes, read_gltf_rig
from torchface.io.gltf_write import write_morph_gltf
from torchface.io.rigs import load_rig

#: a node transform: rotation, uniform scale 2, translation (metres)
M = np.eye(4)
M[:3, :3] = Rotation.from_rotvec([0.3, -0.2, 0.1]).as_matrix() * 2.0
M[:3, 3] = [0.1, 1.6, -0.3]


@pytest.fixture(scope="module")
def metres(ict_rig):
    return (ict_rig.neutral.double().numpy() * 0.01, ict_rig.deltas.double().numpy() * 0.01,
            ict_rig.faces.numpy(), list(ict_rig.names))


@pytest.fixture(scope="module")
def quantised(metres, tmp_path_factory):
    v, d, f, names = metres
    p = tmp_path_factory.mktemp("gltf") / "head.glb"
    return write_morph_gltf(p, v, d, f, names, quantize=True, matrix=M, extra_meshes=2)


def test_quantised_glb_reads_back(metres, quantised):
    v, d, f, names = metres
    assert gltf_meshes(quantised) == [("face", 53, len(v)), ("extra0", 0, 3), ("extra1", 0, 3)]
    rig = load_rig(quantised)
    assert rig.names == names and rig.units == "m" and torch.equal(rig.faces, torch.as_tensor(f))
    # int16 steps of a 0.1 m half-extent, doubled by the node's scale: ~3 um
    assert np.abs(rig.neutral.double().numpy() - v).max() < 1e-5
    assert np.abs(rig.deltas.double().numpy() - d).max() < 1e-5


def test_float_gltf_with_data_uri_reads_back(metres, tmp_path):
    v, d, f, names = metres
    p = write_morph_gltf(tmp_path / "head.gltf", v[:, :], d[:5], f, names[:5], matrix=M)
    data = read_gltf_rig(p)
    assert data["mesh"] == "face" and data["names"] == names[:5]
    np.testing.assert_allclose(data["neutral"], v, atol=1e-6)
    np.testing.assert_allclose(data["deltas"], d[:5], atol=1e-7)


def test_quantised_glb_fits_on_the_full_mesh(quantised):
    from tests._sketches import known_au_sketches
    from torchface.core.fit import fit_weights

    rig = load_rig(quantised)
    size = float((rig.neutral.amax(0) - rig.neutral.amin(0)).norm())
    W, S = known_au_sketches(rig, 40, seed=3, noise=0.0013 * size, twist=0.0078 * size)
    est = fit_weights(rig, S)
    a, b = W > 0.05, est > 0.05
    f1 = 2 * float((a & b).sum()) / float(a.sum() + b.sum())
    mae = float((est - W).abs().mean())
    assert f1 >= 0.95 and mae <= 0.03, (f1, mae)


def test_mesh_choice_and_errors(metres, quantised, tmp_path):
    v, d, f, names = metres
    with pytest.raises(ValueError, match="no mesh named 'head'.*face \\(53 targets\\)"):
        load_rig(quantised, mesh="head")
    with pytest.raises(ValueError, match="mesh 'extra0' has no morph targets"):
        load_rig(quantised, mesh="extra0")
    assert load_rig(quantised, mesh="face").num_shapes == 53
    # a target that moves nothing loads, with a warning naming it
    d2 = d[:3].copy()
    d2[1] = 0
    p = write_morph_gltf(tmp_path / "z.glb", v, d2, f, names[:3])
    with pytest.warns(UserWarning, match=f"1 shape.*{names[1]}"):
        load_rig(p)
    # a glTF without morph targets says so
    import pygltflib

    g = pygltflib.GLTF2().load_binary(str(p))
    g.meshes[0].primitives[0].targets = []
    g.save_binary(str(tmp_path / "plain.glb"))
    with pytest.raises(ValueError, match="plain.glb: no mesh has morph targets"):
        load_rig(tmp_path / "plain.glb")
    (tmp_path / "junk.glb").write_bytes(b"glTF\x02\x00\x00\x00" + b"\xff" * 40)
    with pytest.raises(ValueError, match="junk.glb: cannot read as glTF"):
        load_rig(tmp_path / "junk.glb")


def test_cli_info_and_fit_on_a_glb(quantised, tmp_path, capsys):
    from torchface.cli import main
    from torchface.io.obj import write_obj

    assert main(["info", str(quantised)]) == 0
    out = capsys.readouterr().out
    assert "shapes:    53" in out and "units:     m" in out
    assert "0.00 m" not in out  # metre rigs print in a precision that shows them
    rig = load_rig(quantised)
    w = torch.zeros(rig.num_shapes)
    w[rig.index("jawOpen")], w[rig.index("eyeBlink_L")] = 0.7, 0.5
    write_obj(tmp_path / "sketch.obj", rig(w), rig.faces, precision=8)
    assert main(["fit", "--rig", str(quantised), "--sketch", str(tmp_path / "sketch.obj"),
                 "--gamma", "0", "--out", str(tmp_path / "out")]) == 0
    out = capsys.readouterr().out
    assert "jawOpen" in out and "eyeBlink_L" in out
