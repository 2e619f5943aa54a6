"""The shipped tracking face and avatars driven from it (``torchface.retarget.drive``,
``torchface track --rig AVATAR --drive ...``)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from torchface.cli import main
from torchface.core.rig import BlendshapeRig
from torchface.names import ARKIT_SHAPES, arkit_name
from torchface.retarget.drive import arkit_map, choose_mode, plan_drive


@pytest.fixture(scope="module")
def tracking():
    import torchface

    return torchface.load_rig("ict")


def _sparse_weights(n, T=400, seed=0):
    g = torch.Generator().manual_seed(seed)
    w = torch.zeros(T, n)
    for i in range(T):
        k = torch.randperm(n, generator=g)[:3]
        w[i, k] = torch.rand(3, generator=g)
    return w


def test_shipped_tracking_face_is_the_kits_face(tracking, ict_rig):
    from torchface.builtin.ict import ICT_LICENSE

    assert tracking.names == ict_rig.names and tracking.units == "cm"
    for k in ("neutral", "deltas", "faces"):
        assert torch.equal(getattr(tracking, k), getattr(ict_rig, k)), k
    assert torch.equal(tracking.landmarks["ibug68"], ict_rig.landmarks["ibug68"])
    # identity modes in float16: 3 significant digits of modes up to a few cm
    scale = ict_rig.identity_modes.abs().max()
    assert (tracking.identity_modes - ict_rig.identity_modes).abs().max() < 1e-3 * scale
    text = ICT_LICENSE.read_text()
    assert "MIT License" in text and "USC Institute for Creative Technologies" in text


def test_shipped_tracking_face_refuses_a_damaged_file(tmp_path, monkeypatch):
    import torchface.builtin.ict as ict

    bad = tmp_path / "ict_face.npz"
    data = bytearray(ict.ICT_PATH.read_bytes())
    data[len(data) // 2] ^= 0xFF
    bad.write_bytes(bytes(data))
    monkeypatch.setattr(ict, "ICT_PATH", bad)
    ict._checked_rig.cache_clear()
    try:
        with pytest.raises(ValueError, match="damaged.*reinstall"):
            ict.load_ict_rig()
        monkeypatch.setattr(ict, "ICT_PATH", tmp_path / "gone.npz")
        with pytest.raises(FileNotFoundError, match="missing"):
            ict.load_ict_rig()
    finally:
        ict._checked_rig.cache_clear()


def _renamed(rig, names, **kw):
    return BlendshapeRig(rig.neutral, rig.deltas, rig.faces, names, dict(rig.landmarks), **kw)


def test_names_drive_matches_every_spelling(tracking):
    """An avatar whose shapes are the tracking face's under Apple's names with a Maya prefix
    takes exactly the tracking face's weights; unsided browInnerUp the mean of both sides."""
    names = []
    for n in tracking.names:
        a = arkit_name(n) or n
        names.append(f"blendShape1.{a[0].upper()}{a[1:]}")
    avatar = _renamed(tracking, names, units="cm")
    driver = plan_drive(tracking, avatar)
    assert driver.mode == "names" and choose_mode(avatar.names) == "names"
    w = _sparse_weights(tracking.num_shapes)
    out = driver(w)
    for i, n in enumerate(tracking.names):
        if arkit_name(n) is not None:
            torch.testing.assert_close(out[:, i], w[:, i], rtol=0, atol=1e-6)
    # an ARKit avatar with Apple's 52 shapes: browInnerUp from both of ICT's sides
    arkit = BlendshapeRig(tracking.neutral, tracking.deltas[:52], tracking.faces,
                          list(ARKIT_SHAPES), {}, units="cm")
    M = arkit_map(tracking.names, arkit.names)
    bi = ARKIT_SHAPES.index("browInnerUp")
    sides = [tracking.names.index("browInnerUp_L"), tracking.names.index("browInnerUp_R")]
    assert M[bi, sides].tolist() == [0.5, 0.5] and float(M[bi].sum()) == 1.0
    rep = plan_drive(tracking, arkit, "names").report
    assert len(rep.matched) == 51 and rep.unmatched == ["tongueOut"]  # ICT has no tongue


