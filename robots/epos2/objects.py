"""EPOS2 object dictionary subset and the CiA 402 device state machine (pure logic).

Units are the controller's own: positions in quadrature counts (qc), velocities in rpm
of the motor shaft, accelerations in rpm/s. Drivers convert to SI at their edge.

Checked against outside material (device-check §4.2): every index, data type and access
of the subset agrees with the maxon EPOS 70/10 EDS (brtiberio/EPOS_Canopen
``maxon-70_10.eds``), and 0x1000 = 0x00020192 and 0x1018:1 = 0x000000FB agree with it and
with a real EPOS2. That EDS and its Firmware Specification (2010) are of the EPOS (v1);
the EPOS2 ones were not available. Where the v1 EDS default differs from the default kept
here, the v1 value is not taken over, because the EPOS2's is not known:

=======  ==============================  ==================  ====================
object   name                            default here        EPOS (v1) EDS
=======  ==============================  ==================  ====================
0x6060   modes of operation              0                   1
0x6061   modes of operation display      0                   1
0x6065   max following error             20000 qc            2000 qc
0x6067   position window                 20 qc               4294967295 (off)
0x6068   position window time            20 ms               0 ms
0x607F   max profile velocity            10000 rpm           25000 rpm
0x6085   quick stop deceleration         50000 rpm/s         10000 rpm/s
0x6098   homing method                   35                  7
0x6502   supported drive modes           0x00070065          0x003F0025
0x606D   velocity window                 20 rpm              (not in the v1 EDS)
=======  ==============================  ==================  ====================

0x6081 / 0x6083 / 0x6084 (1000 rpm, 10000 rpm/s, 10000 rpm/s) equal the v1 defaults.
"""

from __future__ import annotations

import enum
import struct
from dataclasses import dataclass

from ultrasound.errors import ParameterError

__all__ = ["ObjectDef", "OBJECTS", "obj", "encode_value", "decode_value", "Cia402State",
           "state_from_statusword", "STATUSWORD_PATTERNS", "Command", "command_from_controlword",
           "CONTROLWORD", "Mode", "SUPPORTED_MODES", "ABORT",
           "CONTROLWORD_IDX", "STATUSWORD_IDX", "MODES_OF_OPERATION", "MODES_DISPLAY",
           "POSITION_ACTUAL", "VELOCITY_ACTUAL", "TARGET_POSITION", "TARGET_VELOCITY",
           "PROFILE_VELOCITY", "PROFILE_ACCELERATION", "PROFILE_DECELERATION", "ERROR_REGISTER",
           "ERROR_HISTORY", "POSITION_DEMAND", "VELOCITY_DEMAND", "MAX_FOLLOWING_ERROR",
           "POSITION_WINDOW", "POSITION_WINDOW_TIME", "QUICK_STOP_DECELERATION", "HOME_OFFSET", "HOMING_METHOD",
           "MAX_PROFILE_VELOCITY", "POSITION_MODE_SETTING", "VELOCITY_MODE_SETTING",
           "VELOCITY_WINDOW"]

_FMT = {"i8": "<b", "u8": "<B", "i16": "<h", "u16": "<H", "i32": "<i", "u32": "<I"}


@dataclass(frozen=True)
class ObjectDef:
    """One object: ``index``, ``sub``, ``name``, ``dtype`` (i8..u32), ``access`` ("ro"/"rw"), ``default``."""

    index: int
    sub: int
    name: str
    dtype: str
    access: str
    default: int = 0

    @property
    def size(self) -> int:
        return struct.calcsize(_FMT[self.dtype])

    @property
    def limits(self) -> tuple[int, int]:
        bits = 8 * self.size
        if self.dtype[0] == "i":
            return -(1 << (bits - 1)), (1 << (bits - 1)) - 1
        return 0, (1 << bits) - 1


