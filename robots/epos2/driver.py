"""EPOS2 driver: one API over the MAXON SERIAL V2 (USB) and CANopen back ends.

:class:`Epos2` talks through a link, a :class:`robots.epos2.link.Link` (raw object values
in and out, :class:`~robots.errors.SdoAbort` when the controller refuses):
:class:`robots.epos2.serial_v2.SerialV2Link` (ReadObject / WriteObject frames on an
:mod:`acquisition.transport` transport; EPOS2 command set by default, EPOS4 on request) or :class:`robots.epos2.canopen_link.CanopenLink`
(SDO). It builds the device control on top: the CiA 402 state is always read back from
the statusword, never assumed, and every blocking call has a timeout. The device side is
:class:`robots.epos2.driver_emulator.Epos2Emulator`.
"""

from __future__ import annotations

from dataclasses import dataclass

from acquisition.errors import TransportTimeout
from ultrasound.validate import positive
from ultrasound.errors import ParameterError

from ..clock import WallClock
from ..errors import DriveFault, DriveStateError
from . import objects as od
from .link import Link
from .objects import CONTROLWORD, Cia402State, Command, Mode

__all__ = ["DriveState", "Epos2"]

@dataclass(frozen=True)
class DriveState:
    """A snapshot read from the controller (controller units: qc, rpm)."""

    statusword: int
    state: Cia402State
    mode: int
    position: int
    velocity: int
    error_register: int
    target_reached: bool
    setpoint_ack: bool
    following_error: bool

    @property
    def fault(self) -> bool:
        return self.state in (Cia402State.FAULT, Cia402State.FAULT_REACTION_ACTIVE)


