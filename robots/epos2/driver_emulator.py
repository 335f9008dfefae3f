"""An EPOS2 emulator: object dictionary, CiA 402 state machine, profile generator and a
first-order motor + encoder model; the device side of :mod:`robots.epos2.driver`.

It is served over MAXON SERIAL V2 by :class:`robots.epos2.serial_v2_emulator.SerialGateway`
and over CANopen by :class:`robots.epos2.canopen_link_emulator.CanopenEmulatorNode`.

The motor model: the velocity loop follows its command with a first-order lag
``tau`` (s); the profile generator (trapezoid with the profile velocity, acceleration and
deceleration objects) produces the demand position/velocity; in position modes a
proportional position loop (gain ``kp``, 1/s) closes on the encoder. The encoder reports
whole quadrature counts. Time comes from a clock (``now()``); the emulator integrates
lazily up to the clock's time on every access and in :meth:`Epos2Emulator.advance_to`.

A passive encoder (the winch's roller) is an emulator with ``encoder_source``: position
actual is then read from that callable instead of the motor.

The statusword follows a real EPOS2 (BURC-Agrobot/epos2-emulator startup_sequence.txt, after
the EPOS2 Firmware Specification table 3-4): 0x0140 switch on disabled, 0x0121 ready to
switch on, 0x0123 switched on, 0x0537 operation enabled with the target reached. So:

- bit 8 (maxon: "offset current measured") is always set (the emulator has no current
  offset to measure); a maxon-aware host (uos/epos2_motor_controller ``getState``) reads a
  clear bit 8 as the "start" state;
- bit 4 (voltage enabled) is set only while the power stage is on (operation enabled,
  quick stop active), and bit 5 (quick stop) is not set in *switch on disabled*;
- the operation-mode bits 10, 12 and 13 (target reached, set-point acknowledge / speed,
  following error) are reported only while the power stage is on (0x0121 and 0x0123 have
  bit 10 clear, 0x0537 has it set);
- bit 9 (maxon: "remote", NMT state operational) stays clear: no NMT start is emulated and
  a booted node is pre-operational.
"""

from __future__ import annotations

import math
import threading

from ultrasound.validate import positive
from ultrasound.errors import ParameterError

from . import objects as od
from .objects import ABORT, Cia402State, Command, Mode

__all__ = ["MotorModel", "Epos2Emulator", "SdoAbortCode"]

_S = Cia402State


class MotorModel:
    """Parameters of the emulated motor and encoder.

    Parameters
    ----------
    counts_per_rev : int
        Encoder quadrature counts per motor revolution.
    tau : float
        Velocity-loop time constant, s.
    kp : float
        Position-loop gain, 1/s.
    max_rpm : float
        Speed the motor cannot exceed, rpm.
    """

    def __init__(self, counts_per_rev: int = 2000, tau: float = 0.01, kp: float = 30.0, max_rpm: float = 8000.0):
        self.counts_per_rev = int(positive("counts_per_rev", counts_per_rev, "qc/rev"))
        self.tau = positive("tau", tau, "s")
        self.kp = positive("kp", kp, "1/s")
        self.max_rpm = positive("max_rpm", max_rpm, "rpm")


