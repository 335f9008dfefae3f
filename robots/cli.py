"""``rhinous robot``, ``rhinous winch`` and ``rhinous arm``: simulated runs of the robots.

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
import tomllib
from pathlib import Path

import numpy as np

from acquisition.files import write_json
from ultrasound.errors import ConfigError, ParameterError

__all__ = ["register", "run_drive", "run_winch", "run_arm", "load_drive_script"]


def _write_summary(out, summary: dict) -> None:
    if out is None:
        return
    d = Path(out)
    try:
        d.mkdir(parents=True, exist_ok=True)
        write_json(d / "summary.json", summary, sort_keys=True)          # never a half-written summary
    except OSError as exc:
        raise ParameterError(f"--out {out!r}: cannot write summary.json: {exc}") from None


def load_drive_script(path) -> tuple[list[dict], dict]:
    """Steps and ``[sim]`` options of a drive script; :class:`ConfigError` naming file and key."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"drive script {str(path)!r} does not exist")
    try:
        doc = tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML: {exc}") from None
    steps = doc.get("step")
    if not isinstance(steps, list) or not steps:
        raise ConfigError(f"{p}: needs at least one [[step]] table (v, omega, duration)")
    out = []
    for i, s in enumerate(steps):
        where = f"{p} step {i + 1}"
        for key in ("v", "omega", "duration"):
            v = s.get(key, 0.0 if key != "duration" else None)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ConfigError(f"{where}: {key} = {v!r} must be a finite number")
        if not 0 < s["duration"] <= 3600:
            raise ConfigError(f"{where}: duration = {s['duration']!r} s must be in (0, 3600] s")
        hb = s.get("heartbeat", True)
        if not isinstance(hb, bool):
            raise ConfigError(f"{where}: heartbeat = {hb!r} must be true or false")
        out.append({"v": float(s.get("v", 0.0)), "omega": float(s.get("omega", 0.0)),
                    "duration": float(s["duration"]), "heartbeat": hb})
    sim = doc.get("sim", {})
    if not isinstance(sim, dict):
        raise ConfigError(f"{p}: [sim] must be a table")
    return out, sim


def run_drive(script, config="rhinous2-base", period: float = 0.02, echo=print) -> dict:
    """Run a drive script on the simulated base; returns the summary figures."""
    from .base import load_base_config
    from .sim import BaseSim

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


def run_winch(depth: float, *, config="rhinous2-winch", slip: float = 0.25, offset=(0.0, 0.0),
              closed_loop: bool = True, echo=print) -> dict:
    """Plan the lattice pass, turn the sensor, lower to ``depth`` on the simulated winch."""
    from .sim import WinchSim
    from .winch import load_winch_config, lower_through_lattice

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


def run_arm(*, config="bwd-arm", rotation_speed_deg: float = 10.0, rate: float = 20.0, out=None,
            echo=print) -> dict:
    """The chapter-5 trajectory, streamed to the emulated arm motors; tracking figures."""
    from .arm import BwdArm, load_arm_config, thesis_trajectory
    from .sim import ArmSim

    if not 0 < rotation_speed_deg <= 180:
        raise ParameterError(f"--rotation-speed = {rotation_speed_deg!r} deg/s must be in (0, 180] deg/s")
    if not 1 <= rate <= 1000:
        raise ParameterError(f"--rate = {rate!r} Hz must be in [1, 1000] Hz")
    arm = BwdArm(load_arm_config(config))
    tr = thesis_trajectory(arm, rotation_speed=math.radians(rotation_speed_deg), rate=rate)
    sim = ArmSim(arm)
    try:
        sim.enable()
        qm = sim.play(tr)
    finally:
        sim.close()
    err = np.abs(qm - tr.q)
    pm = np.array([arm.fk(q) for q in qm])
    ee_err = np.hypot(pm[:, 0] - tr.pose[:, 0], pm[:, 1] - tr.pose[:, 1])
    for m in tr.motions:
        echo(f"{m.label:10s} {m.t_start:7.2f} - {m.t_stop:7.2f} s  {m.description}")
    summary = {"command": "arm trajectory", "config": str(config), **tr.as_dict(),
               "rate_hz": rate, "rotation_speed_deg_s": rotation_speed_deg,
               "max_joint_tracking_error_deg": [float(v) for v in np.degrees(err.max(axis=0))],
               "max_end_effector_error_m": float(ee_err.max()),
               "final_pose": {"x_m": float(pm[-1, 0]), "y_m": float(pm[-1, 1]), "phi_rad": float(pm[-1, 2])}}
    echo(f"{len(tr.t)} samples over {tr.t[-1]:.2f} s; max joint tracking error "
         f"{', '.join(f'{v:.4f}' for v in summary['max_joint_tracking_error_deg'])} deg; "
         f"end effector {ee_err.max() * 1e3:.3f} mm")
    if out is not None:
        d = Path(out)
        d.mkdir(parents=True, exist_ok=True)
        np.savez(d / "trajectory.npz", t=tr.t, q=tr.q, pose=tr.pose, labels=tr.labels, motion=tr.motion,
                 q_measured=qm)
        # the motion labels in the form `rhinous dataset --labels` reads (kind,t_start,t_end)
        rows = [f"{m.label},{m.t_start:.6f},{m.t_stop:.6f}" for m in tr.motions]
        (d / "labels.csv").write_text("kind,t_start,t_end\n" + "\n".join(rows) + "\n")
    return summary


