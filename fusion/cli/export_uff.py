"""``rhinous export-uff FILE``: a run's RF stream as USTB's ultrasound file format (extra ``uff``)."""

from __future__ import annotations

from pathlib import Path

from ._paths import usable_out


def run(args) -> int:
    from acquisition.uff import export_uff
    if args.out is not None:
        usable_out(args.out, "file")
    res = export_uff(args.file, args.out, stream=args.stream)
    print(f"wrote {res['out']}: {res['waves']} wave(s) x {res['frames']} frame(s)"
          + (f", {res['dropped_records']} trailing record(s) of an incomplete cycle not exported"
             if res["dropped_records"] else ""))
    return 0


def register(subparsers) -> None:
    """Add ``rhinous export-uff`` to the command line."""
    p = subparsers.add_parser("export-uff", help="export a run's RF stream to USTB's UFF (needs pyuff-ustb)")
    p.add_argument("file", type=Path, help="run.h5 or a run directory")
    p.add_argument("--out", type=Path, default=None, help="output .uff file (default next to the run file)")
    p.add_argument("--stream", default="rf", help="RF stream to export (default rf)")
    p.set_defaults(func=run)