def test_facs_drive_of_the_builtin_rig(tracking):
    import torchface

    builtin = torchface.load_rig("builtin")
    driver = plan_drive(tracking, builtin)
    assert driver.mode == "facs"
    assert {"AU23", "AU25", "AU38"} <= set(driver.report.unmatched)
    w = _sparse_weights(tracking.num_shapes)
    out = driver(w)
    assert ((out >= 0) & (out <= 1)).all()
    blink = tracking.names.index("eyeBlink_L")
    torch.testing.assert_close(out[:, builtin.names.index("AU45L")], w[:, blink])
    # batched, dtype and NaN rows follow the input
    w64 = w.double().reshape(4, 100, -1).clone()
    w64[0, 0] = float("nan")
    o64 = driver(w64)
    assert o64.dtype == torch.float64 and o64.shape == (4, 100, builtin.num_shapes)
    assert torch.isnan(o64[0, 0]).all() and torch.isfinite(o64[1:]).all()
    with pytest.raises(ValueError, match="53"):
        driver(torch.zeros(3, 10))


def test_names_drive_refuses_names_it_does_not_know(tracking):
    avatar = _renamed(tracking, [f"shape_{k:02d}" for k in range(tracking.num_shapes)])
    assert choose_mode(avatar.names) == "transfer"
    with pytest.raises(ValueError, match="ARKit name"):
        plan_drive(tracking, avatar, "names")
    with pytest.raises(ValueError, match="unknown drive mode"):
        plan_drive(tracking, avatar, "direct")


@pytest.fixture(scope="module")
def remeshed_avatar(tracking):
    """A re-meshed ICT identity in mm, its shapes carried by the re-meshing and renamed:
    the tracking face's shape k is the avatar's shape k."""
    from torchface.synthetic import synthetic_target

    t = synthetic_target(tracking.neutral, tracking.faces, tracking.identity_modes,
                         tracking.landmarks["ibug68"], seed=3, subdivisions=0,
                         num_vertices=6000, rotation_deg=0.0, translation=0.0)
    S = t.remesh
    neutral = S @ t.truth
    d = tracking.deltas.double().numpy()
    deltas = np.stack([S @ (t.scale * (t.identity + d[k])) - neutral for k in range(len(d))])
    return BlendshapeRig(torch.as_tensor(neutral), torch.as_tensor(deltas),
                         torch.as_tensor(t.faces), [f"shape_{k:02d}" for k in range(len(d))],
                         {}, units="mm").float()


@pytest.mark.slow
def test_transfer_drive_recovers_the_shapes_of_a_remeshed_face(tracking, remeshed_avatar,
                                                                 tmp_path, monkeypatch,
                                                                 models_dir):
    (tmp_path / "models").symlink_to(models_dir)  # a fresh cache, the installed models
    monkeypatch.setenv("TORCHFACE_HOME", str(tmp_path))
    driver = plan_drive(tracking, remeshed_avatar)
    assert driver.mode == "transfer" and not driver.report.cached
    assert 8.0 < driver.scale < 12.0  # cm -> mm, from the registration
    w = _sparse_weights(tracking.num_shapes, seed=1)
    out = driver(w)
    assert ((out >= 0) & (out <= 1)).all()
    err = (out - w).abs()
    assert float(err[w > 0].mean()) < 0.07 and float(err.mean()) < 0.012, (
        float(err[w > 0].mean()), float(err.mean()))
    again = plan_drive(tracking, remeshed_avatar)
    assert again.report.cached
    torch.testing.assert_close(again(w), out)


def test_tracking_rigs_of_the_command(tracking):
    from torchface.retarget.drive import tracking_rigs

    rig, driver = tracking_rigs()
    assert driver is None and rig.names == tracking.names
    rig, driver = tracking_rigs("builtin")
    assert rig.names == tracking.names and driver.mode == "facs"
    rig, driver = tracking_rigs("builtin", drive="direct")
    assert driver is None and rig.names[0].startswith("AU")
    with pytest.raises(ValueError, match="drive mode"):
        tracking_rigs("builtin", drive="bones")


def _run(capsys, *argv):
    code = main(["track", *map(str, argv)])
    cap = capsys.readouterr()
    return code, cap.out, cap.err


