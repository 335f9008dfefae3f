"""``rhinous robot --sim drive SCRIPT.toml``: the RhinoUS-II base on emulated controllers.

Each runs the controllers of :mod:`robots` against emulated EPOS2 controllers (MAXON
SERIAL V2 on an in-memory link, simulated clock), prints the figures and, with ``--out
DIR``, writes them to ``DIR/summary.json``. Hardware runs use the Python API with a real
transport (:class:`acquisition.transport.SerialTransport`) and :class:`robots.clock.WallClock`.

Drive script (TOML) for ``rhinous robot --sim drive SCRIPT.toml``::

    [sim]                       # optional: the simulated plant's true geometry
    true_track_width = 0.63     # m (default: the configured one)
    true_wheel_diameter = 0.300 # m

    [[step]]                    # any number of steps, run in order
    v = 0.2                     # m/s
    omega = 0.0                 # rad/s
    duration = 5.0              # s
    heartbeat = true            # false: stop feeding the watchdog during this step
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ultrasound.config import TomlChecker, read_toml
from ultrasound.errors import ConfigError

from ._robots import need_sim, sim_command, write_summary

__all__ = ["register", "run", "run_drive", "load_drive_script"]

_STEP_KEYS = {"v", "omega", "duration", "heartbeat"}


def load_drive_script(path) -> tuple[list[dict], dict]:
    """Steps and ``[sim]`` options of a drive script.

    Parameters
    ----------
    path : str or path-like
        The drive script (UTF-8 TOML): ``[[step]]`` tables with ``v`` (m/s), ``omega``
        (rad/s), ``duration`` (s, in (0, 3600]) and ``heartbeat``; an optional ``[sim]`` table
        with ``true_track_width`` and ``true_wheel_diameter`` (m).

    Returns
    -------
    steps, sim : list of dict, dict

    Raises
    ------
    ConfigError
        Naming the file, the step and the key: a missing file, non-UTF-8 text, invalid TOML,
        an unknown or misspelt key (``omgea``) or table, a ``[step]`` where ``[[step]]`` is
        meant, a value of the wrong type or outside its range.
    """
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"drive script {str(path)!r} does not exist")
    doc, where = read_toml(p, p.parent, what="drive script")
    ck = TomlChecker(where)
    ck.known(doc, "", {"step", "sim"})
    steps = ck.tables(doc, "step")
    if not steps:
        raise ConfigError(f"{where}: needs at least one [[step]] table (v, omega, duration)")
    out = []
    for i, s in enumerate(steps):
        sect = f"step {i + 1}"
        ck.known(s, sect, _STEP_KEYS)
        v = ck.number(s, sect, "v", float, -10.0, 10.0, 0.0, "m/s")
        omega = ck.number(s, sect, "omega", float, -100.0, 100.0, 0.0, "rad/s")
        duration = ck.number(s, sect, "duration", float, 0.0, 3600.0, None, "s")
        if duration <= 0:
            raise ck.err(f"[{sect}] duration", f"= {duration!r} s must be in (0, 3600] s")
        hb = s.get("heartbeat", True)
        if not isinstance(hb, bool):
            raise ck.err(f"[{sect}] heartbeat", f"= {hb!r} must be true or false")
        out.append({"v": v, "omega": omega, "duration": duration, "heartbeat": hb})
    sim = ck.optional_table(doc, "sim") or {}
    ck.known(sim, "sim", {"true_track_width", "true_wheel_diameter"})
    sim = {k: ck.number(sim, "sim", k, float, 0.01, 10.0, None, "m") for k in sim}
    return out, sim


def run_drive(script, config="rhinous2-base", period: float = 0.02, echo=print) -> dict:
    """Run a drive script on the simulated base; returns the summary figures."""
    from robots.base import load_base_config
    from robots.sim import BaseSim

    cfg = load_base_config(config)
    steps, simopt = load_drive_script(script)
    sim = BaseSim(cfg, true_track_width=simopt.get("true_track_width"),
                  true_wheel_diameter=simopt.get("true_wheel_diameter"))
    trips = 0
    try:
        sim.base.enable()
        for i, s in enumerate(steps):
            sim.base.command(s["v"], s["omega"])
            n = max(1, int(round(s["duration"] / period)))
            for _ in range(n):
                sim.clock.sleep(period)
                if s["heartbeat"]:
                    sim.base.heartbeat()
                was = sim.base.watchdog_tripped
                sim.base.update()
                trips += int(sim.base.watchdog_tripped and not was)
            x, y, th = sim.base.odometry.pose
            echo(f"step {i + 1}: t = {sim.clock.now():7.2f} s  odometry x = {x:+.4f} m  y = {y:+.4f} m  "
                 f"theta = {math.degrees(th):+8.3f} deg{'  (watchdog stop)' if sim.base.watchdog_tripped else ''}")
        pose, truth, cov = sim.base.odometry.pose, sim.truth, sim.base.odometry.cov
        err = float(np.hypot(*(pose[:2] - truth[:2])))
        summary = {
            "command": "robot drive", "script": str(script), "config": str(config),
            "duration_s": round(sim.clock.now(), 6),
            "final_pose": {"x_m": float(pose[0]), "y_m": float(pose[1]), "theta_rad": float(pose[2])},
            "true_pose": {"x_m": float(truth[0]), "y_m": float(truth[1]), "theta_rad": float(truth[2])},
            "odometry_error": {"position_m": err, "heading_rad": float(pose[2] - truth[2]),
                               "distance_m": float(sim.base.odometry.distance),
                               "position_sigma_m": float(math.sqrt(max(0.0, cov[0, 0] + cov[1, 1]))),
                               "heading_sigma_rad": float(math.sqrt(max(0.0, cov[2, 2])))},
            "watchdog_stops": trips,
            "controller_exchanges": sim.rig.link.exchanges,
        }
    finally:
        sim.close()
    echo(f"final odometry ({pose[0]:+.4f}, {pose[1]:+.4f}) m, {math.degrees(pose[2]):+.3f} deg; "
         f"truth ({truth[0]:+.4f}, {truth[1]:+.4f}) m, {math.degrees(truth[2]):+.3f} deg; "
         f"odometry error {err * 1e3:.2f} mm")
    return summary


def run(args) -> int:
    """``rhinous robot --sim drive``."""
    need_sim(args)
    summary = run_drive(args.script, config=args.config)
    write_summary(args.out, summary, command="robot", force=args.force)
    return 0


def register(subparsers) -> None:
    """Add ``rhinous robot`` to the command line."""
    d = sim_command(subparsers, "robot", "RhinoUS-II base: scripted drive with wheel odometry", "drive",
                    "run a drive script (TOML [[step]] v, omega, duration)", "rhinous2-base", "folder for summary.json")
    d.add_argument("script", help="drive script TOML")
    d.set_defaults(func=run)
