"""``rhinous arm --sim trajectory``: the BWD wire-driven arm's chapter-5 dataset trajectory.

Runs against emulated EPOS2 controllers (simulated clock), prints the figures and, with
``--out DIR``, writes ``DIR/summary.json`` (see :mod:`fusion.cli.robot`)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ultrasound.errors import ParameterError

from ._robots import need_sim, sim_command, write_summary

__all__ = ["register", "run", "run_arm"]


def run_arm(*, config="bwd-arm", rotation_speed_deg: float = 10.0, rate: float = 20.0, out=None,
            echo=print) -> dict:
    """The chapter-5 trajectory, streamed to the emulated arm motors; tracking figures."""
    from robots.arm import BwdArm, load_arm_config, thesis_trajectory
    from robots.sim import ArmSim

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


def run(args) -> int:
    """``rhinous arm --sim``."""
    need_sim(args)
    summary = run_arm(config=args.config, rotation_speed_deg=args.rotation_speed, rate=args.rate, out=args.out)
    write_summary(args.out, summary, command="arm", force=args.force)
    return 0


def register(subparsers) -> None:
    """Add ``rhinous arm`` to the command line."""
    t = sim_command(subparsers, "arm", "BWD arm: chapter-5 dataset trajectory on the emulated motors", "trajectory",
                    "overlapping J3 rotations joined by rapid transitions", "bwd-arm",
                    "folder for summary.json and trajectory.npz", "folder for summary.json, trajectory.npz and labels.csv")
    t.add_argument("--rotation-speed", type=float, default=10.0, help="deg/s of the recorded rotations")
    t.add_argument("--rate", type=float, default=20.0, help="sample rate, Hz")
    t.set_defaults(func=run)
