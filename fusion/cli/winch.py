"""``rhinous winch --sim lower DEPTH``: the winch and rotation unit through a lattice opening.

Runs against emulated EPOS2 controllers (simulated clock), prints the figures and, with
``--out DIR``, writes ``DIR/summary.json`` (see :mod:`fusion.cli.robot`)."""

from __future__ import annotations

import math

from ._robots import need_sim, sim_command, write_summary

__all__ = ["register", "run", "run_winch"]


def run_winch(depth: float, *, config="rhinous2-winch", slip: float = 0.25, offset=(0.0, 0.0),
              closed_loop: bool = True, echo=print) -> dict:
    """Plan the lattice pass, turn the sensor, lower to ``depth`` on the simulated winch."""
    from robots.sim import WinchSim
    from robots.winch import load_winch_config, lower_through_lattice

    wcfg, rcfg, lcfg = load_winch_config(config)
    sim = WinchSim(wcfg, rcfg, slip=slip)
    try:
        sim.winch.enable()
        sim.rotation.enable()
        yaw, res = lower_through_lattice(sim.winch, sim.rotation, depth, offset, lcfg, closed_loop=closed_loop)
        true_err = sim.cable_length - depth
        summary = {
            "command": "winch lower", "config": str(config), "target_depth_m": float(depth),
            "depth_m": res.depth, "true_depth_m": float(sim.cable_length), "depth_error_m": float(true_err),
            "drum_length_m": res.drum_length, "iterations": res.iterations, "closed_loop": closed_loop,
            "slip_simulated": slip, "slip_ratio_measured": res.slip_ratio, "slip_reported": res.slip_detected,
            "sensor_yaw_rad": float(yaw), "sensor_yaw_unwrapped_rad": float(sim.rotation.angle_unwrapped()),
            "lattice_offset_m": [float(offset[0]), float(offset[1])], "clearance_m": lcfg.clearance,
            "duration_s": round(sim.clock.now(), 6),
        }
    finally:
        sim.close()
    echo(f"sensor yaw {math.degrees(yaw):+.2f} deg (lattice pass with {lcfg.clearance * 1e3:.1f} mm clearance)")
    echo(f"depth {res.depth:.4f} m on the roller, true {summary['true_depth_m']:.4f} m, error "
         f"{true_err * 1e3:+.2f} mm after {res.iterations} drum move(s); drum paid {res.drum_length:.4f} m; "
         f"slip {res.slip_ratio * 100:.1f} % {'REPORTED' if res.slip_detected else 'not detected'}")
    return summary


def run(args) -> int:
    """``rhinous winch --sim``."""
    need_sim(args)
    summary = run_winch(args.depth, config=args.config, slip=args.slip, offset=tuple(args.offset),
                        closed_loop=not args.open_loop)
    write_summary(args.out, summary, command="winch", force=args.force)
    return 0


def register(subparsers) -> None:
    """Add ``rhinous winch`` to the command line."""
    lw = sim_command(subparsers, "winch", "winch + rotation unit: lattice pass and closed-loop lowering", "lower",
                     "lower the sensor to DEPTH m below the grating", "rhinous2-winch", "folder for summary.json")
    lw.add_argument("depth", type=float, help="m below the grating, [0, 3.8]")
    lw.add_argument("--slip", type=float, default=0.25, help="simulated drum slip fraction (default 0.25)")
    lw.add_argument("--offset", type=float, nargs=2, default=(0.0, 0.0), metavar=("X", "Y"),
                    help="sensor offset from the lattice opening centre, m")
    lw.add_argument("--open-loop", action="store_true", help="drum encoder only (shows the slip error)")
    lw.set_defaults(func=run)
