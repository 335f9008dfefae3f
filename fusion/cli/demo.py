"""``rhinous demo [--quick] --out DIR``: the simulated tank survey end to end.

``demo`` is ``rhinous survey`` (:mod:`fusion.cli.survey`) on the shipped scenario
``fusion/configs/demo/survey.toml``: it plays the simulated tank survey (:mod:`fusion.sim.survey`) into a real recording in
``DIR/run`` (``run.h5`` + the truth beside it), processes it (:mod:`fusion.pipeline`) into
``DIR`` and prints and writes ``DIR/summary.json``: the outlet position error (mm) with its
1-sigma, the debris accuracy and completeness of the whole upward-facing surface at 2, 5, 10 and
20 mm (with the completeness of what was insonified beside it), each stage's time, and the
acceptance checks (:func:`checks`; exit code 1 if one fails). ``--quick`` runs the reduced survey
(``fusion/configs/demo/survey-quick.toml``, under a minute; the tests run it).
"""

from __future__ import annotations

from pathlib import Path

from acquisition.progress import QUIET_HELP, Progress

from ._paths import usable_out
from .survey import BOUNDS, GROSS_MAHALANOBIS_XY, checks, print_summary, report

__all__ = ["run_demo", "run", "register", "checks", "print_summary", "BOUNDS", "GROSS_MAHALANOBIS_XY"]

def run_demo(out, *, quick: bool = False, backend: str = "numba", progress=None, force: bool = False) -> dict:
    """Simulate the shipped demo scenario into ``out/run``, process it into ``out``; returns the summary.

    ``rhinous survey`` on ``fusion/configs/demo/survey.toml`` (``survey-quick.toml`` with
    ``quick``): see :func:`fusion.cli.survey.run_scenario`. ``progress``: an
    :class:`acquisition.progress.Progress` (bars on a terminal, else one line per stage), a
    ``callback(message)`` for the lines, or None (silent).
    """
    from ..sim import load_survey
    from .survey import run_scenario
    cfg = load_survey("survey-quick" if quick else "survey")
    return run_scenario(cfg, out, backend=backend, progress=progress, head={"demo": cfg.name, "quick": bool(quick)},
                        command="demo", force=force)


def run(args) -> int:
    """``rhinous demo``: survey, processing, summary; exit 1 if a check fails."""
    usable_out(args.out, "dir")
    print(f"rhinous demo{' --quick' if args.quick else ''}: simulated tank survey -> recording -> "
          "UVP + TFM -> leak and debris maps")
    s = run_demo(Path(args.out), quick=args.quick, backend=args.backend, progress=Progress(quiet=args.quiet),
                 force=args.force)
    return report(s, Path(args.out), "demo")


def register(subparsers) -> None:
    """Add ``rhinous demo`` to the command line."""
    d = subparsers.add_parser("demo", help="the simulated tank survey end to end: leak and debris maps, summary")
    d.add_argument("--quick", action="store_true", help="the reduced survey (under a minute)")
    d.add_argument("--out", default="demo-output", help="output folder (default demo-output)")
    d.add_argument("--force", action="store_true", help="replace files (and a run/ folder) in an --out folder "
                                                        "no demo or survey created")
    d.add_argument("--backend", default="numba", choices=("numpy", "numba"), help="compute back end")
    d.add_argument("--quiet", action="store_true", help=QUIET_HELP)
    d.set_defaults(func=run)
