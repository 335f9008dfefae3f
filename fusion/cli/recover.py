"""``rhinous recover RUN_DIR``: rebuild ``run.h5`` from a run directory's journals after a crash.

Exit codes: 0 when every acknowledged record was recovered (a torn tail after the last
durability mark, the record being written when the recorder died, is normal and only
reported); 3 when journal damage cost records that had been acknowledged as fsynced
(``run.h5`` is still written with everything that survived, and the summary names the
lost sequence numbers); 1 for an error (nothing written).

The output (default ``RUN_DIR/run.h5``, the file the run's own finalisation makes, which recover
may make again in place) goes through :func:`acquisition.files.claim_output_file`: never into
the journal, onto ``run.json`` or a run directory, and another existing file only with ``--force``.
The temporary folder a killed finalisation left beside it (``.run.h5.<random>.tmp``) is removed
first (:func:`acquisition.files.remove_stale_temporaries`), so recover finishes that job.
"""

from __future__ import annotations

import sys
from pathlib import Path

from acquisition.files import claim_output_file, remove_stale_temporaries
from acquisition.recorder import recover
from acquisition.runfile import RUN_FILE_NAME

from ._paths import usable_out


#: Exit status when run.h5 was written but acknowledged records were lost to damage.
EXIT_ACKNOWLEDGED_LOSS = 3


def run(args) -> int:
    """``rhinous recover``: the run file from the journals; prints the recovery report."""
    if args.out is not None:
        usable_out(args.out, "file")
    run_dir = Path(args.run_dir)
    default = run_dir / RUN_FILE_NAME
    out = default if args.out is None else Path(args.out)
    own = out.parent.is_dir() and out.name == RUN_FILE_NAME and default.parent.is_dir() \
        and out.parent.resolve() == run_dir.resolve()
    claim_output_file(out, command="recover", inputs=(run_dir, run_dir / "run.json", run_dir / "journal"),
                      force=args.force, own_run_file=own)
    for d in remove_stale_temporaries(out):
        print(f"removed {d}: the temporary of a finalisation that was killed")
    report = recover(run_dir, out)
    print(report.summary())
    loss = report.loss_line()
    if loss is not None:
        print(f"rhinous recover: error: {loss}", file=sys.stderr)
        return EXIT_ACKNOWLEDGED_LOSS
    return 0


def register(subparsers) -> None:
    """Add ``rhinous recover`` to the command line."""
    p = subparsers.add_parser("recover", help="rebuild run.h5 from a run directory's journals after a crash",
                              description="Rebuild run.h5 from the journals. Exit 0: every acknowledged "
                                          "record recovered; 3: journal damage cost acknowledged records "
                                          "(run.h5 holds the rest; the summary names them); 1: error.")
    p.add_argument("run_dir", type=Path)
    p.add_argument("--out", type=Path, default=None, help="output file (default RUN_DIR/run.h5)")
    p.add_argument("--force", action="store_true", help="replace an existing --out file (never a journal or run.json)")
    p.set_defaults(func=run)
