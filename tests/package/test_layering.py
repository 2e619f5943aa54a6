"""The package's layers, read from the import statements of every module (``ast``; lazy
imports inside functions count too).

    geometry            mesh helpers, the camera: imports nothing else of torchface
    core                the paper, eq 1-15: geometry only
    retarget, video, render, io, export, builtin, synthetic: build on core and geometry
    jobs                one clip tracked into an output folder: the library, not the command
    batch               many clips at once: everything but the command
    cli                 the command, on top of everything
    names, lazy         beside the folders: import nothing else of torchface

Inside ``video`` the stages are layered the same way: ``landmarks`` (sources, networks,
files), then ``fitting`` (one batch of frames -> pose and weights), then ``tracking`` (a whole
sequence), then ``live``; each imports only the stages before it. Every module of the package
is in some layer (a new folder or top-level module must be placed in this table first).

Nothing in the package imports from ``tests``, and no module imports a private name (``_x``)
from another top-level subpackage: what crosses a boundary is public.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[2] / "torchface"

ABOVE_CORE = {"retarget", "video", "render", "io", "export", "cli", "builtin", "synthetic",
              "batch", "jobs"}
FORBIDDEN = {
    "geometry": ABOVE_CORE | {"core"},
    "core": ABOVE_CORE,
    **{layer: {"cli", "batch", "jobs"} for layer in ("retarget", "video", "render", "io", "export",
                                              "builtin", "synthetic")},
    "jobs": {"cli", "batch"},
    "batch": {"cli"},
    "cli": set(),
    "__main__": set(),  # python -m torchface: the command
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


#: the video stages in order; each may import only those before it
STAGES = ("landmarks", "fitting", "tracking", "live")


def _layer(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if parts[0] == "torchface" and len(parts) > 1 else None


def _stage(module: str) -> str | None:
    parts = module.split(".")
    return parts[2] if parts[:2] == ["torchface", "video"] and len(parts) > 2 else None


MODULES = list(_modules())


def test_the_package_has_the_layers_it_claims():
    layers = {_layer(m) for _, m in MODULES}
    assert {"core", "geometry", "retarget", "video", "render", "io", "export", "cli"} <= layers


def test_every_module_is_in_a_layer():
    """A folder or top-level module the table above does not place is an error, not a pass."""
    known = set(FORBIDDEN) | {"video", "render", "io", "export", "builtin", "synthetic"}
    stray = sorted(m for _, m in MODULES if m != "torchface" and _layer(m) not in known)
    assert not stray, f"modules in no layer of tests/package/test_layering.py: {stray}"
    loose = sorted(m for _, m in MODULES if _layer(m) == "video" and m != "torchface.video"
                   and _stage(m) not in STAGES + ("data",))
    assert not loose, f"video modules outside the stages {STAGES}: {loose}"


@pytest.mark.parametrize("path,module", [(p, m) for p, m in MODULES if _stage(m) in STAGES],
                         ids=[m for _, m in MODULES if _stage(m) in STAGES])
def test_video_stages_import_only_earlier_stages(path, module):
    here = STAGES.index(_stage(module))
    problems = []
    for line, target, _ in _imports(path, module):
        there = _stage(target)
        if there in STAGES and STAGES.index(there) > here:
            problems.append(f"{path.relative_to(PACKAGE.parent)}:{line}: {_stage(module)} must "
                            f"not import {there} ({target})")
    assert not problems, "\n".join(problems)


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


def test_every_module_is_in_docs_layout():
    """docs/layout.md names every module of the package (its path under ``torchface/``, in
    backticks); a folder's ``__init__.py`` is described by the folder."""
    layout = (PACKAGE.parent / "docs" / "layout.md").read_text()
    paths = sorted(p.relative_to(PACKAGE).as_posix() for p in PACKAGE.rglob("*.py")
                   if p.name != "__init__.py")
    missing = [f"`{p}`" for p in paths if f"`{p}`" not in layout]
    assert not missing, f"modules not in docs/layout.md: {', '.join(missing)}"
