"""What the simulated-robot commands (``robot``, ``winch``, ``arm``) share: the ``--sim`` /
``--config`` / ``--out`` options, the refusal without ``--sim``, and ``DIR/summary.json``."""

from __future__ import annotations

import argparse
from pathlib import Path

from acquisition.files import claim_output_dir, write_json
from ultrasound.errors import ParameterError


def write_summary(out, summary: dict, *, command: str = "robot", force: bool = False) -> None:
    """``out/summary.json`` (atomic; nothing when ``out`` is None); ``out`` is claimed for ``command``
    (:func:`acquisition.files.claim_output_dir`): a summary.json in a folder it did not create is
    replaced only with ``force``."""
    if out is None:
        return
    target = claim_output_dir(out, command=command, force=force).file("summary.json")
    try:
        write_json(target, summary, sort_keys=True)
    except OSError as exc:
        raise ParameterError(f"--out {out!r}: cannot write summary.json: {exc}") from None


def need_sim(args) -> None:
    """Refuse a robot command without ``--sim``: hardware runs go through the Python API."""
    if not getattr(args, "sim", False):
        raise ParameterError(f"rhinous {args.command} runs only on the emulated controllers from the command "
                             "line: pass --sim (hardware runs use the robots Python API with a real transport)")


def sim_command(subparsers, name: str, help: str, action: str, action_help: str, config: str,
                out_help: str, action_out_help: str | None = None):
    """``rhinous NAME ACTION`` with the --sim / --config / --out options on both levels; returns
    the ACTION parser (for its own arguments and ``set_defaults(func=run)``)."""
    p = subparsers.add_parser(name, help=help)
    sim_options(p, config, out_help, False)
    sub = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    leaf = sub.add_parser(action, help=action_help)
    sim_options(leaf, config, action_out_help or out_help, True)
    return leaf


def sim_options(parser, config_default, out_help, leaf: bool) -> None:
    """--sim, --config, --out on the command and again on its action (so they may come last)."""
    kw = {"default": argparse.SUPPRESS} if leaf else {}
    parser.add_argument("--sim", action="store_true", help="run on emulated EPOS2 controllers with a "
                        "simulated plant (required from the command line)", **kw)
    parser.add_argument("--config", help="configuration name or TOML path", **(kw or {"default": config_default}))
    parser.add_argument("--out", help=out_help, **(kw or {"default": None}))
    parser.add_argument("--force", action="store_true", help="replace summary.json in an --out folder this command "
                        "did not create", **(kw or {"default": False}))
