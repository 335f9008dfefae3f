"""The ``rhinous`` command line: every command, one module each, assembled into one parser.

Each module named in :data:`COMMAND_MODULES` holds one command: ``register(subparsers)`` adds
its parser (and sets ``func``), ``run(args) -> int`` runs it and returns the exit code. Heavy
or optional dependencies (OpenCV for ``vo`` / ``dataset``, pyuff-ustb for ``export-uff``) are
imported inside ``run``, so ``rhinous --help`` works with none of the extras. A
:class:`~ultrasound.errors.RhinousError` raised by a command is printed as one line
(``rhinous COMMAND: error: ...``) with exit code 1, and so is an operating-system error; any
other exception is a bug: one line with exit code 70 and the hint to run ``rhinous --debug``,
which (like ``RHINOUS_DEBUG=1``, set by the test suite) lets it propagate with its traceback
(see :func:`main`).

Where to add a command: a new module here with ``register`` and ``run``, named in
:data:`COMMAND_MODULES`; shared option groups live in the private helpers (``_robots``).
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
import traceback

from ultrasound import RhinousError, __version__

#: Modules that contribute subcommands, in the order they appear in ``rhinous --help``.
COMMAND_MODULES = [
    "fusion.cli.demo",
    "fusion.cli.survey",
    "fusion.cli.process",
    "fusion.cli.info",
    "fusion.cli.image",
    "fusion.cli.acquire",
    "fusion.cli.devices",
    "fusion.cli.inspect",
    "fusion.cli.recover",
    "fusion.cli.import_run",
    "fusion.cli.export_uff",
    "fusion.cli.vo",
    "fusion.cli.dataset",
    "fusion.cli.metrics",
    "fusion.cli.robot",
    "fusion.cli.winch",
    "fusion.cli.arm",
    "fusion.cli.uvp",
]


def build_parser() -> argparse.ArgumentParser:
    """The full argument parser with every registered subcommand."""
    parser = argparse.ArgumentParser(
        prog="rhinous",
        description="Ultrasonic signal processing and sensor fusion for underwater investigation robots.")
    parser.add_argument("--version", action="version", version=f"rhinous {__version__}")
    parser.add_argument("--debug", action="store_true",
                        help="show the traceback of an error (also: environment RHINOUS_DEBUG=1)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def _propagate(args=None) -> bool:
    """Whether exceptions other than a RhinousError propagate with their traceback:
    ``rhinous --debug`` or the environment variable ``RHINOUS_DEBUG=1`` (which the test suite
    sets, so that no programming error is ever folded into one line there)."""
    return bool(getattr(args, "debug", False)) or os.environ.get("RHINOUS_DEBUG", "") not in ("", "0")


def main(argv: list[str] | None = None) -> int:
    """Run the ``rhinous`` command line; returns the process exit code.

    Exit codes: 0 success; 1 a :class:`~ultrasound.errors.RhinousError` (bad input, or a
    device or file problem the project names) or an operating-system error, each one line on
    stderr (so is running out of memory); 2 usage; 70 any other exception (a bug: one line with the hint to run with
    ``--debug``); 130 interrupted.

    ``--debug`` prints a RhinousError's traceback before its line and lets every other
    exception propagate with its traceback. ``RHINOUS_DEBUG=1`` does the latter only: project
    errors stay one line, anything else keeps its traceback (the test suite's setting).
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    debug, propagate = bool(getattr(args, "debug", False)), _propagate(args)
    name = f"rhinous {args.command}"
    try:
        return int(args.func(args) or 0)
    except RhinousError as exc:
        if debug:
            traceback.print_exc()
        print(f"{name}: error: {_one_line(exc)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        if propagate:
            raise
        print(f"{name}: interrupted", file=sys.stderr)
        return 130
    except MemoryError as exc:
        if propagate:
            raise
        print(f"{name}: error: out of memory{': ' + _one_line(exc) if str(exc) else ''} (a size that is "
              "checked against the allocation limit, RHINOUS_MAX_ALLOCATION_GIB, can be lowered)", file=sys.stderr)
        return 1
    except OSError as exc:
        if propagate:
            raise
        where = f": {exc.filename}" if getattr(exc, "filename", None) else ""
        print(f"{name}: error: {exc.strerror or _one_line(exc)}{where}", file=sys.stderr)
        return 1
    except Exception as exc:
        if propagate:
            raise
        print(f"{name}: internal error: {type(exc).__name__}: {_one_line(exc)} "
              "(run with --debug for the traceback)", file=sys.stderr)
        return 70


def _one_line(exc: BaseException) -> str:
    """An exception's message on one line (newlines folded, at most 500 characters)."""
    msg = " ".join(str(exc).split()) or type(exc).__name__
    return msg if len(msg) <= 500 else msg[:497] + "..."


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
