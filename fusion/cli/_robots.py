"""What the simulated-robot commands (``robot``, ``winch``, ``arm``) share: the ``--sim`` /
``--config`` / ``--out`` options, the refusal without ``--sim``, and ``DIR/summary.json``."""

from __future__ import annotations

import argparse
from pathlib import Path

from acquisition.files import write_json
from ultrasound.errors import ParameterError


def write_summary(out, summary: dict) -> None:
    """``out/summary.json`` (atomic; nothing when ``out`` is None)."""
    if out is None:
        return
    d = Path(out)
    try:
        d.mkdir(parents=True, exist_ok=True)
        write_json(d / "summary.json", summary, sort_keys=True)
    except OSError as exc:
        raise ParameterError(f"--out {out!r}: cannot write summary.json: {exc}") from None


def need_sim(args) -> None:
    """Refuse a robot command without ``--sim``: hardware runs go through the Python API."""
    if not getattr(args, "sim", False):
        raise ParameterError(f"rhinous {args.command} runs only on the emulated controllers from the command "
                             "line: pass --sim (hardware runs use the robots Python API with a real transport)")


def sim_options(parser, config_default, out_help, leaf: bool) -> None:
    """--sim, --config, --out on the command and again on its action (so they may come last)."""
    kw = {"default": argparse.SUPPRESS} if leaf else {}
    parser.add_argument("--sim", action="store_true", help="run on emulated EPOS2 controllers with a "
                        "simulated plant (required from the command line)", **kw)
    parser.add_argument("--config", help="configuration name or TOML path", **(kw or {"default": config_default}))
    parser.add_argument("--out", help=out_help, **(kw or {"default": None}))
