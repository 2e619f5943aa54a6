import subprocess
import sys

import pytest

import torchface
from torchface.cli import main


def test_every_public_name_resolves():
    for name in torchface.__all__:
        assert hasattr(torchface, name), name
    with pytest.raises(AttributeError):
        torchface.not_a_name  # noqa: B018


def test_import_is_light():
    # `import torchface` must not pull in OpenCV or matplotlib (lazy exports)
    code = "import sys, torchface; print('cv2' in sys.modules, 'matplotlib' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "False"]


def test_cli_help_lists_the_commands(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    for cmd in ("fit", "track", "demo", "models", "info"):
        assert cmd in out


def test_cli_user_error_is_one_line(capsys, tmp_path):
    code = main(["info", str(tmp_path / "missing.npz")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "missing.npz" in err[0]


def test_package_data_ships_every_data_file():
    """What the package reads from its own folders is declared as package data, so a wheel
    (not only this source tree) has it: the tracking face and its licence notice, the
    built-in rig, the read-out, the report page."""
    import fnmatch
    from pathlib import Path

    tomllib = pytest.importorskip("tomllib", reason="Python 3.11's TOML reader")

    root = Path(__file__).resolve().parents[2]
    patterns = tomllib.loads((root / "pyproject.toml").read_text())["tool"]["setuptools"][
        "package-data"]["torchface"]
    data = [p.relative_to(root / "torchface").as_posix()
            for p in (root / "torchface").rglob("*")
            if p.is_file() and p.suffix not in (".py", ".pyc") and "__pycache__" not in p.parts]
    assert "builtin/ICT-FaceKit-LICENSE.txt" in data and "builtin/ict_face.npz" in data
    missing = [f for f in data if not any(fnmatch.fnmatch(f, pat) for pat in patterns)]
    assert not missing, f"not in [tool.setuptools.package-data]: {missing}"
