"""``rhinous export-uff FILE``: a run's RF stream as USTB's ultrasound file format (extra ``uff``).

The output (default ``FILE`` with the suffix ``.uff``) goes through
:func:`acquisition.files.claim_output_file`: never the input run file, a journal or a
``run.json``; an existing file only with ``--force``.
"""

from __future__ import annotations

from pathlib import Path

from ._paths import usable_out


def run(args) -> int:
    """``rhinous export-uff``: write the UFF file; prints what it holds."""
    from acquisition.files import claim_output_file
    from acquisition.runfile import RUN_FILE_NAME
    from acquisition.uff import export_uff
    if args.out is not None:
        usable_out(args.out, "file")
    src = Path(args.file)
    run_file = src / RUN_FILE_NAME if src.is_dir() else src
    out = Path(args.out) if args.out is not None else run_file.with_suffix(".uff")
    claim_output_file(out, command="export-uff", inputs=(src, run_file), force=args.force)
    res = export_uff(args.file, out, stream=args.stream, probe=args.probe)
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
    p.add_argument("--probe", default=None,
                   help="probe TOML file or shipped name (default: the shipped probe the recording names)")
    p.add_argument("--force", action="store_true", help="replace an existing --out file (never the input)")
    p.set_defaults(func=run)