CONTROLWORD_IDX = (0x6040, 0)
STATUSWORD_IDX = (0x6041, 0)
MODES_OF_OPERATION = (0x6060, 0)
MODES_DISPLAY = (0x6061, 0)
POSITION_DEMAND = (0x6062, 0)
POSITION_ACTUAL = (0x6064, 0)
MAX_FOLLOWING_ERROR = (0x6065, 0)
POSITION_WINDOW = (0x6067, 0)
POSITION_WINDOW_TIME = (0x6068, 0)
VELOCITY_DEMAND = (0x606B, 0)
VELOCITY_ACTUAL = (0x606C, 0)
VELOCITY_WINDOW = (0x606D, 0)
TARGET_POSITION = (0x607A, 0)
HOME_OFFSET = (0x607C, 0)
MAX_PROFILE_VELOCITY = (0x607F, 0)
PROFILE_VELOCITY = (0x6081, 0)
PROFILE_ACCELERATION = (0x6083, 0)
PROFILE_DECELERATION = (0x6084, 0)
QUICK_STOP_DECELERATION = (0x6085, 0)
HOMING_METHOD = (0x6098, 0)
TARGET_VELOCITY = (0x60FF, 0)
ERROR_REGISTER = (0x1001, 0)
ERROR_HISTORY = (0x1003, 1)
POSITION_MODE_SETTING = (0x2062, 0)
VELOCITY_MODE_SETTING = (0x206B, 0)

_DEFS = [
    ObjectDef(0x1000, 0, "device type", "u32", "ro", 0x00020192),
    ObjectDef(0x1001, 0, "error register", "u8", "ro", 0),
    ObjectDef(0x1003, 0, "number of errors", "u8", "rw", 0),
    ObjectDef(0x1003, 1, "error history 1", "u32", "ro", 0),
    ObjectDef(0x1018, 1, "vendor id", "u32", "ro", 0x000000FB),
    ObjectDef(0x2062, 0, "position mode setting value", "i32", "rw", 0),
    ObjectDef(0x206B, 0, "velocity mode setting value", "i32", "rw", 0),
    ObjectDef(0x6040, 0, "controlword", "u16", "rw", 0),
    ObjectDef(0x6041, 0, "statusword", "u16", "ro", 0),
    ObjectDef(0x6060, 0, "modes of operation", "i8", "rw", 0),
    ObjectDef(0x6061, 0, "modes of operation display", "i8", "ro", 0),
    ObjectDef(0x6062, 0, "position demand value", "i32", "ro", 0),
    ObjectDef(0x6064, 0, "position actual value", "i32", "ro", 0),
    ObjectDef(0x6065, 0, "max following error", "u32", "rw", 20000),
    ObjectDef(0x6067, 0, "position window", "u32", "rw", 20),
    ObjectDef(0x6068, 0, "position window time", "u16", "rw", 20),
    ObjectDef(0x606B, 0, "velocity demand value", "i32", "ro", 0),
    ObjectDef(0x606C, 0, "velocity actual value", "i32", "ro", 0),
    ObjectDef(0x606D, 0, "velocity window", "u16", "rw", 20),
    ObjectDef(0x607A, 0, "target position", "i32", "rw", 0),
    ObjectDef(0x607C, 0, "home offset", "i32", "rw", 0),
    ObjectDef(0x607F, 0, "max profile velocity", "u32", "rw", 10000),
    ObjectDef(0x6081, 0, "profile velocity", "u32", "rw", 1000),
    ObjectDef(0x6083, 0, "profile acceleration", "u32", "rw", 10000),
    ObjectDef(0x6084, 0, "profile deceleration", "u32", "rw", 10000),
    ObjectDef(0x6085, 0, "quick stop deceleration", "u32", "rw", 50000),
    ObjectDef(0x6098, 0, "homing method", "i8", "rw", 35),
    ObjectDef(0x60FF, 0, "target velocity", "i32", "rw", 0),
    ObjectDef(0x6502, 0, "supported drive modes", "u32", "ro", 0x00000065 | (0b111 << 16)),
]
#: The dictionary subset, keyed by ``(index, sub)``.
OBJECTS: dict[tuple[int, int], ObjectDef] = {(d.index, d.sub): d for d in _DEFS}


def obj(index: int, sub: int = 0) -> ObjectDef:
    """The :class:`ObjectDef` at ``(index, sub)``; :class:`ParameterError` if not in the subset."""
    try:
        return OBJECTS[(int(index), int(sub))]
    except KeyError:
        raise ParameterError(f"object 0x{int(index):04X}:{int(sub)} is not in the EPOS2 dictionary "
                             f"subset ({len(OBJECTS)} objects)") from None


def encode_value(d: ObjectDef, value: int) -> bytes:
    """Little-endian bytes of ``value`` for object ``d``; range-checked."""
    v = int(value)
    lo, hi = d.limits
    if not lo <= v <= hi:
        raise ParameterError(f"0x{d.index:04X}:{d.sub} {d.name} = {value!r} is outside [{lo}, {hi}] ({d.dtype})")
    return struct.pack(_FMT[d.dtype], v)