@pytest.fixture(scope="module")
def face_file(tracking, tmp_path_factory):
    from torchface.synthetic import synthesize_landmarks
    from torchface.video import write_landmarks

    T = 40
    W = torch.zeros(T, tracking.num_shapes)
    blink = [tracking.names.index("eyeBlink_L"), tracking.names.index("eyeBlink_R")]
    W[10:30, blink] = torch.linspace(0, 1, 20)[:, None]
    W[:, tracking.names.index("jawOpen")] = torch.linspace(0, 0.6, T)
    pose = torch.zeros(T, 6)
    pose[:, 5] = -60.0
    lt = synthesize_landmarks(tracking, W, pose, noise_px=0.5, seed=3)
    return W, write_landmarks(tmp_path_factory.mktemp("lm") / "face.npz", lt)


def test_track_drives_the_builtin_rig(tmp_path, capsys, face_file):
    """``--rig builtin``: tracked on the tracking face, the built-in rig's AUs in weights.csv,
    the tracking face's shapes in face_weights.csv and live_link.csv, the mode in run.json;
    a resume after the two CSVs were cut at different rows continues both in step."""
    from torchface.builtin import load_builtin_rig
    from torchface.export.csv import read_weights_csv

    _, path = face_file
    out = tmp_path / "out"
    code, _, err = _run(capsys, path, "--rig", "builtin", "--out", out, "--no-preview",
                        "--chunk", 16)
    assert code == 0, err
    assert "driving builtin by facs" in err
    avatar, face = read_weights_csv(out / "weights.csv"), read_weights_csv(out / "face_weights.csv")
    builtin = load_builtin_rig()
    assert avatar["names"] == builtin.names and face["names"][0] == "browDown_L"
    i45, ib = builtin.names.index("AU45L"), face["names"].index("eyeBlink_L")
    np.testing.assert_allclose(avatar["weights"][:, i45], face["weights"][:, ib], atol=1e-6)
    assert face["weights"][20:30, ib].mean() > 0.5 > face["weights"][:8, ib].mean() + 0.3
    np.testing.assert_allclose(avatar["pose"][:, :3], face["pose"][:, :3])
    assert (out / "live_link.csv").exists() and (out / "animation.glb").exists()
    run = json.loads((out / "run.json").read_text())
    assert run["drive"]["mode"] == "facs" and "AU23" in run["drive"]["unmatched"]

    # killed between the two writes: the tracking face's CSV ahead of the avatar's
    lines = (out / "weights.csv").read_text().splitlines(keepends=True)
    (out / "weights.csv").write_text("".join(lines[:20]))
    code, _, err = _run(capsys, path, "--rig", "builtin", "--out", out, "--no-preview",
                        "--chunk", 16, "--resume")
    assert code == 0, err
    a2, f2 = read_weights_csv(out / "weights.csv"), read_weights_csv(out / "face_weights.csv")
    np.testing.assert_array_equal(a2["frame"], np.arange(40))
    np.testing.assert_array_equal(f2["frame"], np.arange(40))
    np.testing.assert_allclose(a2["weights"][:, i45], f2["weights"][:, ib], atol=1e-6)


@pytest.mark.slow
def test_track_a_real_clip_with_nothing_but_the_package(tmp_path, capsys, feat_media,
                                                          models_dir, monkeypatch):
    """The README's command as a fresh user runs it, from a folder with nothing in it: the
    shipped tracking face, the read-out on, shut eyes read as a blink, the laugh's smile
    above the crying's."""
    from torchface.export.csv import read_weights_csv

    clip = feat_media / "WolfgangLanger_Pexels.mp4"
    monkeypatch.chdir(tmp_path)
    code, _, err = _run(capsys, clip, "--out", "wolfgang", "--no-preview")
    assert code == 0, err
    d = read_weights_csv(tmp_path / "wolfgang" / "weights.csv")
    names = d["names"]
    W = d["weights"]
    blink = W[20:60][:, [names.index("eyeBlink_L"), names.index("eyeBlink_R")]].mean()
    smile = [names.index("mouthSmile_L"), names.index("mouthSmile_R")]
    assert blink >= 0.7, blink
    assert W[300:450][:, smile].mean() > W[20:100][:, smile].mean()
    with np.load(tmp_path / "wolfgang" / "track_state.npz") as st:
        assert "readout_mean" in st.files or any(k.startswith("readout_") for k in st.files)
    run = json.loads((tmp_path / "wolfgang" / "run.json").read_text())
    assert run["rig"]["spec"] == "ict" and run["drive"]["mode"] == "none"
    # the built-in rig driven from it (as --rig builtin writes it): shut eyes close its lids
    import torchface

    builtin = torchface.load_rig("builtin")
    au = plan_drive(torchface.load_rig("ict"), builtin)(torch.as_tensor(W)).numpy()
    lids = [builtin.names.index("AU45L"), builtin.names.index("AU45R")]
    assert au[20:60][:, lids].mean() >= 0.6


