"""Simulated rigs: emulated EPOS2 controllers wired to plant models, on a simulated clock.

Each rig builds the emulators, serves them over MAXON SERIAL V2 on an in-memory link
(:func:`acquisition.transport.virtual_pair`) through one USB gateway, and hands back
real :class:`~robots.epos2.driver.Epos2` drivers, so the controllers under test talk the
same wire protocol as on hardware. The plants integrate the ground truth the tests and
the CLI compare against.
"""

from __future__ import annotations

import math

import numpy as np

from acquisition.transport import virtual_pair

from .arm import BwdArm, Trajectory
from .base import BaseConfig, RhinoBase, _WHEELS
from .clock import SimClock
from .epos2.driver import Epos2
from .epos2.driver_emulator import Epos2Emulator, MotorModel
from .epos2.serial_v2 import SerialV2Link
from .epos2.serial_v2_emulator import SerialGateway
from .winch import RotationConfig, RotationUnit, Winch, WinchConfig

__all__ = ["SerialRig", "BaseSim", "WinchSim", "ArmSim"]


class SerialRig:
    """A USB gateway serving ``emulators`` and a host link to it; :meth:`drive` makes drivers."""

    def __init__(self, clock, emulators, usb_node=None, timeout: float = 2.0):
        self.clock = clock
        self.host, dev = virtual_pair("epos2-usb")
        self.gateway = SerialGateway(dev, emulators, usb_node=usb_node).start()
        self.link = SerialV2Link(self.host, timeout=timeout)

    def drive(self, node_id: int, timeout: float = 2.0) -> Epos2:
        return Epos2(self.link, node_id, clock=self.clock, timeout=timeout)

    def close(self) -> None:
        self.gateway.stop()
        self.host.close()


class BaseSim:
    """The RhinoUS-II base on the simulated floor.

    Parameters
    ----------
    config : BaseConfig
        What the controller believes.
    true_wheel_diameter, true_track_width : float, optional
        The plant's actual values (m); default the nominal ones. An effective track
        width larger than the nominal one models skid-steer scrubbing of a 4-wheel base.
    clock : SimClock, optional

    The ground-truth pose ``truth`` (x, y, theta) integrates the emulated wheel speeds.
    """

    def __init__(self, config: BaseConfig, *, true_wheel_diameter=None, true_track_width=None, clock=None):
        self.cfg = config
        self.clock = clock or SimClock(max_step=0.002)
        self.d_true = float(true_wheel_diameter or config.wheel_diameter)
        self.b_true = float(true_track_width or config.track_width)
        motor = MotorModel(counts_per_rev=config.counts_per_rev, tau=0.02, kp=30.0, max_rpm=10000.0)
        self.emulators = {name: Epos2Emulator(self.clock, motor, node_id=nid, dt=0.002)
                          for name, nid in zip(_WHEELS, config.nodes)}
        self.truth = np.zeros(3)
        self.t = self.clock.now()
        self.clock.register(self)
        self.rig = SerialRig(self.clock, list(self.emulators.values()))
        self.base = RhinoBase({n: self.rig.drive(self.emulators[n].node_id) for n in _WHEELS}, config, self.clock)

    def _wheel_speed(self, name) -> float:
        sign = self.cfg.right_motor_sign if name.endswith("right") else 1
        rpm = sign * self.emulators[name].velocity_rpm
        return rpm / 60.0 / self.cfg.gear_ratio * math.pi * self.d_true

    def advance_to(self, t: float) -> None:
        for e in self.emulators.values():
            e.advance_to(t)
        h = t - self.t
        if h <= 0:
            return
        vl = (self._wheel_speed("front_left") + self._wheel_speed("rear_left")) / 2
        vr = (self._wheel_speed("front_right") + self._wheel_speed("rear_right")) / 2
        v, w = (vl + vr) / 2, (vr - vl) / self.b_true
        x, y, th = self.truth
        hm = th + w * h / 2
        self.truth = np.array([x + v * h * math.cos(hm), y + v * h * math.sin(hm), th + w * h])
        self.t = t

    def run(self, v: float, omega: float, duration: float, period: float = 0.02, heartbeat: bool = True):
        """Command (v, omega) and run the control loop for ``duration`` s (heartbeat each period)."""
        self.base.command(v, omega)
        n = max(1, int(round(duration / period)))
        for _ in range(n):
            self.clock.sleep(period)
            if heartbeat:
                self.base.heartbeat()
            self.base.update()

    def close(self) -> None:
        self.rig.close()


