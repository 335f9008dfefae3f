"""The ``rhinous`` command line: every command, one module each, assembled into one parser.

Each module named in :data:`COMMAND_MODULES` holds one command: ``register(subparsers)`` adds
its parser (and sets ``func``), ``run(args) -> int`` runs it and returns the exit code. Heavy
or optional dependencies (OpenCV for ``vo`` / ``dataset``, pyuff-ustb for ``export-uff``) are
imported inside ``run``, so ``rhinous --help`` works with none of the extras. A
:class:`~ultrasound.errors.RhinousError` raised by a command is printed as one line
(``rhinous COMMAND: error: ...``) with exit code 1; anything else is a bug and keeps its
traceback.

Where to add a command: a new module here with ``register`` and ``run``, named in
:data:`COMMAND_MODULES`; shared option groups live in the private helpers (``_robots``).
"""

from __future__ import annotations

import argparse
import importlib
import sys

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
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the ``rhinous`` command line; returns the process exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except RhinousError as exc:
        print(f"rhinous {args.command}: error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