@pytest.mark.slow
def test_builtin_rig_driven_from_a_face_at_rest(tmp_path, capsys, feat_media, models_dir):
    """single_face.mp4 holds a man at rest for its first 16 frames (viewed), then smiling:
    the built-in rig driven from it rests there, nothing near a bound, and smiles after."""
    from torchface.export.csv import read_weights_csv

    out = tmp_path / "sf"
    code, _, err = _run(capsys, feat_media / "single_face.mp4", "--rig", "builtin", "--out",
                        out, "--no-preview")
    assert code == 0, err
    d = read_weights_csv(out / "weights.csv")
    W, names = d["weights"], d["names"]
    assert W[:16].max() < 0.5 and not (W[:16] >= 0.999).any(), W[:16].max()
    smile = [names.index("AU12L"), names.index("AU12R")]
    assert W[30:70][:, smile].mean() > 0.8 > W[:16][:, smile].max() + 0.5


def test_track_drives_an_arkit_gltf_avatar(tmp_path, capsys, face_file, remeshed_avatar):
    """A glTF avatar with Apple's ARKit names behind a Maya prefix, in centimetres written as
    glTF metres: the units warning names the fix, ``--units cm`` takes it, the names path
    drives it, and the outputs are in its terms (its names in weights.csv, its mesh and
    morph targets in animation.glb)."""
    from torchface.export.csv import read_weights_csv
    from torchface.export.gltf import write_animation_glb
    from torchface.io.rigs import load_rig

    W_true, path = face_file
    src = remeshed_avatar
    cm = BlendshapeRig(src.neutral / 10, src.deltas / 10, src.faces,
                       ["blendShape1." + (arkit_name(n) or n) for n in _ict_names()], {},
                       units="m")  # centimetre numbers, written as glTF's metres unscaled
    glb = write_animation_glb(tmp_path / "avatar.glb", cm, np.zeros((1, cm.num_shapes)),
                              fps=30.0)
    with pytest.warns(UserWarning, match="centimetres"):
        load_rig(glb)
    out = tmp_path / "out"
    code, _, err = _run(capsys, path, "--rig", glb, "--units", "cm", "--out", out,
                        "--no-preview")
    assert code == 0, err
    assert "by names" in err and "looks like" not in err
    avatar = read_weights_csv(out / "weights.csv")
    face = read_weights_csv(out / "face_weights.csv")
    assert avatar["names"] == cm.names
    i, j = cm.names.index("blendShape1.jawOpen"), face["names"].index("jawOpen")
    np.testing.assert_allclose(avatar["weights"][:, i], face["weights"][:, j], atol=1e-6)
    assert np.corrcoef(avatar["weights"][:, i], W_true[:, j].numpy())[0, 1] > 0.9
    # the pose's translation in the avatar's units (cm, as the tracking face's)
    np.testing.assert_allclose(avatar["pose"], face["pose"], atol=1e-5)
    back = load_rig(out / "animation.glb")  # the export in true metres: no warning
    assert back.names == cm.names and back.num_vertices == cm.num_vertices
    ext = lambda v: v.amax(0) - v.amin(0)  # noqa: E731 - posed by the first frame, same size
    torch.testing.assert_close(ext(back.neutral), ext(cm.neutral) / 100, rtol=0.02, atol=1e-3)


def _ict_names():
    import torchface

    return torchface.load_rig("ict").names
