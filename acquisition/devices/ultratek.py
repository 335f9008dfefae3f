"""Ultratek CompactPulser (pulser only): ASCII command codec and driver (host side).

Protocol (``acquisition-anchors.md`` section 1.2, [secondary]: from the open
changbatterygroup/ultrasonicTesting code): 9600 baud 8N1, no flow control; a command
is one letter and a decimal number ended by CR: ``V`` voltage (V), ``W`` pulse width
(ns), ``P`` repetition setting (``P0`` stops pulsing), ``D`` damping index, ``M`` mode,
``T`` trigger source (``T0`` internal), ``L`` low-pass filter index. The device sends
no acknowledgement, so the driver cannot confirm a setting; the emulator records what
it received. The allowed ranges below are conservative assumptions, not from a manual.

The device side is :class:`acquisition.devices.ultratek_emulator.CompactPulserEmulator`.
:class:`CompactPulser` sets a pulser and yields no records, so it is not an
:class:`acquisition.device.Device` (nothing to :func:`~acquisition.pump`).
"""

from __future__ import annotations

import re

from ultrasound.errors import ParameterError

from ..errors import ProtocolError, TransportError
from ..transport import Transport

__all__ = ["COMMANDS", "encode_command", "parse_command", "CompactPulser",
           "SERIAL_SETTINGS"]

#: letter: (meaning, unit, min, max)  -- ranges are assumptions (see module notes)
COMMANDS = {
    "V": ("pulse voltage", "V", 0, 300),
    "W": ("pulse width", "ns", 0, 2000),
    "P": ("pulse repetition setting (0 = stop)", "", 0, 10000),
    "D": ("damping index", "", 0, 15),
    "M": ("mode", "", 0, 3),
    "T": ("trigger source (0 = internal)", "", 0, 3),
    "L": ("low-pass filter index", "", 0, 15),
}
SERIAL_SETTINGS = {"baudrate": 9600, "bytesize": 8, "parity": "N", "stopbits": 1}
_RE = re.compile(rb"^([VWPDMTL])(0|[1-9][0-9]{0,4})\r\Z")


def encode_command(letter: str, value: int) -> bytes:
    """One command frame, e.g. ``encode_command("V", 300) == b"V300\\r"``.

    Example
    -------
    >>> encode_command("W", 125)
    b'W125\\r'
    """
    if letter not in COMMANDS:
        raise ParameterError(f"command {letter!r} is not one of {''.join(COMMANDS)}")
    meaning, unit, lo, hi = COMMANDS[letter]
    if int(value) != value or not lo <= value <= hi:
        raise ParameterError(f"{meaning} {letter}{value!r} is outside [{lo}, {hi}]{' ' + unit if unit else ''}")
    return f"{letter}{int(value)}\r".encode("ascii")


def parse_command(frame: bytes) -> tuple[str, int]:
    """Parse one CR-terminated command frame strictly (canonical digits, range checked)."""
    m = _RE.match(bytes(frame))
    if not m:
        raise ProtocolError(f"not a CompactPulser command frame: {bytes(frame)[:16]!r}")
    letter, value = m.group(1).decode(), int(m.group(2))
    meaning, unit, lo, hi = COMMANDS[letter]
    if not lo <= value <= hi:
        raise ProtocolError(f"{meaning} {letter}{value} is outside [{lo}, {hi}]")
    return letter, value


class CompactPulser:
    """Driver: sets the pulser through :func:`encode_command` frames.

    Open the port with ``SerialTransport(port, **SERIAL_SETTINGS)``.

    Example
    -------
    >>> from acquisition.transport import virtual_pair
    >>> host, dev = virtual_pair()
    >>> p = CompactPulser(host); p.configure(voltage=200, frequency=5e6)
    >>> dev.read(64, timeout=0.1)
    b'V200\\rW100\\r'
    """

    def __init__(self, transport: Transport):
        self.t = transport
        self.settings: dict[str, int] = {}

    def send(self, letter: str, value: int) -> None:
        self.t.write(encode_command(letter, value))
        self.settings[letter] = int(value)

    def configure(self, *, voltage: int | None = None, pulse_width_ns: int | None = None,
                  frequency: float | None = None, damping: int | None = None, mode: int | None = None,
                  trigger: int | None = None, lowpass: int | None = None) -> None:
        """Send the given settings; ``frequency`` (Hz) sets a half-period pulse width."""
        if frequency is not None:
            if pulse_width_ns is not None:
                raise ParameterError("give pulse_width_ns or frequency, not both")
            if not 0.25e6 <= frequency <= 50e6:
                raise ParameterError(f"frequency = {frequency} Hz is outside [0.25e6, 50e6] Hz")
            pulse_width_ns = int(round(500.0 / (frequency / 1e6)))
        for letter, v in (("V", voltage), ("W", pulse_width_ns), ("D", damping), ("M", mode),
                          ("T", trigger), ("L", lowpass)):
            if v is not None:
                self.send(letter, v)

    def start(self, repetition: int = 500) -> None:
        """Start pulsing (``P<repetition>``, 500 as in the open code)."""
        if repetition <= 0:
            raise ParameterError(f"repetition = {repetition} must be > 0 (use stop() to stop)")
        self.send("P", repetition)

    def stop(self) -> None:
        self.send("P", 0)

    def close(self) -> None:
        try:
            self.stop()
        except TransportError:
            pass
        self.t.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