class Epos2:
    """Device control of one EPOS2 node over any link.

    Parameters
    ----------
    link : robots.epos2.link.Link
        :class:`~robots.epos2.serial_v2.SerialV2Link` or :class:`~robots.epos2.canopen_link.CanopenLink`.
    node_id : int
        0 = the USB-connected unit (serial link only), 1..127 = CAN node.
    clock : object with ``now()`` and ``sleep(dt)``
        :class:`robots.clock.WallClock` on hardware, :class:`~robots.clock.SimClock` in tests.
    timeout : float
        Default limit of the blocking calls (state transitions, set-point handshakes), s.
    poll : float
        Statusword polling period while waiting, s.

    Example
    -------
    >>> from acquisition.transport import virtual_pair
    >>> from robots import Epos2Emulator, SerialGateway, SerialV2Link, SimClock
    >>> clk = SimClock(); host, dev = virtual_pair()
    >>> emu = Epos2Emulator(clk); clk.register(emu)
    >>> gw = SerialGateway(dev, [emu]).start()
    >>> drive = Epos2(SerialV2Link(host), 0, clock=clk)
    >>> _ = drive.set_mode(Mode.PROFILE_POSITION); drive.enable().value
    'operation enabled'
    >>> abs(drive.move_to(5000, wait=True).position - 5000) <= 20    # inside the position window
    True
    >>> gw.stop(); host.close()
    """

    def __init__(self, link, node_id: int = 0, *, clock=None, timeout: float = 2.0, poll: float = 0.005):
        if not 0 <= int(node_id) <= 127:
            raise ParameterError(f"node_id = {node_id!r} must be in [0, 127]")
        if not isinstance(link, Link):
            raise ParameterError(f"link {type(link).__name__} is not a robots.epos2.link.Link "
                                 "(read_raw, write_raw, close)")
        self.link = link
        self.node_id = int(node_id)
        self.clock = clock or WallClock()
        self.timeout = positive("timeout", timeout, "s")
        self.poll = positive("poll", poll, "s")
        self._cw = 0

    # --- raw object access ---------------------------------------------------------------
    def read(self, key) -> int:
        """Read object ``key = (index, sub)`` as an integer."""
        d = od.obj(*key)
        return od.decode_value(d, self.link.read_raw(self.node_id, d.index, d.sub))

    def write(self, key, value: int) -> None:
        """Write object ``key = (index, sub)`` (range-checked against its data type)."""
        d = od.obj(*key)
        self.link.write_raw(self.node_id, d.index, d.sub, od.encode_value(d, value))

    def _controlword(self, cw: int) -> None:
        self.write(od.CONTROLWORD_IDX, cw)
        self._cw = cw

    # --- state ------------------------------------------------------------------------------
    def statusword(self) -> int:
        return self.read(od.STATUSWORD_IDX)

    def state(self) -> Cia402State:
        """The CiA 402 state, decoded from a fresh statusword read."""
        return od.state_from_statusword(self.statusword())

    def read_state(self) -> DriveState:
        """Statusword, state, mode, position (qc), velocity (rpm) and error register."""
        sw = self.statusword()
        return DriveState(
            statusword=sw, state=od.state_from_statusword(sw), mode=self.read(od.MODES_DISPLAY),
            position=self.read(od.POSITION_ACTUAL), velocity=self.read(od.VELOCITY_ACTUAL),
            error_register=self.read(od.ERROR_REGISTER), target_reached=bool(sw & 0x400),
            setpoint_ack=bool(sw & 0x1000), following_error=bool(sw & 0x2000))

    def position(self) -> int:
        """Position actual value (0x6064), qc."""
        return self.read(od.POSITION_ACTUAL)

    def velocity(self) -> int:
        """Velocity actual value (0x606C), rpm."""
        return self.read(od.VELOCITY_ACTUAL)

    def error_code(self) -> int:
        """Latest entry of the error history (0x1003:1); 0 when none."""
        return self.read(od.ERROR_HISTORY)

    def _raise_fault(self, what: str):
        code = self.error_code()
        raise DriveFault(f"node {self.node_id}: {what}: drive is in fault, error code 0x{code:04X}; "
                         "call fault_reset() after removing the cause", code)

    def _wait(self, predicate, what: str, timeout: float | None, predicate_allows_fault: bool = False):
        """Poll the statusword until ``predicate(sw)``; raise on fault or timeout."""
        limit = self.timeout if timeout is None else positive("timeout", timeout, "s")
        t0 = self.clock.now()
        while True:
            sw = self.statusword()
            st = od.state_from_statusword(sw)
            if st in (Cia402State.FAULT, Cia402State.FAULT_REACTION_ACTIVE) and not predicate_allows_fault:
                self._raise_fault(f"while waiting for {what}")
            if predicate(sw):
                return sw
            if self.clock.now() - t0 >= limit:
                raise TransportTimeout(f"node {self.node_id}: {what} not reached within {limit} s "
                                       f"(state {st.value}, statusword 0x{sw:04X})")
            self.clock.sleep(self.poll)

    def _transition(self, command: Command, target: Cia402State, timeout):
        self._controlword(CONTROLWORD[command])
        self._wait(lambda sw: od.state_from_statusword(sw) == target, f"state '{target.value}'", timeout,
                   predicate_allows_fault=command == Command.FAULT_RESET)

    def enable(self, timeout: float | None = None) -> Cia402State:
        """Bring the drive to *operation enabled* (shutdown, switch on, enable operation).

        Raises :class:`DriveFault` if it is in fault (reset it first), TransportTimeout if a
        transition does not happen in time. Returns the state read back.
        """
        st = self.state()
        if st in (Cia402State.FAULT, Cia402State.FAULT_REACTION_ACTIVE):
            self._raise_fault("cannot enable")
        if st == Cia402State.OPERATION_ENABLED:
            return st
        if st == Cia402State.QUICK_STOP_ACTIVE:
            self._transition(Command.ENABLE_OPERATION, Cia402State.OPERATION_ENABLED, timeout)
            return self.state()
        if st in (Cia402State.SWITCH_ON_DISABLED, Cia402State.NOT_READY_TO_SWITCH_ON):
            self._transition(Command.SHUTDOWN, Cia402State.READY_TO_SWITCH_ON, timeout)
            st = Cia402State.READY_TO_SWITCH_ON
        if st == Cia402State.READY_TO_SWITCH_ON:
            self._transition(Command.SWITCH_ON, Cia402State.SWITCHED_ON, timeout)
        self._transition(Command.ENABLE_OPERATION, Cia402State.OPERATION_ENABLED, timeout)
        return self.state()

    def disable(self, timeout: float | None = None) -> Cia402State:
        """Disable voltage (motor unpowered): *switch on disabled*."""
        self._transition(Command.DISABLE_VOLTAGE, Cia402State.SWITCH_ON_DISABLED, timeout)
        return self.state()

    def quick_stop(self, timeout: float | None = None) -> Cia402State:
        """Quick stop from *operation enabled* (decelerates on 0x6085); returns the state read back."""
        self._controlword(CONTROLWORD[Command.QUICK_STOP])
        self._wait(lambda sw: od.state_from_statusword(sw) in (Cia402State.QUICK_STOP_ACTIVE,
                                                               Cia402State.SWITCH_ON_DISABLED),
                   "quick stop", timeout)
        return self.state()

    def fault_reset(self, timeout: float | None = None) -> Cia402State:
        """Rising edge on controlword bit 7; waits for *switch on disabled*."""
        st = self.state()
        if st not in (Cia402State.FAULT, Cia402State.FAULT_REACTION_ACTIVE):
            return st
        self._controlword(0x0000)
        self._transition(Command.FAULT_RESET, Cia402State.SWITCH_ON_DISABLED, timeout)
        self._controlword(0x0000)
        return self.state()

    def set_mode(self, mode, timeout: float | None = None) -> Mode:
        """Write modes of operation (0x6060) and wait until the display (0x6061) agrees."""
        try:
            m = Mode(int(mode))
        except ValueError:
            raise ParameterError(f"mode = {mode!r} is not an EPOS2 mode {[int(x) for x in Mode]}") from None
        self.write(od.MODES_OF_OPERATION, int(m))
        limit = self.timeout if timeout is None else positive("timeout", timeout, "s")
        t0 = self.clock.now()
        while self.read(od.MODES_DISPLAY) != int(m):
            if self.clock.now() - t0 >= limit:
                raise TransportTimeout(f"node {self.node_id}: mode {m.name} not displayed within {limit} s")
            self.clock.sleep(self.poll)
        return m

    def set_profile(self, velocity: float, acceleration: float, deceleration: float | None = None) -> None:
        """Profile velocity (rpm), acceleration and deceleration (rpm/s) for PPM / PVM."""
        deceleration = acceleration if deceleration is None else deceleration
        for key, name, v in ((od.PROFILE_VELOCITY, "profile velocity", velocity),
                             (od.PROFILE_ACCELERATION, "profile acceleration", acceleration),
                             (od.PROFILE_DECELERATION, "profile deceleration", deceleration)):
            self.write(key, int(round(positive(name, v, "rpm or rpm/s"))))

    def _require(self, mode: Mode, what: str):
        st = self.state()
        if st in (Cia402State.FAULT, Cia402State.FAULT_REACTION_ACTIVE):
            self._raise_fault(f"cannot {what}")
        if st != Cia402State.OPERATION_ENABLED:
            raise DriveStateError(f"node {self.node_id}: cannot {what} in state '{st.value}'; call enable() first")
        m = self.read(od.MODES_DISPLAY)
        if m != int(mode):
            raise DriveStateError(f"node {self.node_id}: cannot {what} in mode {m}; set_mode({mode.name}) first")

    def move_to(self, position: int, *, relative: bool = False, immediate: bool = True,
                wait: bool = False, timeout: float | None = None) -> DriveState:
        """Profile-position move to ``position`` qc (absolute, or relative to the last target).

        Writes 0x607A, raises controlword bit 4 (bit 5 change immediately, bit 6 relative),
        waits for the set-point acknowledge (statusword bit 12), then drops bit 4. With
        ``wait`` it also waits for *target reached* (bit 10). Returns the state read back.
        """
        self._require(Mode.PROFILE_POSITION, "move_to")
        self.write(od.TARGET_POSITION, int(position))
        base = 0x000F | (0x20 if immediate else 0) | (0x40 if relative else 0)
        self._controlword(base)           # bit 4 low first: the set-point is taken on its rising edge
        self._controlword(base | 0x10)
        self._wait(lambda sw: sw & 0x1000, "set-point acknowledge", timeout)
        self._controlword(base)
        if wait:
            self.wait_target_reached(timeout)
        return self.read_state()

    def wait_target_reached(self, timeout: float | None = None) -> DriveState:
        """Wait for statusword bit 10 (target reached)."""
        self._wait(lambda sw: sw & 0x400, "target reached", timeout)
        return self.read_state()

    def set_velocity(self, rpm: float) -> None:
        """Profile-velocity target (rpm, signed); the drive ramps with the profile acceleration."""
        self._require(Mode.PROFILE_VELOCITY, "set_velocity")
        self.write(od.TARGET_VELOCITY, int(round(float(rpm))))
        self._controlword(0x000F)

    def set_position_setpoint(self, position: int, check: bool = False) -> None:
        """maxon position mode (-1): write the set-point 0x2062 (qc); the drive follows at once.

        For streaming trajectories; ``check`` also verifies state and mode first (2 reads).
        """
        if check:
            self._require(Mode.POSITION, "set_position_setpoint")
        self.write(od.POSITION_MODE_SETTING, int(position))

    def halt(self) -> None:
        """Controlword bit 8: decelerate to rest and hold (PPM / PVM)."""
        self._controlword(0x010F)