class Epos2Emulator:
    """One emulated EPOS2 node.

    Parameters
    ----------
    clock : object with ``now()``
        Time source (a :class:`robots.clock.SimClock` in tests).
    motor : MotorModel, optional
    node_id : int
        CAN node ID (1..127).
    encoder_source : callable, optional
        ``f() -> float`` position in qc; makes this a passive encoder node.
    dt : float
        Integration step, s.

    Example
    -------
    >>> from robots.clock import SimClock
    >>> clk = SimClock(); emu = Epos2Emulator(clk)
    >>> emu.read(0x6041, 0) & 0x4F == 0x40     # switch on disabled after boot
    True
    """

    def __init__(self, clock, motor: MotorModel | None = None, node_id: int = 1,
                 encoder_source=None, dt: float = 0.001):
        if not 1 <= int(node_id) <= 127:
            raise ParameterError(f"node_id = {node_id!r} must be in [1, 127]")
        self.clock = clock
        self.motor = motor or MotorModel()
        self.node_id = int(node_id)
        self.encoder_source = encoder_source
        self.dt = positive("dt", dt, "s")
        self.values = {k: d.default for k, d in od.OBJECTS.items()}
        self.state = _S.SWITCH_ON_DISABLED
        self.pos = 0.0          # qc (float; the encoder reports floor)
        self.vel = 0.0          # rpm actual
        self.p_dem = 0.0        # demand position, qc
        self.v_dem = 0.0        # demand velocity, rpm
        self.t = float(clock.now())
        self._last_cw = 0
        self._ppm_target = None   # absolute qc target of the current set-point
        self._setpoint_ack = False
        self._homed = False
        self._in_window = 0.0     # s the position has stayed inside the position window
        self._fault_code = 0
        self.lock = threading.RLock()
        self.values[od.MODES_OF_OPERATION] = 0
        self._refresh()

    # --- motor integration ---------------------------------------------------------------
    def advance_to(self, t: float) -> None:
        """Integrate the motor model up to time ``t`` (s)."""
        with self.lock:
            while self.t < t - 1e-12:
                h = min(self.dt, t - self.t)
                self._step(h)
                self.t += h
            self._refresh()

    def _drive_powered(self) -> bool:
        return self.state in (_S.OPERATION_ENABLED, _S.QUICK_STOP_ACTIVE)

    @staticmethod
    def _ramp(v, v_target, acc, dec, h):
        """Move v toward v_target with acc when |v| grows, dec when it shrinks."""
        if v_target == v:
            return v
        speeding_up = abs(v_target) > abs(v) and (v == 0 or math.copysign(1, v) == math.copysign(1, v_target))
        rate = acc if speeding_up else dec
        step = rate * h
        return v_target if abs(v_target - v) <= step else v + math.copysign(step, v_target - v)

    def _step(self, h: float) -> None:
        m = self.motor
        qc_per_rpm_s = m.counts_per_rev / 60.0      # qc/s per rpm
        mode = self.values[od.MODES_DISPLAY]
        acc = max(1.0, float(self.values[od.PROFILE_ACCELERATION]))
        dec = max(1.0, float(self.values[od.PROFILE_DECELERATION]))
        vmax = min(float(self.values[od.PROFILE_VELOCITY]), float(self.values[od.MAX_PROFILE_VELOCITY]), m.max_rpm)
        position_loop = False
        if not self._drive_powered():
            self.v_dem = 0.0
            v_cmd = 0.0
            self.p_dem = self.pos
        elif self.state == _S.QUICK_STOP_ACTIVE:
            qs = max(1.0, float(self.values[od.QUICK_STOP_DECELERATION]))
            self.v_dem = self._ramp(self.v_dem, 0.0, qs, qs, h)
            v_cmd = self.v_dem
            self.p_dem = self.pos
        elif mode == Mode.PROFILE_POSITION and self._ppm_target is not None:
            halt = bool(self._last_cw & 0x100)
            remaining = self._ppm_target - self.p_dem
            if halt:
                v_goal = 0.0
            else:
                stop_dist = self.v_dem ** 2 / (2.0 * dec) * qc_per_rpm_s
                moving_toward = remaining * self.v_dem > 0
                if abs(remaining) <= max(0.5, abs(self.v_dem) * qc_per_rpm_s * h) and abs(self.v_dem) <= dec * h * 2:
                    self.p_dem = float(self._ppm_target)
                    self.v_dem = 0.0
                    remaining = 0.0
                if remaining == 0.0:
                    v_goal = 0.0
                elif moving_toward and abs(remaining) <= stop_dist:
                    v_goal = 0.0
                else:
                    v_goal = math.copysign(vmax, remaining)
            if remaining != 0.0 or self.v_dem != 0.0:
                self.v_dem = self._ramp(self.v_dem, v_goal, acc, dec, h)
                # never step past the target
                dp = self.v_dem * qc_per_rpm_s * h
                if not halt and abs(dp) > abs(self._ppm_target - self.p_dem) and dp * (self._ppm_target - self.p_dem) > 0:
                    self.p_dem = float(self._ppm_target)
                    self.v_dem = 0.0
                else:
                    self.p_dem += dp
            position_loop = True
        elif mode == Mode.PROFILE_VELOCITY:
            halt = bool(self._last_cw & 0x100)
            target = 0.0 if halt else float(self.values[od.TARGET_VELOCITY])
            target = max(-m.max_rpm, min(m.max_rpm, target))
            self.v_dem = self._ramp(self.v_dem, target, acc, dec, h)
            v_cmd = self.v_dem
            self.p_dem = self.pos
        elif mode == Mode.VELOCITY:
            self.v_dem = max(-m.max_rpm, min(m.max_rpm, float(self.values[od.VELOCITY_MODE_SETTING])))
            v_cmd = self.v_dem
            self.p_dem = self.pos
        elif mode == Mode.POSITION:
            self.p_dem = float(self.values[od.POSITION_MODE_SETTING])
            self.v_dem = 0.0
            position_loop = True
        else:
            self.v_dem = 0.0
            v_cmd = 0.0
            position_loop = mode == Mode.PROFILE_POSITION
        if position_loop:
            v_cmd = self.v_dem + m.kp * (self.p_dem - self.pos) / qc_per_rpm_s
        v_cmd = max(-m.max_rpm, min(m.max_rpm, v_cmd))
        a = math.exp(-h / m.tau)
        v_new = v_cmd + (self.vel - v_cmd) * a
        # exact position increment of the first-order response over h
        self.pos += qc_per_rpm_s * (v_cmd * h + (self.vel - v_cmd) * m.tau * (1.0 - a))
        self.vel = v_new
        tgt = self._ppm_target
        if tgt is not None and self.p_dem == tgt and abs(self.pos - tgt) <= self.values[od.POSITION_WINDOW]:
            self._in_window += h
        else:
            self._in_window = 0.0
        if self._drive_powered() and position_loop:
            if abs(self.p_dem - self.pos) > self.values[od.MAX_FOLLOWING_ERROR]:
                self._enter_fault(0x8611)   # following error

    # --- faults and state machine ----------------------------------------------------------
    def _enter_fault(self, code: int) -> None:
        self.state = _S.FAULT
        self._fault_code = int(code)
        self.values[od.ERROR_REGISTER] |= 0x01 | (0x80 if code in (0x8611,) else 0)
        self.values[(0x1003, 1)] = int(code)
        self.values[(0x1003, 0)] = min(255, self.values[(0x1003, 0)] + 1)
        self._ppm_target = None

    def inject_fault(self, code: int = 0x3210) -> None:
        """Put the node in *fault* with error ``code`` (default 0x3210, overvoltage)."""
        with self.lock:
            self.advance_to(self.clock.now())
            self._enter_fault(code)
            self._refresh()

    def _apply_controlword(self, cw: int) -> None:
        prev = self._last_cw
        self._last_cw = cw
        cmd = od.command_from_controlword(cw)
        s = self.state
        if s == _S.FAULT:
            if cmd == Command.FAULT_RESET and not prev & 0x80:
                self.state = _S.SWITCH_ON_DISABLED
                self._fault_code = 0
                self.values[od.ERROR_REGISTER] = 0
            return
        if cmd == Command.FAULT_RESET:
            return
        if cmd == Command.DISABLE_VOLTAGE:
            self.state = _S.SWITCH_ON_DISABLED
        elif cmd == Command.QUICK_STOP:
            self.state = _S.QUICK_STOP_ACTIVE if s == _S.OPERATION_ENABLED else (
                _S.SWITCH_ON_DISABLED if s in (_S.READY_TO_SWITCH_ON, _S.SWITCHED_ON) else s)
        elif cmd == Command.SHUTDOWN:
            if s in (_S.SWITCH_ON_DISABLED, _S.SWITCHED_ON, _S.OPERATION_ENABLED):
                self.state = _S.READY_TO_SWITCH_ON
        elif cmd == Command.SWITCH_ON:
            if s in (_S.READY_TO_SWITCH_ON, _S.OPERATION_ENABLED):
                self.state = _S.SWITCHED_ON
        elif cmd == Command.ENABLE_OPERATION:
            # from "ready to switch on" this is "switch on + enable operation" (transitions 3 + 4)
            if s in (_S.READY_TO_SWITCH_ON, _S.SWITCHED_ON, _S.QUICK_STOP_ACTIVE):
                self.state = _S.OPERATION_ENABLED
                self.p_dem = self.pos
        if self.state != _S.OPERATION_ENABLED:
            self._ppm_target = None
            self._setpoint_ack = False
            return
        mode = self.values[od.MODES_DISPLAY]
        new_sp = bool(cw & 0x10)
        if mode == Mode.PROFILE_POSITION:
            if new_sp and not prev & 0x10:
                tgt = self.values[od.TARGET_POSITION]
                base = self._ppm_target if (self._ppm_target is not None and not cw & 0x20) else self.p_dem
                if cw & 0x40:   # relative
                    tgt = int(round(base)) + tgt
                self._ppm_target = int(tgt)
                self._setpoint_ack = True
                self._in_window = 0.0
            elif not new_sp:
                self._setpoint_ack = False
        elif mode == Mode.HOMING:
            if new_sp and not prev & 0x10:
                if self.values[od.HOMING_METHOD] not in (35, 37):
                    self._enter_fault(0x6320)  # parameter error: only "actual position" homing emulated
                    return
                offset = self.values[od.HOME_OFFSET]
                shift = offset - self.pos
                self.pos += shift
                self.p_dem = self.pos
                self._homed = True

    # --- status ----------------------------------------------------------------------------
    def _statusword(self) -> int:
        """The statusword as a real EPOS2 shows it (see the module notes)."""
        mask, value = od.STATUSWORD_PATTERNS[self.state]
        sw = value | 0x100                 # offset current measured (maxon bit 8), set from boot
        if self._drive_powered():
            sw |= 0x10                     # voltage enabled: the power stage is on
        mode = self.values[od.MODES_DISPLAY]
        powered = self.state == _S.OPERATION_ENABLED
        if not self._drive_powered():
            return sw                      # the mode bits (10, 12, 13) only while the power stage is on
        if mode == Mode.PROFILE_POSITION:
            tgt = self._ppm_target
            if tgt is None or (self.v_dem == 0.0 and
                               self._in_window >= 1e-3 * self.values[od.POSITION_WINDOW_TIME] - 1e-9):
                sw |= 0x400
            if self._setpoint_ack:
                sw |= 0x1000
        elif mode == Mode.PROFILE_VELOCITY:
            target = 0.0 if self._last_cw & 0x100 else float(self.values[od.TARGET_VELOCITY])
            if self.v_dem == target and abs(self.vel - target) <= self.values[od.VELOCITY_WINDOW]:
                sw |= 0x400
            if abs(self.vel) < 1.0:
                sw |= 0x1000               # speed = 0
        elif mode == Mode.HOMING:
            if self._homed:
                sw |= 0x1400
        if powered and abs(self.p_dem - self.pos) > self.values[od.MAX_FOLLOWING_ERROR]:
            sw |= 0x2000
        return sw

    def _position_actual(self) -> float:
        if self.encoder_source is not None:
            return float(self.encoder_source())
        return self.pos

    def _refresh(self) -> None:
        v = self.values
        v[od.STATUSWORD_IDX] = self._statusword()
        v[od.POSITION_ACTUAL] = _clip32(round(self._position_actual()))
        v[od.VELOCITY_ACTUAL] = _clip32(round(self.vel))
        v[od.POSITION_DEMAND] = _clip32(round(self.p_dem))
        v[od.VELOCITY_DEMAND] = _clip32(round(self.v_dem))

    # --- object access (what every protocol front end calls) -----------------------------------
    def read(self, index: int, sub: int) -> int:
        """Value of object ``(index, sub)``; raises :class:`SdoAbortCode` with a CiA 301 code."""
        with self.lock:
            self.advance_to(self.clock.now())
            d = self._def(index, sub)
            return self.values[(d.index, d.sub)]

    def write(self, index: int, sub: int, value: int) -> None:
        """Write object ``(index, sub)``; raises :class:`SdoAbortCode` on refusal."""
        with self.lock:
            self.advance_to(self.clock.now())
            d = self._def(index, sub)
            key = (d.index, d.sub)
            if d.access != "rw":
                raise SdoAbortCode(ABORT["read_only"])
            lo, hi = d.limits
            if not lo <= int(value) <= hi:
                raise SdoAbortCode(ABORT["range"])
            value = int(value)
            if key == od.MODES_OF_OPERATION:
                if value not in [int(m) for m in od.SUPPORTED_MODES]:
                    raise SdoAbortCode(ABORT["range"])
                self.values[key] = value
                self.values[od.MODES_DISPLAY] = value
                self._ppm_target = None
                self._setpoint_ack = False
            elif key == (0x1003, 0):
                if value != 0:
                    raise SdoAbortCode(ABORT["range"])
                self.values[key] = 0
                self.values[(0x1003, 1)] = 0
            elif key == od.CONTROLWORD_IDX:
                self.values[key] = value
                self._apply_controlword(value)
            else:
                self.values[key] = value
            self._refresh()

    @staticmethod
    def _def(index, sub):
        d = od.OBJECTS.get((int(index), int(sub)))
        if d is None:
            if any(k[0] == int(index) for k in od.OBJECTS):
                raise SdoAbortCode(ABORT["no_subindex"])
            raise SdoAbortCode(ABORT["no_object"])
        return d

    # read-only views for tests and plants
    @property
    def position_qc(self) -> float:
        return self.pos

    @property
    def velocity_rpm(self) -> float:
        return self.vel


class SdoAbortCode(Exception):
    """Internal: an emulator refusal carrying a CiA 301 abort code."""

    def __init__(self, code: int):
        super().__init__(f"abort 0x{code:08X}")
        self.code = code


def _clip32(v) -> int:
    return int(max(-(1 << 31), min((1 << 31) - 1, v)))
