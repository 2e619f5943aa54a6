"""The package's layers, read from the import statements of every module (``ast``; lazy
imports inside functions count too).

    geometry            mesh helpers, the camera: imports nothing else of torchface
    core                the paper, eq 1-15: geometry only
    retarget, video, render, io, export, builtin, synthetic: build on core and geometry
    cli                 the command, on top of everything
    names, lazy         beside the folders: import nothing else of torchface

Nothing in the package imports from ``tests``, and no module imports a private name (``_x``)
from another top-level subpackage: what crosses a boundary is public.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "torchface"

ABOVE_CORE = {"retarget", "video", "render", "io", "export", "cli", "builtin", "synthetic"}
FORBIDDEN = {
    "geometry": ABOVE_CORE | {"core"},
    "core": ABOVE_CORE,
    **{layer: {"cli"} for layer in ("retarget", "video", "render", "io", "export", "builtin",
                                     "synthetic")},
    # the top-level modules beside the folders: names is a vocabulary, lazy a mechanism
    "names": ABOVE_CORE | {"core", "geometry", "batch", "lazy"},
    "lazy": ABOVE_CORE | {"core", "geometry", "batch", "names"},
}


def _modules():
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
        if parts[-1] == "__init__":
            parts = parts[:-1]
        yield path, ".".join(parts)


def _imports(path: Path, module: str):
    """``(line, imported module, [names])`` of every import in a file, relative ones resolved."""
    tree = ast.parse(path.read_text(), filename=str(path))
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name, []
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            yield node.lineno, target, [a.name for a in node.names]


def _layer(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if parts[0] == "torchface" and len(parts) > 1 else None


MODULES = list(_modules())


def test_the_package_has_the_layers_it_claims():
    layers = {_layer(m) for _, m in MODULES}
    assert {"core", "geometry", "retarget", "video", "render", "io", "export", "cli"} <= layers


@pytest.mark.parametrize("path,module", MODULES, ids=[m for _, m in MODULES])
def test_no_upward_import_no_tests_no_private_names_across_layers(path, module):
    here = _layer(module)
    problems = []
    for line, target, names in _imports(path, module):
        where = f"{path.relative_to(PACKAGE.parent)}:{line}"
        if target == "tests" or target.startswith("tests."):
            problems.append(f"{where} imports from tests ({target})")
            continue
        there = _layer(target)
        if there is None:
            continue
        if there in FORBIDDEN.get(here, set()):
            problems.append(f"{where}: {here} must not import {there} ({target})")
        if there != here:
            private = [n for n in names if n.startswith("_") and not n.startswith("__")]
            if private:
                problems.append(f"{where}: private {private} of {target} used from {here}")
    assert not problems, "\n".join(problems)
