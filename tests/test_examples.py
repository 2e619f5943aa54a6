"""The examples run on small inputs."""

from __future__ import annotations

import runpy
import sys
from pathlib import Path

import pytest

EX = Path(__file__).resolve().parents[1] / "examples"


def _run(name, argv, capsys):
    old = sys.argv
    sys.argv = [str(EX / name), *argv]
    try:
        with pytest.raises(SystemExit) as e:
            runpy.run_path(str(EX / name), run_name="__main__")
    finally:
        sys.argv = old
    assert e.value.code == 0
    return capsys.readouterr().out


def test_torch_pipeline(capsys):
    out = _run("torch_pipeline.py", ["--steps", "150"], capsys)
    assert "AU12L" in out and "fit_weights" in out


def test_sketch_to_expression_builtin(tmp_path, capsys):
    out = _run("sketch_to_expression.py", ["--out", str(tmp_path / "o.obj")], capsys)
    assert "suggested gamma" in out and (tmp_path / "o.obj").exists()


def test_sketch_to_expression_ict_folder(ict_mini_path, tmp_path, capsys):
    out = _run("sketch_to_expression.py", ["--rig", str(ict_mini_path), "--landmarks",
                                           "--expressions", "jawOpen", "mouthSmile_L",
                                           "eyeBlink_R", "--out", str(tmp_path / "o.obj")], capsys)
    assert "suggested gamma" in out
