"""Winch with passive roller encoder, rotation unit with slip ring, and the lattice pass planner.

The winch pays the sensor cable out from a drum on a DC motor (an EPOS2 axis in profile
position mode). The cable runs over a passive roller whose encoder measures the length
actually paid out; depth is controlled in closed loop on that roller, because the drum's
own rotation misses the real length (the thesis measured about 25 mm error per 100 mm with
the drum alone). Drum-derived and roller-derived lengths are compared to detect slip.
Depth is measured downward from the grating (0 at the grating, ``max_depth`` = 3.8 m at
the pedestal floor).

The rotation unit turns the sensor about the cable axis through a slip ring, so its angle
is unbounded; it is reported unwrapped and wrapped to (-pi, pi].

The lattice planner gives the yaw angles at which the sensor footprint (34 mm x 22 mm)
passes a grating opening (100 mm x 30 mm) with a stated clearance, for the sensor's
horizontal offset from the opening centre (grating frame: x along the long side).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from acquisition.records import Record
from ultrasound.validate import positive
from ultrasound.config import TomlChecker, setting
from ultrasound.errors import ConfigError, ParameterError

from .clock import WallClock
from .base import counts_per_metre, motor_rpm
from .config import load_config
from .epos2.objects import Mode
from .errors import LimitError, NoSafePassError, RobotError, SlipError

__all__ = ["WinchConfig", "RotationConfig", "LatticeConfig", "load_winch_config", "calibrate_roller_diameter",
           "Winch", "WinchResult", "RotationUnit", "wrap_angle", "safe_yaw_intervals", "plan_yaw",
           "lower_through_lattice"]


#: The drum may pay out at most this multiple of ``max_depth`` (slack / slip guard).
_MAX_DRUM_FACTOR = 2.0


@dataclass(frozen=True)
class WinchConfig:
    """Winch drum, passive roller and depth-control settings (SI units); ``[winch]`` in a file."""

    drum_node: int = setting(5, lo=1, hi=127, required=True)
    roller_node: int = setting(6, lo=1, hi=127, required=True)
    drum_diameter: float = setting(0.060, lo=1e-3, hi=1.0, unit="m", required=True)
    drum_gear_ratio: float = setting(50.0, lo=0.01, hi=10000.0, required=True)
    drum_counts_per_rev: int = setting(2048, lo=1, hi=1 << 24, required=True)
    roller_diameter: float = setting(0.040, lo=1e-3, hi=1.0, unit="m", required=True)
    roller_counts_per_rev: int = setting(4096, lo=1, hi=1 << 24, required=True)
    max_depth: float = setting(3.8, lo=0.01, hi=100.0, unit="m")
    speed: float = setting(0.05, lo=1e-4, hi=2.0, unit="m/s")
    acceleration: float = setting(0.10, lo=1e-4, hi=20.0, unit="m/s^2")
    tolerance: float = setting(0.001, lo=1e-5, hi=0.1, unit="m")
    max_iterations: int = setting(10, lo=1, hi=100)
    slip_threshold: float = setting(0.010, lo=1e-4, hi=1.0, unit="m")

    @property
    def drum_counts_per_metre(self) -> float:
        return counts_per_metre(self.drum_counts_per_rev, self.drum_gear_ratio, self.drum_diameter)

    @property
    def roller_counts_per_metre(self) -> float:
        return counts_per_metre(self.roller_counts_per_rev, 1.0, self.roller_diameter)

    def drum_rpm(self, cable_speed: float) -> float:
        return motor_rpm(cable_speed, self.drum_diameter, self.drum_gear_ratio)


@dataclass(frozen=True)
class RotationConfig:
    """Rotation unit (slip ring) axis settings; ``[rotation]`` in a file."""

    node: int = setting(7, lo=1, hi=127, required=True)
    gear_ratio: float = setting(50.0, lo=0.01, hi=10000.0, required=True)
    counts_per_rev: int = setting(2048, lo=1, hi=1 << 24, required=True)
    speed: float = setting(1.0, lo=1e-3, hi=50.0, unit="rad/s")
    acceleration: float = setting(4.0, lo=1e-3, hi=500.0, unit="rad/s^2")

    @property
    def counts_per_rad(self) -> float:
        return self.counts_per_rev * self.gear_ratio / (2.0 * math.pi)


@dataclass(frozen=True)
class LatticeConfig:
    """Grating opening and sensor footprint; ``[lattice]`` in a file."""

    opening_x: float = setting(0.100, lo=1e-3, hi=10.0, unit="m", required=True)
    opening_y: float = setting(0.030, lo=1e-3, hi=10.0, unit="m", required=True)
    sensor_length: float = setting(0.034, lo=1e-3, hi=10.0, unit="m", required=True)
    sensor_width: float = setting(0.022, lo=1e-3, hi=10.0, unit="m", required=True)
    clearance: float = setting(0.002, lo=0.0, hi=1.0, unit="m")


def load_winch_config(name_or_path="rhinous2-winch") -> tuple[WinchConfig, RotationConfig, LatticeConfig]:
    """Read ``[winch]``, ``[rotation]`` and ``[lattice]``, checking every value.

    Example
    -------
    >>> w, r, lat = load_winch_config()
    >>> w.max_depth, lat.opening_x
    (3.8, 0.1)
    """
    doc, where = load_config(name_or_path)
    ck = TomlChecker(where)
    ck.known(doc, "", {"winch", "rotation", "lattice"})
    w, r, g = (ck.table(doc, t) for t in ("winch", "rotation", "lattice"))
    for tab, name, cls in ((w, "winch", WinchConfig), (r, "rotation", RotationConfig), (g, "lattice", LatticeConfig)):
        ck.known(tab, name, {f.name for f in dataclasses.fields(cls) if "lo" in f.metadata})
    wc = WinchConfig(**ck.fields(w, "winch", WinchConfig))
    if wc.drum_node == wc.roller_node:
        raise ConfigError(f"{where}: drum_node and roller_node must differ, both are {wc.drum_node}")
    rc = RotationConfig(**ck.fields(r, "rotation", RotationConfig))
    gc = LatticeConfig(**ck.fields(g, "lattice", LatticeConfig))
    return wc, rc, gc


def calibrate_roller_diameter(delta_counts: float, known_length: float, counts_per_rev: int) -> float:
    """Roller diameter (m) from the counts measured while a known cable length passed over it.

    ``D = L * counts_per_rev / (pi * delta_counts)``.

    Example
    -------
    >>> round(calibrate_roller_diameter(4096 * 10, 10 * math.pi * 0.04, 4096), 9)
    0.04
    """
    L = positive("known_length", known_length, "m")
    n = float(delta_counts)
    if not math.isfinite(n) or abs(n) < 1:
        raise ParameterError(f"delta_counts = {delta_counts!r} must be at least 1 count in magnitude")
    return L * int(counts_per_rev) / (math.pi * abs(n))


@dataclass(frozen=True)
class WinchResult:
    """Outcome of a depth move (m unless stated)."""

    target: float
    depth: float                 # roller-measured depth at the end
    error: float                 # depth - target
    drum_length: float           # length the drum rotation accounts for
    roller_length: float
    iterations: int
    slip_ratio: float            # 1 - roller / drum length over the move
    slip_detected: bool
    closed_loop: bool

    def as_dict(self) -> dict:
        return {k: (float(v) if isinstance(v, float) else v) for k, v in self.__dict__.items()}


class Winch:
    """Cable drum (EPOS2, profile position) + passive roller encoder (EPOS2 encoder input).

    Parameters
    ----------
    drum : Epos2
        The drum motor's controller.
    roller : Epos2
        The controller whose position actual is the roller encoder.
    config : WinchConfig
    clock : object with ``now()`` / ``sleep()``
    """

    def __init__(self, drum, roller, config: WinchConfig, clock=None):
        self.drum = drum
        self.roller = roller
        self.cfg = config
        self.clock = clock or WallClock()
        self.roller_diameter = config.roller_diameter
        self._drum0 = None
        self._roller0 = None
        self._seq = 0
        self.slip_detected = False

    def enable(self) -> None:
        """Profile-position mode on the drum with the configured speed and acceleration; zero at the grating."""
        self.drum.set_mode(Mode.PROFILE_POSITION)
        self.drum.set_profile(velocity=max(1.0, self.cfg.drum_rpm(self.cfg.speed)),
                              acceleration=max(1.0, self.cfg.drum_rpm(self.cfg.acceleration)))
        self.drum.enable()
        self.zero()

    def zero(self) -> None:
        """Declare the present cable length as depth 0 (sensor at the grating)."""
        self._drum0 = self.drum.position()
        self._roller0 = self.roller.position()
        self.slip_detected = False

    def _need_zero(self):
        if self._drum0 is None:
            raise RobotError("winch not zeroed: call enable() (or zero()) with the sensor at the grating")

    def drum_length(self) -> float:
        """Cable length implied by the drum rotation since zero (m)."""
        self._need_zero()
        return (self.drum.position() - self._drum0) / self.cfg.drum_counts_per_metre

    def roller_length(self) -> float:
        """Cable length measured by the roller since zero (m)."""
        self._need_zero()
        return (self.roller.position() - self._roller0) * math.pi * self.roller_diameter / self.cfg.roller_counts_per_rev

    def depth(self) -> float:
        """Sensor depth below the grating from the roller (m)."""
        return self.roller_length()

    def calibrate_roller(self, known_length: float, delta_counts: float) -> float:
        """Set the roller diameter from a known paid-out length and its counts; returns it (m)."""
        self.roller_diameter = calibrate_roller_diameter(delta_counts, known_length, self.cfg.roller_counts_per_rev)
        return self.roller_diameter

    def check_depth(self, depth: float) -> float:
        d = float(depth)
        if not math.isfinite(d) or not 0.0 <= d <= self.cfg.max_depth:
            raise LimitError(f"depth = {depth!r} m is outside [0, {self.cfg.max_depth:g}] m "
                             f"(0 = at the grating, {self.cfg.max_depth:g} m = the pedestal floor)")
        return d

    def lower_to(self, depth: float, *, closed_loop: bool = True, timeout: float = 600.0,
                 fail_on_slip: bool = False) -> WinchResult:
        """Move the sensor to ``depth`` m below the grating.

        Closed loop: repeated drum moves of the remaining roller-measured error until it is
        within ``tolerance`` (at most ``max_iterations``). Open loop: one drum move, as the
        drum alone believes. Slip (drum and roller lengths differing by more than
        ``slip_threshold``) is reported in the result; with ``fail_on_slip`` it raises
        :class:`SlipError` instead.
        """
        target = self.check_depth(depth)
        self._need_zero()
        t0 = self.clock.now()
        drum_start, roller_start = self.drum_length(), self.roller_length()
        iterations = 0
        while True:
            measured = self.roller_length() if closed_loop else self.drum_length()
            err = target - measured
            if abs(err) <= self.cfg.tolerance or (not closed_loop and iterations == 1):
                break
            if iterations >= self.cfg.max_iterations:
                raise RobotError(f"winch: depth {target:.4f} m not reached after {iterations} moves "
                                 f"(roller says {self.roller_length():.4f} m); check the cable and roller")
            # a cable resting on the floor or slipping badly makes the drum pay out without the
            # roller following: stop before the drum has paid out twice the depth limit
            step = err
            if self.drum_length() + step > _MAX_DRUM_FACTOR * self.cfg.max_depth:
                raise SlipError(f"winch: the drum would pay out {self.drum_length() + step:.3f} m "
                                f"(> {_MAX_DRUM_FACTOR:g} x the {self.cfg.max_depth:g} m limit) to reach "
                                f"{target:.3f} m on the roller: stopped (cable slack or slipping?)")
            left = timeout - (self.clock.now() - t0)
            if left <= 0:
                raise RobotError(f"winch: depth {target:.4f} m not reached within {timeout} s")
            self.drum.move_to(int(round(step * self.cfg.drum_counts_per_metre)), relative=True, wait=True,
                              timeout=left)
            iterations += 1
        drum_len, roller_len = self.drum_length(), self.roller_length()
        moved = drum_len - drum_start
        slip_ratio = 1.0 - (roller_len - roller_start) / moved if abs(moved) > 1e-6 else 0.0
        slip = abs(drum_len - roller_len) > self.cfg.slip_threshold
        self.slip_detected = self.slip_detected or slip
        if slip and fail_on_slip:
            raise SlipError(f"winch slip: drum says {drum_len:.4f} m, roller says {roller_len:.4f} m "
                            f"(difference {abs(drum_len - roller_len) * 1e3:.1f} mm > "
                            f"{self.cfg.slip_threshold * 1e3:.1f} mm)")
        return WinchResult(target=target, depth=roller_len, error=roller_len - target, drum_length=drum_len,
                           roller_length=roller_len, iterations=iterations, slip_ratio=slip_ratio,
                           slip_detected=slip, closed_loop=closed_loop)

    def depth_record(self) -> Record:
        """``winch_depth`` record: payload [depth (roller), drum length] in m."""
        r = Record("winch_depth", self._seq, int(round(self.clock.now() * 1e9)), None,
                   np.array([self.roller_length(), self.drum_length()]),
                   {"units": "m", "positive": "down from the grating", "slip_detected": self.slip_detected})
        self._seq += 1
        return r


def wrap_angle(a):
    """Wrap angle(s) to (-pi, pi].

    Example
    -------
    >>> round(wrap_angle(3 * math.pi / 2), 6), round(wrap_angle(-math.pi), 6)
    (-1.570796, 3.141593)
    """
    w = np.pi - np.mod(np.pi - np.asarray(a, float), 2 * np.pi)
    return float(w) if np.ndim(w) == 0 else w


class RotationUnit:
    """Sensor rotation about the cable axis (EPOS2 profile position, slip ring: unbounded)."""

    def __init__(self, drive, config: RotationConfig, clock=None):
        self.drive = drive
        self.cfg = config
        self.clock = clock or WallClock()
        self._q0 = None
        self._seq = 0

    def enable(self) -> None:
        cpr = self.cfg.counts_per_rad
        rpm = lambda w: w * cpr / self.cfg.counts_per_rev * 60.0  # noqa: E731  rad/s (sensor) -> motor rpm
        self.drive.set_mode(Mode.PROFILE_POSITION)
        self.drive.set_profile(velocity=max(1.0, rpm(self.cfg.speed)), acceleration=max(1.0, rpm(self.cfg.acceleration)))
        self.drive.enable()
        self._q0 = self.drive.position()

    def angle_unwrapped(self) -> float:
        """Total angle turned since enable (rad), any number of turns."""
        if self._q0 is None:
            raise RobotError("rotation unit not enabled: call enable() first")
        return (self.drive.position() - self._q0) / self.cfg.counts_per_rad

    def angle(self) -> float:
        """Angle wrapped to (-pi, pi] (rad)."""
        return wrap_angle(self.angle_unwrapped())

    def rotate_by(self, delta: float, timeout: float = 60.0) -> float:
        """Turn by ``delta`` rad (any size); returns the unwrapped angle reached."""
        d = float(delta)
        if not math.isfinite(d):
            raise ParameterError(f"delta = {delta!r} rad must be finite")
        target_q = self._q0 + int(round((self.angle_unwrapped() + d) * self.cfg.counts_per_rad))
        if abs(target_q) >= 2**31 - 1:
            raise LimitError(f"rotation target {target_q} qc exceeds the controller's 32-bit position range; "
                             "re-home the rotation unit")
        self.drive.move_to(target_q, wait=True, timeout=timeout)
        return self.angle_unwrapped()

    def rotate_to(self, yaw: float, timeout: float = 60.0) -> float:
        """Turn the shortest way to the wrapped angle ``yaw`` (rad); returns the unwrapped angle."""
        return self.rotate_by(wrap_angle(float(yaw) - self.angle()), timeout=timeout)

    def angle_record(self) -> Record:
        """``sensor_yaw`` record: payload [unwrapped, wrapped] in rad."""
        u = self.angle_unwrapped()
        r = Record("sensor_yaw", self._seq, int(round(self.clock.now() * 1e9)), None,
                   np.array([u, wrap_angle(u)]), {"units": "rad", "axis": "cable (z down)"})
        self._seq += 1
        return r


# --- lattice pass planner ----------------------------------------------------------------

def _allowed_quadrant(A: float, B: float, K: float) -> list[tuple[float, float]]:
    """Where A|sin psi| + B|cos psi| <= K on [0, pi/2] (A, B > 0)."""
    R = math.hypot(A, B)
    if K >= R:
        return [(0.0, math.pi / 2)]
    out = []
    phi = math.atan2(B, A)
    s = math.asin(max(-1.0, min(1.0, K / R)))
    if K >= B:   # f(0) = B
        out.append((0.0, max(0.0, s - phi)))
    if K >= A:   # f(pi/2) = A
        out.append((min(math.pi / 2, math.pi - s - phi), math.pi / 2))
    return out


def _intersect(a, b):
    out = []
    for lo1, hi1 in a:
        for lo2, hi2 in b:
            lo, hi = max(lo1, lo2), min(hi1, hi2)
            if lo <= hi:
                out.append((lo, hi))
    return sorted(out)


def safe_yaw_intervals(offset=(0.0, 0.0), lattice: LatticeConfig | None = None,
                       clearance: float | None = None) -> list[tuple[float, float]]:
    """Sensor yaw angles (rad) at which the footprint passes the opening with ``clearance``.

    The sensor's long side is along the grating's x (the opening's 100 mm side) at yaw 0.
    A rectangle lies inside the axis-aligned opening exactly when its bounding box does:
    ``|x0| + (a|cos psi| + b|sin psi|)/2 + c <= W/2`` and
    ``|y0| + (a|sin psi| + b|cos psi|)/2 + c <= H/2``. Each bound is solved in closed form.
    The footprint repeats every pi, so the intervals cover [-pi/2, pi/2]; add pi for the
    other heading.

    Parameters
    ----------
    offset : (2,) sequence
        Sensor centre minus opening centre in the grating frame (m).
    lattice : LatticeConfig, optional
    clearance : float, optional
        Overrides ``lattice.clearance`` (m).

    Returns
    -------
    list of (lo, hi)
        Closed intervals in rad, sorted; empty when no yaw passes.

    Example
    -------
    >>> [tuple(round(math.degrees(v), 2) for v in iv) for iv in safe_yaw_intervals(clearance=0.0)]
    [(-14.89, 14.89)]
    """
    g = lattice or LatticeConfig()
    c = g.clearance if clearance is None else float(clearance)
    if not math.isfinite(c) or c < 0:
        raise ParameterError(f"clearance = {clearance!r} m must be >= 0")
    off = np.asarray(offset, float)
    if off.shape != (2,) or not np.all(np.isfinite(off)):
        raise ParameterError(f"offset must be two finite numbers (x, y in m), got {offset!r}")
    a, b = g.sensor_length, g.sensor_width
    kx = 2.0 * (g.opening_x / 2 - c - abs(off[0]))
    ky = 2.0 * (g.opening_y / 2 - c - abs(off[1]))
    if kx < 0 or ky < 0:
        return []
    # x bound: a|cos| + b|sin| <= kx ;  y bound: a|sin| + b|cos| <= ky
    quad = _intersect(_allowed_quadrant(b, a, kx), _allowed_quadrant(a, b, ky))
    full = sorted([(lo, hi) for lo, hi in quad] + [(-hi, -lo) for lo, hi in quad])
    merged: list[list[float]] = []
    for lo, hi in full:
        if merged and lo <= merged[-1][1] + 1e-15:
            merged[-1][1] = max(merged[-1][1], hi)
        else:
            merged.append([lo, hi])
    return [(float(lo), float(hi)) for lo, hi in merged]


def plan_yaw(current_yaw: float, offset=(0.0, 0.0), lattice: LatticeConfig | None = None,
             clearance: float | None = None) -> float:
    """The safe yaw (wrapped, rad) nearest to ``current_yaw``; :class:`NoSafePassError` if none.

    Example
    -------
    >>> round(math.degrees(plan_yaw(math.radians(40.0), clearance=0.0)), 2)
    14.89
    """
    g = lattice or LatticeConfig()
    ivs = safe_yaw_intervals(offset, g, clearance)
    c = g.clearance if clearance is None else clearance
    if not ivs:
        raise NoSafePassError(
            f"no yaw lets the {g.sensor_length * 1e3:.0f} mm x {g.sensor_width * 1e3:.0f} mm sensor pass the "
            f"{g.opening_x * 1e3:.0f} mm x {g.opening_y * 1e3:.0f} mm opening with {c * 1e3:.1f} mm clearance "
            f"at offset ({offset[0] * 1e3:.1f}, {offset[1] * 1e3:.1f}) mm: lowering refused")
    cur = wrap_angle(current_yaw)
    best, best_d = None, math.inf
    for k in (-1, 0, 1, 2, -2):
        for lo, hi in ivs:
            lo_k, hi_k = lo + k * math.pi, hi + k * math.pi
            cand = min(max(cur, lo_k), hi_k)
            d = abs(cand - cur)
            if d < best_d - 1e-15:
                best, best_d = cand, d
    return wrap_angle(best)


def lower_through_lattice(winch: Winch, rotation: RotationUnit, depth: float, offset=(0.0, 0.0),
                          lattice: LatticeConfig | None = None, **kwargs):
    """Plan the yaw, turn the sensor to it, then lower; nothing moves if no safe yaw exists.

    Returns ``(yaw, WinchResult)``.
    """
    winch.check_depth(depth)
    yaw = plan_yaw(rotation.angle(), offset, lattice)
    rotation.rotate_to(yaw)
    return yaw, winch.lower_to(depth, **kwargs)

