"""``rhinous recover RUN_DIR``: rebuild ``run.h5`` from a run directory's journals after a crash."""

from __future__ import annotations

from pathlib import Path

from acquisition.recorder import recover

from ._paths import usable_out


def run(args) -> int:
    if args.out is not None:
        usable_out(args.out, "file")
    report = recover(args.run_dir, args.out)
    print(report.summary())
    return 0


def register(subparsers) -> None:
    """Add ``rhinous recover`` to the command line."""
    p = subparsers.add_parser("recover", help="rebuild run.h5 from a run directory's journals after a crash")
    p.add_argument("run_dir", type=Path)
    p.add_argument("--out", type=Path, default=None, help="output file (default RUN_DIR/run.h5)")
    p.set_defaults(func=run)
