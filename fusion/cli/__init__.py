"""The ``rhinous`` command line: one entry point that assembles each package's subcommands.

Each module named in :data:`COMMAND_MODULES` defines ``register(subparsers)``; it adds
its subcommand(s) with argparse and sets ``func`` on each parser, a callable taking the
parsed arguments and returning an exit code.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from ultrasound import RhinousError, __version__

#: Modules that contribute subcommands, in the order they appear in ``rhinous --help``.
COMMAND_MODULES = [
    "fusion.cli.demo",
    "fusion.cli.info",
    "fusion.cli.image",
    "fusion.cli.acquire",
    "fusion.cli._vision_parsers",
    "fusion.cli.robot",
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
