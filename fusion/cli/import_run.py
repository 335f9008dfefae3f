"""``rhinous import un0rick FILE.npz --out RUN_DIR``: a real capture saved by another program as a run."""

from __future__ import annotations

from pathlib import Path

from ._paths import usable_out


def run(args) -> int:
    from acquisition.devices.un0rick_import import import_capture

    usable_out(args.out, "dir")
    report = import_capture(args.file, args.out, stream=args.stream, c=args.c, f0=args.f0)
    print(report.summary())
    return 0


def register(subparsers) -> None:
    """Add ``rhinous import`` to the command line."""
    p = subparsers.add_parser("import", help="write a capture saved by a device's own software as a run "
                              "(un0rick: the .npz of un0usb's FpgaControl.save)")
    p.add_argument("device", choices=["un0rick"], help="the device (and program) that saved the file")
    p.add_argument("file", type=Path, help="the capture (un0rick: .npz)")
    p.add_argument("--out", required=True, type=Path, help="run directory to create (must not exist)")
    p.add_argument("--stream", default="rf", help="RF stream name in the run (default rf)")
    p.add_argument("--c", type=float, default=None, help="speed of sound of the medium, m/s (the file does not "
                   "hold it; export-uff needs it)")
    p.add_argument("--f0", type=float, default=None, help="transducer centre frequency, Hz (not in the file)")
    p.set_defaults(func=run)