class WinchSim:
    """Winch drum, passive roller and rotation unit on emulated EPOS2 nodes.

    Parameters
    ----------
    config : WinchConfig
        What the controller believes (drum and roller diameters).
    rotation : RotationConfig, optional
    slip : float
        Fraction of the drum-paid length the cable does not actually move (0.25 = 25 %).
    true_roller_diameter : float, optional
        The roller's real diameter (m); default the configured one.

    ``cable_length`` is the true length paid out below the grating (m).
    """

    def __init__(self, config: WinchConfig, rotation: RotationConfig | None = None, *, slip: float = 0.0,
                 true_roller_diameter=None, clock=None):
        if not 0.0 <= slip < 1.0:
            from ultrasound.errors import ParameterError
            raise ParameterError(f"slip = {slip!r} must be in [0, 1)")
        self.cfg = config
        self.rcfg = rotation or RotationConfig()
        self.clock = clock or SimClock(max_step=0.002)
        self.slip = float(slip)
        self.roller_d_true = float(true_roller_diameter or config.roller_diameter)
        self.cable_length = 0.0
        self.drum_emu = Epos2Emulator(self.clock, MotorModel(counts_per_rev=config.drum_counts_per_rev, tau=0.01),
                                      node_id=config.drum_node, dt=0.002)
        self.roller_emu = Epos2Emulator(self.clock, node_id=config.roller_node, encoder_source=self._roller_counts)
        self.rot_emu = Epos2Emulator(self.clock, MotorModel(counts_per_rev=self.rcfg.counts_per_rev, tau=0.01),
                                     node_id=self.rcfg.node, dt=0.002)
        self._drum_last = self.drum_emu.position_qc
        self.clock.register(self.drum_emu)
        self.clock.register(self.rot_emu)
        self.clock.register(self)
        self.rig = SerialRig(self.clock, [self.drum_emu, self.roller_emu, self.rot_emu])
        self.winch = Winch(self.rig.drive(config.drum_node, timeout=600.0), self.rig.drive(config.roller_node),
                           config, self.clock)
        self.rotation = RotationUnit(self.rig.drive(self.rcfg.node, timeout=60.0), self.rcfg, self.clock)

    def _roller_counts(self) -> float:
        return self.cable_length / (math.pi * self.roller_d_true) * self.cfg.roller_counts_per_rev

    def advance_to(self, t: float) -> None:
        self.drum_emu.advance_to(t)
        q = self.drum_emu.position_qc
        d_drum = (q - self._drum_last) / self.cfg.drum_counts_per_metre
        self._drum_last = q
        self.cable_length += (1.0 - self.slip) * d_drum
        self.rot_emu.advance_to(t)

    @property
    def sensor_yaw(self) -> float:
        """True unwrapped sensor angle (rad)."""
        return self.rot_emu.position_qc / self.rcfg.counts_per_rad

    def close(self) -> None:
        self.rig.close()


class ArmSim:
    """The BWD arm's five motors (m1, m2w, m2f, m3w, m3f) on emulated EPOS2 nodes 11..15.

    :meth:`play` streams a joint trajectory through the transmissions to the motors in
    maxon position mode (one set-point per sample) and reads the encoders back.
    """

    NODES = (11, 12, 13, 14, 15)

    def __init__(self, arm: BwdArm, clock=None):
        self.arm = arm
        self.clock = clock or SimClock(max_step=0.002)
        cpr = arm.cfg.motor_counts_per_rev
        self.emulators = [Epos2Emulator(self.clock, MotorModel(counts_per_rev=cpr, tau=0.005, kp=60.0),
                                        node_id=n, dt=0.002) for n in self.NODES]
        for e in self.emulators:
            e.values[(0x6065, 0)] = 10 * cpr        # following-error window: 10 motor turns
            self.clock.register(e)
        self.rig = SerialRig(self.clock, self.emulators)
        self.drives = [self.rig.drive(n) for n in self.NODES]

    def enable(self) -> None:
        from .epos2.objects import Mode
        for d in self.drives:
            d.set_mode(Mode.POSITION)
            d.enable()

    def play(self, traj: Trajectory) -> np.ndarray:
        """Follow ``traj``; returns the measured joint angles (n, 3) rad, one row per sample."""
        cpr = self.arm.cfg.motor_counts_per_rev
        out = np.empty_like(traj.q)
        t_prev = traj.t[0]
        for i, (t, q) in enumerate(zip(traj.t, traj.q)):
            counts = self.arm.motors_to_counts(self.arm.joints_to_motors(q)[0])
            for d, c in zip(self.drives, counts):
                d.set_position_setpoint(int(c))
            self.clock.sleep(max(0.0, t - t_prev))
            t_prev = t
            theta = np.array([d.position() for d in self.drives]) * 2 * math.pi / cpr
            out[i] = self.arm.motors_to_joints(theta)[0]
        return out

    def close(self) -> None:
        self.rig.close()
