"""RhinoUS-II wheeled base: differential-drive kinematics, wheel odometry with covariance,
game-pad teleop with velocity / acceleration limits, and a command watchdog.

Four independently driven wheels; the two wheels of each side are commanded the same
speed (ipsilateral pairs synchronised), so the base is a differential drive of track
width ``b``: ``v_l = v - omega b / 2``, ``v_r = v + omega b / 2``. Poses are in the world
frame of the grating floor: x forward, y left, heading ``theta`` (rad) about z.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from acquisition.records import Record
from ultrasound.validate import in_range, positive
from ultrasound.config import TomlChecker, setting
from ultrasound.errors import ConfigError

from .clock import WallClock
from .config import load_config
from .epos2.objects import Mode
from .errors import LimitError

__all__ = ["BaseConfig", "load_base_config", "wheel_speeds", "body_twist", "DiffDriveOdometry",
           "TeleopMapper", "RhinoBase"]

_WHEELS = ("front_left", "rear_left", "front_right", "rear_right")


def counts_per_metre(counts_per_rev: float, gear_ratio: float, diameter: float) -> float:
    """Motor encoder counts per metre of surface travel of a wheel or drum of ``diameter`` m
    behind a ``gear_ratio`` reduction (1 for an encoder on the wheel itself)."""
    return counts_per_rev * gear_ratio / (math.pi * diameter)


def motor_rpm(surface_speed: float, diameter: float, gear_ratio: float) -> float:
    """Motor speed (rpm) that moves the surface of a wheel or drum of ``diameter`` m at ``surface_speed`` m/s."""
    return surface_speed / (math.pi * diameter) * 60.0 * gear_ratio


@dataclass(frozen=True)
class BaseConfig:
    """Geometry, drive train and limits of the base (SI units)."""

    wheel_diameter: float = setting(0.300, lo=0.01, hi=2.0, unit="m", required=True)
    track_width: float = setting(0.600, lo=0.05, hi=5.0, unit="m", required=True)
    gear_ratio: float = setting(100.0, lo=0.01, hi=10000.0, required=True)
    counts_per_rev: int = setting(4096, lo=1, hi=1 << 24, required=True)
    right_motor_sign: int = -1
    max_speed: float = setting(0.30, lo=1e-3, hi=5.0, unit="m/s")
    max_yaw_rate: float = setting(1.0, lo=1e-3, hi=20.0, unit="rad/s")
    max_acceleration: float = setting(0.5, lo=1e-3, hi=20.0, unit="m/s^2")
    max_yaw_acceleration: float = setting(2.0, lo=1e-3, hi=100.0, unit="rad/s^2")
    watchdog_timeout: float = setting(0.200, lo=0.005, hi=10.0, unit="s")
    deadzone: float = setting(0.05, lo=0.0, hi=0.5)
    nodes: tuple = (1, 2, 3, 4)
    k_left: float = 1e-4
    k_right: float = 1e-4

    @property
    def counts_per_metre(self) -> float:
        """Encoder counts per metre of wheel travel."""
        return counts_per_metre(self.counts_per_rev, self.gear_ratio, self.wheel_diameter)

    def motor_rpm(self, wheel_speed: float) -> float:
        """Motor speed (rpm) for a wheel surface speed (m/s)."""
        return motor_rpm(wheel_speed, self.wheel_diameter, self.gear_ratio)


def load_base_config(name_or_path="rhinous2-base") -> BaseConfig:
    """Read a base configuration (``[base]``, ``[base.nodes]``, ``[odometry]``), checking every value.

    Example
    -------
    >>> load_base_config().wheel_diameter
    0.3
    """
    doc, where = load_config(name_or_path)
    b = doc.get("base")
    if not isinstance(b, dict):
        raise ConfigError(f"{where}: missing the [base] table")
    ck = TomlChecker(where)
    ck.known(doc, "", {"base", "odometry"})
    ck.known(b, "base", {f.name for f in dataclasses.fields(BaseConfig) if "lo" in f.metadata}
             | {"right_motor_sign", "nodes"})
    nodes = b.get("nodes", {})
    ck.known(nodes, "base.nodes", set(_WHEELS))
    defaults = BaseConfig()
    ids = tuple(ck.number(nodes, "base.nodes", k, int, 1, 127, d) for k, d in zip(_WHEELS, defaults.nodes))
    if len(set(ids)) != 4:
        raise ConfigError(f"{where}: [base.nodes] IDs {ids} must be four different CAN node IDs")
    sign = ck.number(b, "base", "right_motor_sign", int, -1, 1, defaults.right_motor_sign)
    if sign == 0:
        raise ConfigError(f"{where}: [base] right_motor_sign must be -1 or 1, got 0")
    o = doc.get("odometry", {})
    ck.known(o, "odometry", {"k_left", "k_right"})
    k = {key: ck.number(o, "odometry", key, float, 0.0, 1.0, getattr(defaults, key), "m^2/m")
         for key in ("k_left", "k_right")}
    return BaseConfig(**ck.fields(b, "base", BaseConfig), right_motor_sign=sign, nodes=ids, **k)


def wheel_speeds(v: float, omega: float, track_width: float) -> tuple[float, float]:
    """Left and right wheel surface speeds (m/s) for a body twist (v m/s, omega rad/s).

    Example
    -------
    >>> wheel_speeds(0.2, 1.0, 0.6)
    (-0.09999999999999998, 0.5)
    """
    b = positive("track_width", track_width, "m")
    return float(v) - float(omega) * b / 2.0, float(v) + float(omega) * b / 2.0


def body_twist(v_left: float, v_right: float, track_width: float) -> tuple[float, float]:
    """Body twist ``(v, omega)`` from the left / right wheel speeds; inverse of :func:`wheel_speeds`.

    Example
    -------
    >>> body_twist(*wheel_speeds(0.2, 1.0, 0.6), 0.6)
    (0.2, 1.0)
    """
    b = positive("track_width", track_width, "m")
    return (float(v_left) + float(v_right)) / 2.0, (float(v_right) - float(v_left)) / b


class DiffDriveOdometry:
    """Wheel odometry from encoder counts, with first-order covariance propagation.

    Each side's travel increment ``ds`` carries the variance ``k |ds|`` (independent
    sides); the pose covariance is ``P <- Fx P Fx^T + Fu Q Fu^T`` for the midpoint-heading
    motion model.

    Parameters
    ----------
    config : BaseConfig

    Example
    -------
    >>> odo = DiffDriveOdometry(BaseConfig())
    >>> n = BaseConfig().counts_per_metre      # one metre straight ahead
    >>> _ = odo.update(0, 0); _ = odo.update(n, n); [round(float(v), 4) for v in odo.pose]
    [1.0, 0.0, 0.0]
    """

    def __init__(self, config: BaseConfig):
        self.cfg = config
        self.pose = np.zeros(3)
        self.cov = np.zeros((3, 3))
        self.distance = 0.0
        self._last = None

    def reset(self, pose=(0.0, 0.0, 0.0)) -> None:
        self.pose = np.asarray(pose, float).copy()
        self.cov = np.zeros((3, 3))
        self.distance = 0.0
        self._last = None

    def update(self, counts_left: float, counts_right: float) -> np.ndarray:
        """Advance with the side encoder counts (mean of each pair, in the wheel's forward sense)."""
        c = np.array([counts_left, counts_right], float)
        if self._last is None:           # the first reading is the reference
            self._last = c
            return self.pose
        d = (c - self._last) / self.cfg.counts_per_metre
        self._last = c
        return self.step(d[0], d[1])

    def step(self, ds_left: float, ds_right: float) -> np.ndarray:
        """Advance with the travel of each side (m)."""
        b = self.cfg.track_width
        ds = (ds_left + ds_right) / 2.0
        dth = (ds_right - ds_left) / b
        x, y, th = self.pose
        hm = th + dth / 2.0
        c, s = math.cos(hm), math.sin(hm)
        if abs(dth) > 1e-9:               # exact arc of constant curvature
            r = ds / dth
            self.pose = np.array([x + r * (math.sin(th + dth) - math.sin(th)),
                                  y - r * (math.cos(th + dth) - math.cos(th)), th + dth])
        else:
            self.pose = np.array([x + ds * c, y + ds * s, th + dth])
        fx = np.array([[1.0, 0.0, -ds * s], [0.0, 1.0, ds * c], [0.0, 0.0, 1.0]])
        # d(pose)/d(ds_right, ds_left)
        fu = np.array([[c / 2 - ds * s / (2 * b), c / 2 + ds * s / (2 * b)],
                       [s / 2 + ds * c / (2 * b), s / 2 - ds * c / (2 * b)],
                       [1.0 / b, -1.0 / b]])
        q = np.diag([self.cfg.k_right * abs(ds_right), self.cfg.k_left * abs(ds_left)])
        self.cov = fx @ self.cov @ fx.T + fu @ q @ fu.T
        self.distance += abs(ds)
        return self.pose


class TeleopMapper:
    """Game-pad axes -> body twist, with dead zone, velocity and acceleration limits.

    ``forward`` and ``turn`` are axis values in [-1, 1] (forward / back, turn left > 0).

    Example
    -------
    >>> t = TeleopMapper(BaseConfig())
    >>> t.update(1.0, 0.0, dt=0.1)     # accelerates at 0.5 m/s^2: 0.05 m/s after 0.1 s
    (0.05, 0.0)
    """

    def __init__(self, config: BaseConfig):
        self.cfg = config
        self.v = 0.0
        self.omega = 0.0

    def _axis(self, name, a):
        a = in_range(name, a, -1.0, 1.0)
        dz = self.cfg.deadzone
        if abs(a) <= dz:
            return 0.0
        return math.copysign((abs(a) - dz) / (1.0 - dz), a)

    def target(self, forward: float, turn: float) -> tuple[float, float]:
        """Unlimited-rate twist the axes ask for (already inside the velocity limits)."""
        return self._axis("forward", forward) * self.cfg.max_speed, self._axis("turn", turn) * self.cfg.max_yaw_rate

    def update(self, forward: float, turn: float, dt: float) -> tuple[float, float]:
        """Step the rate-limited twist by ``dt`` s toward the axes' target."""
        dt = positive("dt", dt, "s")
        vt, wt = self.target(forward, turn)
        dv = max(-self.cfg.max_acceleration * dt, min(self.cfg.max_acceleration * dt, vt - self.v))
        dw = max(-self.cfg.max_yaw_acceleration * dt, min(self.cfg.max_yaw_acceleration * dt, wt - self.omega))
        self.v = round(self.v + dv, 12)
        self.omega = round(self.omega + dw, 12)
        return self.v, self.omega


class RhinoBase:
    """The base: four EPOS2 wheel drives in profile-velocity mode, odometry and watchdog.

    Parameters
    ----------
    drives : dict
        ``{"front_left": Epos2, "rear_left": ..., "front_right": ..., "rear_right": ...}``.
    config : BaseConfig
    clock : object with ``now()`` / ``sleep()``

    The control loop calls :meth:`update` periodically; it reads the encoders, advances
    the odometry and, if neither :meth:`command` nor :meth:`heartbeat` came within
    ``watchdog_timeout``, commands zero velocity (``watchdog_tripped`` is then True
    until the next command).
    """

    def __init__(self, drives: dict, config: BaseConfig, clock=None):
        missing = [w for w in _WHEELS if w not in drives]
        if missing:
            raise ConfigError(f"RhinoBase needs drives for {list(_WHEELS)}; missing {missing}")
        self.drives = drives
        self.cfg = config
        self.clock = clock or WallClock()
        self.odometry = DiffDriveOdometry(config)
        self.last_command_time = None
        self.watchdog_tripped = False
        self.commanded = (0.0, 0.0)
        self.stop_time = None
        self._seq = 0

    def enable(self) -> None:
        """Profile-velocity mode on every wheel, acceleration limit loaded, operation enabled."""
        acc_rpm_s = self.cfg.motor_rpm(self.cfg.max_acceleration + self.cfg.max_yaw_acceleration * self.cfg.track_width / 2)
        vmax = self.cfg.motor_rpm(self.cfg.max_speed + self.cfg.max_yaw_rate * self.cfg.track_width / 2)
        for name in _WHEELS:
            d = self.drives[name]
            d.set_mode(Mode.PROFILE_VELOCITY)
            d.set_profile(velocity=max(1.0, vmax * 1.05), acceleration=max(1.0, acc_rpm_s))
            d.enable()
            d.set_velocity(0)
        self.odometry.update(*self._side_counts())
        self.last_command_time = self.clock.now()

    def _sign(self, name):
        return self.cfg.right_motor_sign if name.endswith("right") else 1

    def _side_counts(self):
        c = {n: self._sign(n) * self.drives[n].position() for n in _WHEELS}
        return (c["front_left"] + c["rear_left"]) / 2.0, (c["front_right"] + c["rear_right"]) / 2.0

    def _send(self, v, omega):
        vl, vr = wheel_speeds(v, omega, self.cfg.track_width)
        for name in _WHEELS:
            ws = vl if name.endswith("left") else vr
            self.drives[name].set_velocity(self._sign(name) * self.cfg.motor_rpm(ws))
        self.commanded = (float(v), float(omega))

    def command(self, v: float, omega: float) -> None:
        """Drive at ``v`` m/s and ``omega`` rad/s (limits enforced: :class:`LimitError`); feeds the watchdog."""
        if not math.isfinite(v) or abs(v) > self.cfg.max_speed + 1e-12:
            raise LimitError(f"v = {v!r} m/s is outside [-{self.cfg.max_speed}, {self.cfg.max_speed}] m/s")
        if not math.isfinite(omega) or abs(omega) > self.cfg.max_yaw_rate + 1e-12:
            raise LimitError(f"omega = {omega!r} rad/s is outside [-{self.cfg.max_yaw_rate}, {self.cfg.max_yaw_rate}] rad/s")
        self._send(v, omega)
        self.last_command_time = self.clock.now()
        self.watchdog_tripped = False
        self.stop_time = None

    def heartbeat(self) -> None:
        """Keep the present command alive (feeds the watchdog)."""
        self.last_command_time = self.clock.now()

    def update(self) -> np.ndarray:
        """Read the encoders, advance the odometry, enforce the watchdog; returns the pose."""
        now = self.clock.now()
        if (not self.watchdog_tripped and self.last_command_time is not None
                and now - self.last_command_time > self.cfg.watchdog_timeout):
            self._send(0.0, 0.0)
            self.watchdog_tripped = True
            self.stop_time = now
        return self.odometry.update(*self._side_counts())

    def stop(self) -> None:
        """Command zero velocity now."""
        self._send(0.0, 0.0)
        self.stop_time = self.clock.now()

    def pose_record(self) -> Record:
        """The odometry as a ``wheel_odometry`` record: payload [x, y, theta, P (9, row-major)]."""
        payload = np.concatenate([self.odometry.pose, self.odometry.cov.ravel()])
        r = Record("wheel_odometry", self._seq, int(round(self.clock.now() * 1e9)), None, payload,
                   {"units": "m, m, rad; covariance m^2, m rad, rad^2", "frame": "grating floor"})
        self._seq += 1
        return r
