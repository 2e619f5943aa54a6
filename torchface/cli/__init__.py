"""The ``torchface`` command.

Each sub-command lives in ``torchface/cli/<name>.py`` and defines ``HELP`` (one line),
``add_arguments(parser)`` and ``run(args) -> int``. Those modules import only ``argparse`` at
module level, so ``torchface --help`` is instant; the heavy imports happen inside ``run``.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from torchface import __version__

COMMANDS = ["fit", "track", "demo", "models", "info", "batch"]


class CommandError(Exception):
    """A user-facing error: printed as one line, exit status 2, no traceback."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="torchface",
        description="FACS blendshape expression reproduction (Yu & Liu 2014) in PyTorch.",
    )
    parser.add_argument("--version", action="version", version=f"torchface {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        try:
            mod = importlib.import_module(f"torchface.cli.{name}")
        except ModuleNotFoundError as exc:  # a command not built in this checkout
            if exc.name == f"torchface.cli.{name}":
                continue
            raise
        p = sub.add_parser(name, help=mod.HELP, description=getattr(mod, "DESCRIPTION", mod.HELP))
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "_run", None) is None:
        parser.print_help()
        return 0
    try:
        return int(args._run(args) or 0)
    except (CommandError, ValueError, FileNotFoundError, KeyError) as exc:
        msg = exc.args[0] if isinstance(exc, KeyError) and exc.args else exc
        print(f"torchface {args.command}: error: {msg}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"torchface {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