def _need_sim(args):
    if not getattr(args, "sim", False):
        raise ParameterError(f"rhinous {args.command} runs only on the emulated controllers from the command "
                             "line: pass --sim (hardware runs use the robots Python API with a real transport)")


def _common(parser, config_default, out_help, leaf: bool):
    """--sim, --config, --out on the command and again on its action (so they may come last)."""
    import argparse
    kw = {"default": argparse.SUPPRESS} if leaf else {}
    parser.add_argument("--sim", action="store_true", help="run on emulated EPOS2 controllers with a "
                        "simulated plant (required from the command line)", **kw)
    parser.add_argument("--config", help="configuration name or TOML path", **(kw or {"default": config_default}))
    parser.add_argument("--out", help=out_help, **(kw or {"default": None}))


def _cmd_robot(args) -> int:
    _need_sim(args)
    summary = run_drive(args.script, config=args.config)
    _write_summary(args.out, summary)
    return 0


def _cmd_winch(args) -> int:
    _need_sim(args)
    summary = run_winch(args.depth, config=args.config, slip=args.slip, offset=tuple(args.offset),
                        closed_loop=not args.open_loop)
    _write_summary(args.out, summary)
    return 0


def _cmd_arm(args) -> int:
    _need_sim(args)
    summary = run_arm(config=args.config, rotation_speed_deg=args.rotation_speed, rate=args.rate, out=args.out)
    _write_summary(args.out, summary)
    return 0


def register(subparsers) -> None:
    """Add ``robot``, ``winch`` and ``arm`` to the ``rhinous`` command line."""
    p = subparsers.add_parser("robot", help="RhinoUS-II base: scripted drive with wheel odometry")
    _common(p, "rhinous2-base", "folder for summary.json", False)
    sub = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    d = sub.add_parser("drive", help="run a drive script (TOML [[step]] v, omega, duration)")
    _common(d, "rhinous2-base", "folder for summary.json", True)
    d.add_argument("script", help="drive script TOML")
    d.set_defaults(func=_cmd_robot)

    w = subparsers.add_parser("winch", help="winch + rotation unit: lattice pass and closed-loop lowering")
    _common(w, "rhinous2-winch", "folder for summary.json", False)
    wsub = w.add_subparsers(dest="action", metavar="ACTION", required=True)
    lw = wsub.add_parser("lower", help="lower the sensor to DEPTH m below the grating")
    _common(lw, "rhinous2-winch", "folder for summary.json", True)
    lw.add_argument("depth", type=float, help="m below the grating, [0, 3.8]")
    lw.add_argument("--slip", type=float, default=0.25, help="simulated drum slip fraction (default 0.25)")
    lw.add_argument("--offset", type=float, nargs=2, default=(0.0, 0.0), metavar=("X", "Y"),
                    help="sensor offset from the lattice opening centre, m")
    lw.add_argument("--open-loop", action="store_true", help="drum encoder only (shows the slip error)")
    lw.set_defaults(func=_cmd_winch)

    a = subparsers.add_parser("arm", help="BWD arm: chapter-5 dataset trajectory on the emulated motors")
    _common(a, "bwd-arm", "folder for summary.json and trajectory.npz", False)
    asub = a.add_subparsers(dest="action", metavar="ACTION", required=True)
    t = asub.add_parser("trajectory", help="overlapping J3 rotations joined by rapid transitions")
    _common(t, "bwd-arm", "folder for summary.json, trajectory.npz and labels.csv", True)
    t.add_argument("--rotation-speed", type=float, default=10.0, help="deg/s of the recorded rotations")
    t.add_argument("--rate", type=float, default=20.0, help="sample rate, Hz")
    t.set_defaults(func=_cmd_arm)
