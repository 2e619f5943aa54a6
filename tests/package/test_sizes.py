"""Size limits of the package's code: no module over 500 lines, no function over 80.

A module's size is its line count. A function's is the lines from its ``def`` to its last line
(nested functions included, decorators not), less its docstring. The one kind of function
allowed to be longer is a declarative table, named in :data:`DECLARATIVE_TABLES` and checked
to be nothing but that table (see :func:`table_problem`).
"""

from __future__ import annotations

import ast
import fnmatch
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PACKAGE = ROOT / "torchface"

MAX_MODULE_LINES = 500
MAX_FUNCTION_LINES = 80

#: (module path pattern, function name) -> what the table is. A function named here may pass
#: MAX_FUNCTION_LINES only while it is still nothing but its table (:func:`table_problem`);
#: one that gains any other statement is an offender like any other function.
DECLARATIVE_TABLES = {
    # a command's argparse option table: one parser.add_argument(...) call per flag, the
    # flags' help texts making it long (groups made with add_argument_group /
    # add_mutually_exclusive_group may be assigned to a name and filled the same way)
    ("torchface/cli/*.py", "add_arguments"): "argparse option table",
}

#: the calls an option table may assign to a name: a group its flags are added to
_GROUP_CALLS = {"add_argument_group", "add_mutually_exclusive_group"}


def modules() -> list[Path]:
    """Every module of the package."""
    return sorted(PACKAGE.rglob("*.py"))


def rel(path: Path) -> str:
    """``path`` relative to the repository, with forward slashes."""
    return path.relative_to(ROOT).as_posix()


def docstring_lines(fn: ast.FunctionDef | ast.AsyncFunctionDef) -> int:
    """The lines of ``fn``'s docstring (0 where it has none)."""
    first = fn.body[0]
    if (isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant)
            and isinstance(first.value.value, str)):
        return first.end_lineno - first.lineno + 1
    return 0


def function_length(fn: ast.FunctionDef | ast.AsyncFunctionDef) -> int:
    """Lines from ``def`` to the function's end, less its docstring."""
    return fn.end_lineno - fn.lineno + 1 - docstring_lines(fn)


def functions(tree: ast.AST):
    """Every function and method of a module, nested ones included."""
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            yield node


def _is_call_of(node: ast.AST, names: set[str]) -> bool:
    """``node`` is a call ``something.<name>(...)`` with ``<name>`` in ``names``."""
    return (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
            and node.func.attr in names)


def table_problem(fn: ast.FunctionDef | ast.AsyncFunctionDef) -> str | None:
    """Why ``fn`` is not an argparse option table (None where it is): every statement of its
    body after the docstring must be a ``<parser or group>.add_argument(...)`` call or the
    assignment of a group (``g = parser.add_argument_group(...)``) to a plain name."""
    body = fn.body[1:] if docstring_lines(fn) else fn.body
    for stmt in body:
        if isinstance(stmt, ast.Expr) and _is_call_of(stmt.value, {"add_argument"}):
            continue
        if (isinstance(stmt, ast.Assign) and len(stmt.targets) == 1
                and isinstance(stmt.targets[0], ast.Name)
                and _is_call_of(stmt.value, _GROUP_CALLS)):
            continue
        return (f"line {stmt.lineno} is not a parser.add_argument call or a group "
                f"assignment: {ast.unparse(stmt).splitlines()[0][:60]}")
    return None


def allowed_table(path: str, fn) -> str | None:
    """The :data:`DECLARATIVE_TABLES` entry that names ``fn`` of ``path`` (None if none)."""
    for (pattern, name), what in DECLARATIVE_TABLES.items():
        if fn.name == name and fnmatch.fnmatch(path, pattern):
            return what
    return None


def test_no_module_over_500_lines():
    over = []
    for p in modules():
        n = len(p.read_text(encoding="utf-8").splitlines())
        if n > MAX_MODULE_LINES:
            over.append(f"{rel(p)}: {n} lines")
    assert not over, (f"{len(over)} modules over {MAX_MODULE_LINES} lines:\n  "
                      + "\n  ".join(over))


def test_no_function_over_80_lines():
    over = []
    for p in modules():
        path = rel(p)
        for fn in functions(ast.parse(p.read_text(encoding="utf-8"), filename=path)):
            n = function_length(fn)
            if n <= MAX_FUNCTION_LINES:
                continue
            what = allowed_table(path, fn)
            if what is None:
                over.append(f"{path}:{fn.lineno} {fn.name}: {n} lines")
                continue
            problem = table_problem(fn)
            if problem is not None:
                over.append(f"{path}:{fn.lineno} {fn.name}: {n} lines, allowed only as an "
                            f"{what}, but its {problem}")
    assert not over, (f"{len(over)} functions over {MAX_FUNCTION_LINES} lines (docstrings not "
                      "counted):\n  " + "\n  ".join(over))


def test_every_declarative_table_entry_names_functions():
    """Each allow-list entry matches some function of the package (no typo'd, dead entry)."""
    found = set()
    for p in modules():
        path = rel(p)
        for fn in functions(ast.parse(p.read_text(encoding="utf-8"), filename=path)):
            for pattern, name in DECLARATIVE_TABLES:
                if fn.name == name and fnmatch.fnmatch(path, pattern):
                    found.add((pattern, name))
    assert set(DECLARATIVE_TABLES) <= found, set(DECLARATIVE_TABLES) - found


def _fn(src: str) -> ast.FunctionDef:
    return ast.parse(src).body[0]


def test_table_check_accepts_only_add_argument_calls():
    table = _fn('def add_arguments(parser):\n'
                '    """Flags."""\n'
                '    parser.add_argument("--out", help="a folder")\n'
                '    g = parser.add_argument_group("rig")\n'
                '    g.add_argument("--rig", type=int, default=3)\n'
                '    x = parser.add_mutually_exclusive_group()\n'
                '    x.add_argument("--a", action="store_true")\n')
    assert table_problem(table) is None
    for extra in ('    if True:\n        parser.add_argument("--b")\n',
                  '    add_track_options(parser)\n',
                  '    parser.set_defaults(b=1)\n',
                  '    n = 3\n',
                  '    parser.g = parser.add_argument_group("x")\n',
                  '    for f in ("--c", "--d"):\n        parser.add_argument(f)\n',
                  '    return None\n'):
        assert table_problem(_fn('def add_arguments(parser):\n'
                                 '    parser.add_argument("--out")\n' + extra)) is not None, extra


def test_function_length_leaves_out_the_docstring():
    fn = _fn('@decorated\n'
             'def f(x):\n'
             '    """One line\n'
             '    and another."""\n'
             '    y = x\n'
             '    return y\n')
    assert function_length(fn) == 3
    assert function_length(_fn("def g():\n    return 1\n")) == 2
