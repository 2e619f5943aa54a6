"""The units sanity check every rig loader runs (:func:`torchface.io.rig_checks.check_units`):
a face far from a human face's size in its declared units warns, naming the likely unit."""

from __future__ import annotations

import json
import warnings

import pytest

from torchface.io.gltf_write import write_morph_gltf
from torchface.io.obj import write_obj
from torchface.io.rig_checks import check_units
from torchface.io.rigs import load_rig


@pytest.fixture(scope="module")
def builtin():
    return load_rig("builtin")  # cm


def _glb(rig, path, scale):
    """``rig`` (cm) with its numbers times ``scale`` written as glTF (declared metres)."""
    n = rig.neutral.double().numpy() * scale
    d = rig.deltas.double().numpy() * scale
    return write_morph_gltf(path, n, d, rig.faces.numpy(), rig.names)


def _obj_folder(rig, path, scale, units, shapes=4, landmarks=True):
    """``rig`` (cm) with its numbers times ``scale`` as an OBJ folder declaring ``units``."""
    path.mkdir(parents=True, exist_ok=True)
    n = rig.neutral.double() * scale
    write_obj(path / "neutral.obj", n, rig.faces)
    for i in range(shapes):
        write_obj(path / f"{rig.names[i]}.obj", n + rig.deltas[i].double() * scale, rig.faces)
    if units is not None:
        (path / "units.txt").write_text(units + "\n")
    if landmarks:
        (path / "landmarks.json").write_text(json.dumps(rig.landmarks["ibug68"].tolist()))
    return path


def _no_units_warning(fn):
    with warnings.catch_warnings(record=True) as got:
        warnings.simplefilter("always")
        out = fn()
    msgs = [str(w.message) for w in got if "declared units" in str(w.message)]
    assert not msgs, msgs
    return out


def test_centimetre_glb_declared_in_metres_warns_and_units_cm_silences(builtin, tmp_path):
    p = _glb(builtin, tmp_path / "cm_as_m.glb", 1.0)
    with pytest.warns(UserWarning, match=r"cm_as_m\.glb: the face measures .* m across in its "
                                         r"declared units \(m\); it looks like centimetres: "
                                         r"load it with units='cm' \(CLI: --units cm\)"):
        rig = load_rig(p)
    assert rig.units == "m"
    # a label: positions are not rescaled
    assert abs(float(rig.neutral.amax(0)[1] - rig.neutral.amin(0)[1]) - 21.5) < 0.01
    rig = _no_units_warning(lambda: load_rig(p, units="cm"))
    assert rig.units == "cm"
    assert check_units("x", rig) is None


def test_millimetre_assets_warn(builtin, tmp_path):
    # mm numbers (x10) declared m, as glTF
    p = _glb(builtin, tmp_path / "mm_as_m.glb", 10.0)
    with pytest.warns(UserWarning, match=r"it looks like millimetres: load it with units='mm' "
                                         r"\(CLI: --units mm\)"):
        load_rig(p)
    _no_units_warning(lambda: load_rig(p, units="mm"))
    # mm numbers declared cm, as an OBJ folder with landmarks (the eye corners are measured)
    d = _obj_folder(builtin, tmp_path / "mm_as_cm", 10.0, "cm")
    with pytest.warns(UserWarning, match=r"mm_as_cm: the face measures 92\.4 cm between the "
                                         r"outer eye corners in its declared units \(cm\); it "
                                         r"looks like millimetres: load it with units='mm'"):
        rig = load_rig(d)
    assert rig.units == "cm"
    _no_units_warning(lambda: load_rig(d, units="mm"))


def test_obj_folder_centimetres_declared_metres_and_metres_declared_millimetres(builtin,
                                                                                tmp_path):
    d = _obj_folder(builtin, tmp_path / "cm_as_m", 1.0, "m")
    with pytest.warns(UserWarning, match=r"9\.24 m between the outer eye corners .* looks like "
                                         r"centimetres: load it with units='cm'"):
        load_rig(d)
    d = _obj_folder(builtin, tmp_path / "m_as_mm", 0.01, "mm", landmarks=False)
    with pytest.warns(UserWarning, match=r"declared units \(mm\); it looks like metres: load it "
                                         r"with units='m'"):
        load_rig(d)
    _no_units_warning(lambda: load_rig(d, units="m"))


def test_right_units_and_unknown_units_never_warn(builtin, tmp_path):
    # the same face in metres, as glTF (metres) and as an OBJ folder without units.txt
    _no_units_warning(lambda: load_rig(_glb(builtin, tmp_path / "m.glb", 0.01)))
    rig = _no_units_warning(lambda: load_rig(_obj_folder(builtin, tmp_path / "u", 1.0, None)))
    assert rig.units == "unknown" and check_units("u", rig) is None


def test_a_whole_body_mesh_is_measured_by_the_face_its_shapes_move(builtin, tmp_path):
    import numpy as np

    # the face (cm) with a far-away still vertex: the neutral is 2 m tall, the moving face is
    # 19 cm; declared cm it is fine (a whole-body avatar), declared m it looks like cm
    n = np.concatenate([builtin.neutral.double().numpy(), [[0.0, -180.0, 0.0]]])
    d = np.concatenate([builtin.deltas.double().numpy(),
                        np.zeros((builtin.num_shapes, 1, 3))], axis=1)
    f = builtin.faces.numpy()
    p = write_morph_gltf(tmp_path / "body.glb", n, d, f, builtin.names)
    _no_units_warning(lambda: load_rig(p, units="cm"))
    with pytest.warns(UserWarning, match="looks like centimetres"):
        load_rig(p)


def test_a_toy_mesh_no_unit_fits_is_not_warned_of(tmp_path):
    import numpy as np

    # a unit cube-ish patch (1 m declared m): no unit makes it a human face, nothing to name
    n = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 1]], np.float64)
    d = np.zeros((1, 4, 3))
    d[0, 3] = [0, 0, 0.1]
    p = write_morph_gltf(tmp_path / "toy.glb", n, d, [[0, 1, 2], [1, 3, 2]], ["up"])
    _no_units_warning(lambda: load_rig(p))


def test_the_projects_own_rigs_never_warn(ict_face_path, ict_mini_path):
    for path, kw in [("builtin", {}), (ict_face_path, {}), (ict_mini_path, {}),
                     (ict_mini_path, {"region": None})]:
        rig = _no_units_warning(lambda path=path, kw=kw: load_rig(path, **kw))
        assert rig.units == "cm" and check_units(path, rig) is None


def test_the_shipped_ict_rig_never_warns():
    import importlib.util

    if importlib.util.find_spec("torchface.builtin.ict") is None:
        pytest.skip("torchface.builtin.ict (the shipped 'ict' rig) is not in this checkout")
    rig = _no_units_warning(lambda: load_rig("ict"))
    assert check_units("ict", rig) is None


def test_cli_info_says_it(builtin, tmp_path, capsys):
    from torchface.cli import main

    p = _glb(builtin, tmp_path / "cm_as_m.glb", 1.0)
    assert main(["info", str(p)]) == 0
    got = capsys.readouterr()
    assert "  units check: " in got.out and "it looks like centimetres" in got.out
    assert "--units cm" in got.out
    assert "torchface info: warning:" in got.err and "units='cm'" in got.err
    assert main(["info", str(p), "--units", "cm"]) == 0
    got = capsys.readouterr()
    assert "  units check: ok" in got.out and "declared units" not in got.err
    assert main(["info"]) == 0
    assert "  units check: ok" in capsys.readouterr().out
