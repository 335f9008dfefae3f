"""``rhinous recover RUN_DIR``: rebuild ``run.h5`` from a run directory's journals after a crash.

Exit codes: 0 when every acknowledged record was recovered (a torn tail after the last
durability mark, the record being written when the recorder died, is normal and only
reported); 3 when journal damage cost records that had been acknowledged as fsynced
(``run.h5`` is still written with everything that survived, and the summary names the
lost sequence numbers); 1 for an error (nothing written).
"""

from __future__ import annotations

import sys
from pathlib import Path

from acquisition.recorder import recover

#: Exit status when run.h5 was written but acknowledged records were lost to damage.
EXIT_ACKNOWLEDGED_LOSS = 3


def run(args) -> int:
    report = recover(args.run_dir, args.out)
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
    p.set_defaults(func=run)