def decode_value(d: ObjectDef, raw: bytes) -> int:
    """The integer value of object ``d`` from its first ``d.size`` raw bytes."""
    raw = bytes(raw)
    if len(raw) < d.size:
        raise ParameterError(f"0x{d.index:04X}:{d.sub} needs {d.size} bytes, got {len(raw)}")
    return struct.unpack(_FMT[d.dtype], raw[:d.size])[0]


#: CiA 301 SDO abort codes used by the emulator and reported by the drivers.
ABORT = {
    "no_object": 0x06020000,
    "no_subindex": 0x06090011,
    "read_only": 0x06010002,
    "range": 0x06090030,
    "state": 0x08000022,
    "general": 0x08000000,
    "sdo_timeout": 0x05040000,
}


class Cia402State(enum.Enum):
    """The CiA 402 power states."""

    NOT_READY_TO_SWITCH_ON = "not ready to switch on"
    SWITCH_ON_DISABLED = "switch on disabled"
    READY_TO_SWITCH_ON = "ready to switch on"
    SWITCHED_ON = "switched on"
    OPERATION_ENABLED = "operation enabled"
    QUICK_STOP_ACTIVE = "quick stop active"
    FAULT_REACTION_ACTIVE = "fault reaction active"
    FAULT = "fault"


#: (mask, value) of the statusword for each state (CiA 402).
STATUSWORD_PATTERNS = {
    Cia402State.NOT_READY_TO_SWITCH_ON: (0x4F, 0x00),
    Cia402State.SWITCH_ON_DISABLED: (0x4F, 0x40),
    Cia402State.READY_TO_SWITCH_ON: (0x6F, 0x21),
    Cia402State.SWITCHED_ON: (0x6F, 0x23),
    Cia402State.OPERATION_ENABLED: (0x6F, 0x27),
    Cia402State.QUICK_STOP_ACTIVE: (0x6F, 0x07),
    Cia402State.FAULT_REACTION_ACTIVE: (0x4F, 0x0F),
    Cia402State.FAULT: (0x4F, 0x08),
}


def state_from_statusword(sw: int) -> Cia402State:
    """Decode the power state from a statusword.

    Example
    -------
    >>> state_from_statusword(0x0437).value
    'operation enabled'
    """
    sw = int(sw)
    for state, (mask, value) in STATUSWORD_PATTERNS.items():
        if sw & mask == value:
            return state
    raise ParameterError(f"statusword 0x{sw:04X} matches no CiA 402 state")


class Command(enum.Enum):
    SHUTDOWN = "shutdown"
    SWITCH_ON = "switch on"
    ENABLE_OPERATION = "enable operation"
    DISABLE_VOLTAGE = "disable voltage"
    QUICK_STOP = "quick stop"
    FAULT_RESET = "fault reset"


#: Controlword values the drivers send (bits 0-3 and 7; operation bits added per mode).
CONTROLWORD = {
    Command.SHUTDOWN: 0x0006,
    Command.SWITCH_ON: 0x0007,
    Command.ENABLE_OPERATION: 0x000F,
    Command.DISABLE_VOLTAGE: 0x0000,
    Command.QUICK_STOP: 0x0002,
    Command.FAULT_RESET: 0x0080,
}


def command_from_controlword(cw: int) -> Command | None:
    """The device-control command encoded in the low bits of a controlword (CiA 402 table)."""
    cw = int(cw)
    if cw & 0x80:
        return Command.FAULT_RESET
    if cw & 0x02 == 0:
        return Command.DISABLE_VOLTAGE
    if cw & 0x06 == 0x02:
        return Command.QUICK_STOP
    if cw & 0x0F == 0x06 or cw & 0x0F == 0x0E:
        return Command.SHUTDOWN
    if cw & 0x0F == 0x07:
        return Command.SWITCH_ON
    if cw & 0x0F == 0x0F:
        return Command.ENABLE_OPERATION
    return None


class Mode(enum.IntEnum):
    """Modes of operation (0x6060): CiA 402 and maxon's negative modes."""

    PROFILE_POSITION = 1
    PROFILE_VELOCITY = 3
    HOMING = 6
    INTERPOLATED_POSITION = 7
    POSITION = -1
    VELOCITY = -2
    CURRENT = -3
    DIAGNOSTIC = -4
    MASTER_ENCODER = -5
    STEP_DIRECTION = -6


#: Modes the emulator implements.
SUPPORTED_MODES = (Mode.PROFILE_POSITION, Mode.PROFILE_VELOCITY, Mode.HOMING, Mode.POSITION, Mode.VELOCITY)
