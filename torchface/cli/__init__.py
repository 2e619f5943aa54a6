"""The ``torchface`` command.

Each sub-command lives in ``torchface/cli/<name>.py`` and defines ``HELP`` (one line),
``add_arguments(parser)`` and ``run(args) -> int``. Those modules import only ``argparse`` at
module level, so ``torchface --help`` is instant; the heavy imports happen inside ``run``.

Every failure a user can cause ends as one line ``torchface CMD: error: ...`` on stderr and
exit status 2: bad options (argparse's own errors included, without the usage block), unreadable
inputs, OS errors (a read-only or full disk, a file where a folder is expected). Anything else
is reported as one line too, naming the exception; ``--debug`` shows the traceback instead.
Python warnings are printed as ``torchface CMD: warning: ...``.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from torchface import __version__
from torchface.jobs import JobError

COMMANDS = ["fit", "track", "demo", "models", "info", "batch"]


class CommandError(JobError):
    """A user-facing error: printed as one line, exit status 2, no traceback (a
    :class:`~torchface.jobs.JobError` raised by a job is one too)."""


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (``prog: error: ... (see prog --help)``), exit 2."""

    def error(self, message: str):  # noqa: D102 - argparse's hook
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _guard_numbers(parser: argparse.ArgumentParser) -> None:
    """Every plain ``type=float`` option of ``parser`` (and its sub-parsers) refuses NaN/Inf.

    Options a command declares with :func:`torchface.cli._safety.number` already check their
    range; this catches any other float option, so no command can take a NaN at the door.
    """
    from torchface.cli._safety import number

    for action in parser._actions:
        if action.type is float:
            action.type = number(float)
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                _guard_numbers(sub)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="torchface",
        description="FACS blendshape expression reproduction (Yu & Liu 2014) in PyTorch.",
    )
    parser.add_argument("--version", action="version", version=f"torchface {__version__}")
    parser.add_argument("--debug", action="store_true", default=False,
                        help="show Python tracebacks (for bug reports)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name in COMMANDS:
        try:
            mod = importlib.import_module(f"torchface.cli.{name}")
        except ModuleNotFoundError as exc:  # a command not built in this checkout
            if exc.name == f"torchface.cli.{name}":
                continue
            raise
        p = sub.add_parser(name, help=mod.HELP, description=getattr(mod, "DESCRIPTION", mod.HELP))
        mod.add_arguments(p)
        # SUPPRESS: a sub-command's default must not reset `torchface --debug CMD`
        p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                       help="show Python tracebacks (for bug reports)")
        p.set_defaults(_run=mod.run)
    _guard_numbers(parser)
    return parser


def _message(exc: BaseException) -> str:
    """One line for an exception a user caused (or could not avoid)."""
    if isinstance(exc, KeyError) and exc.args:
        return str(exc.args[0])
    if isinstance(exc, OSError) and exc.strerror:
        where = exc.filename if exc.filename is not None else ""
        text = f"{where}: {exc.strerror}" if where else exc.strerror
        if exc.filename2 is not None:
            text += f" ({exc.filename2})"
        return text
    return str(exc) or type(exc).__name__


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parser.parse_args(argv)
    args._command_line = " ".join(["torchface", *map(str, argv)])
    if getattr(args, "_run", None) is None:
        parser.print_help()
        return 0
    debug = bool(getattr(args, "debug", False))
    prog = f"torchface {args.command}"
    if debug:
        return int(args._run(args) or 0)

    import os
    import warnings

    # FFmpeg's own lines about a broken file would come before torchface's one-line error
    os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
    os.environ.setdefault("OPENCV_LOG_LEVEL", "ERROR")  # and OpenCV's (a stream's timeout)

    def show(message, category, filename, lineno, file=None, line=None):
        print(f"{prog}: warning: {_one_line(message)}", file=sys.stderr)

    old_show = warnings.showwarning
    warnings.showwarning = show
    try:
        return int(args._run(args) or 0)
    except (JobError, ValueError, KeyError, OSError) as exc:
        print(f"{prog}: error: {_one_line(_message(exc))}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
    except MemoryError:
        print(f"{prog}: error: out of memory (a smaller input or --chunk may help; --debug "
              "shows where)", file=sys.stderr)
        return 2
    except Exception as exc:  # noqa: BLE001 - the promise is: no traceback without --debug
        print(f"{prog}: error: {type(exc).__name__}: {_one_line(_message(exc))} (this is a "
              "bug or an unchecked input; run with --debug for the traceback)", file=sys.stderr)
        return 2
    finally:
        warnings.showwarning = old_show


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
