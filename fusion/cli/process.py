"""``rhinous process RUN --out DIR``: the processing of ``rhinous demo`` alone, on any recording.

Reads ``RUN`` (``run.h5`` or its run directory) through :mod:`acquisition.runfile`, runs
:func:`fusion.pipeline.process_run` into ``DIR`` and prints and writes ``DIR/summary.json``
(:func:`fusion.cli.demo.print_summary`). The products and the summary are one all-or-nothing set
(:func:`fusion.products.productset.product_set`: a staging folder, renamed in at the end, with
the manifest ``products.json`` last); ``DIR`` must be new, empty, made by a products command, or
``--force`` given to replace files in it.
"""

from __future__ import annotations

from pathlib import Path

from acquisition.files import write_json
from acquisition.progress import QUIET_HELP, Progress
from ultrasound import ParameterError

from ._paths import usable_out
from .demo import print_summary


def run(args) -> int:
    """``rhinous process``: the maps and summary of one recording."""
    from ..pipeline import DEFAULT_FRAMES, PRODUCT_FILES, process_run
    from ..products.productset import product_set
    run = Path(args.run)
    if not run.exists():
        raise ParameterError(f"recording {str(run)!r} does not exist (give run.h5 or its run directory)")
    out = usable_out(args.out, "dir")
    print(f"rhinous process: {run}")
    with product_set(out, command="process", force=args.force, names=PRODUCT_FILES) as ps:
        s = process_run(run, out, frames=args.frames or DEFAULT_FRAMES, backend=args.backend,
                        progress=Progress(quiet=args.quiet), into=ps.folder)
        write_json(ps.folder / "summary.json", s)
    print_summary(s, out)
    return 0


def register(subparsers) -> None:
    """Add ``rhinous process`` to the command line."""
    p = subparsers.add_parser("process", help="process a recording (run.h5): leak and debris maps, summary")
    p.add_argument("run", help="run.h5 or its run directory")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--force", action="store_true", help="replace files in an --out folder no products command created")
    p.add_argument("--frames", default=None, help="frame-chain TOML (default: the demo rig's)")
    p.add_argument("--backend", default="numba", choices=("numpy", "numba"), help="compute back end")
    p.add_argument("--quiet", action="store_true", help=QUIET_HELP)
    p.set_defaults(func=run)
