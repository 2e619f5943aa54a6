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
