"""Ultratek CompactPulser (pulser-receiver): ASCII command and query codec and driver (host side).

Protocol (no Ultratek manual was found; the sources are two open user projects,
changbatterygroup/ultrasonicTesting and samsterd/ultrasonicTesting, ``ultratekPulser.py``,
as compared in ``/work/shared/reference/device-check.md`` section 2):

* 9600 baud 8N1, no flow control (pyserial's defaults, which those projects use);
* a command is one letter and a decimal number ended by CR (``V300\\r``); the ranges come
  from the open code unless marked assumed:

  - ``V`` pulse voltage, V, 40 .. 300 (``setVoltage``);
  - ``W`` pulse width, ns (half a period), 0 .. 2000 (assumed: 0.25 .. 50 MHz);
  - ``P`` repetition, PRF = 10 P Hz, 0 .. 500 ("max PRF is 5000 Hz"); ``P0`` stops;
  - ``D`` damping index 0 .. 15, ``M`` mode 0 .. 3, ``T`` trigger source 0 .. 3 (``T0``
    internal) (ranges assumed);
  - ``L`` low-pass filter index 0 .. 7 (:data:`LOWPASS`), ``H`` high-pass filter index
    0 .. 3 (:data:`HIGHPASS`) (``setPassband``);
  - ``G`` receiver gain setting, -120 .. 840 (``setGain``; the sources give no unit).

* a query is a letter and ``?`` (``G?\\r``); the device answers ``G=<n>\\r``, sometimes with
  0xFF padding before the CR, which :func:`parse_answer` strips. The sources query ``G``,
  ``V``, ``H`` and ``L`` (:data:`QUERYABLE`); nothing says the others answer;
* ``h<n>?`` / ``l<n>?`` ask for the cut-off of high-pass / low-pass filter ``n``: the answer
  is ``h<n>=<MHz>MHz\\r``; for low-pass 7 ("All", no low-pass) the source falls back to the
  text, so the answer is taken to be ``l7=All\\r`` (assumed).

The pulse width for a centre frequency f is ``floor(500 / f_MHz)`` ns, as the makers' users
compute it (3.5 MHz gives ``W142``).

The device side is :class:`acquisition.devices.ultratek_emulator.CompactPulserEmulator`.
:class:`CompactPulser` sets the pulser-receiver and reads settings back but yields no
records (its RF goes to a separate digitiser), so it is not an :class:`acquisition.device.Device`.
"""

from __future__ import annotations

import math
import re

from ultrasound.errors import ParameterError

from ..errors import ProtocolError, TransportError
from ..transport import Transport

__all__ = ["COMMANDS", "QUERYABLE", "LOWPASS", "HIGHPASS", "encode_command", "parse_command",
           "encode_query", "parse_query", "format_answer", "parse_answer", "encode_filter_query",
           "parse_filter_query", "format_filter_answer", "parse_filter_answer", "half_period_ns",
           "CompactPulser", "SERIAL_SETTINGS"]

#: letter: (meaning, unit, min, max); sources in the module notes (V, P, L, H, G from the
#: open code; W, D, M, T ranges are assumptions)
COMMANDS = {
    "V": ("pulse voltage", "V", 40, 300),
    "W": ("pulse width", "ns", 0, 2000),
    "P": ("pulse repetition setting (PRF = 10 P Hz, 0 = stop)", "", 0, 500),
    "D": ("damping index", "", 0, 15),
    "M": ("mode", "", 0, 3),
    "T": ("trigger source (0 = internal)", "", 0, 3),
    "L": ("low-pass filter index", "", 0, 7),
    "H": ("high-pass filter index", "", 0, 3),
    "G": ("receiver gain setting", "", -120, 840),
}
#: the settings the sources read back with ``X?``
QUERYABLE = "GVHL"
#: low-pass filter index -> cut-off in Hz (``None``: 7 = "All", no low-pass filter)
LOWPASS = {0: 5.9e6, 1: 6.7e6, 2: 7.5e6, 3: 8.8e6, 4: 18e6, 5: 28e6, 6: 48e6, 7: None}
#: high-pass filter index -> cut-off in Hz
HIGHPASS = {0: 0.6e6, 1: 0.8e6, 2: 1.8e6, 3: 4.8e6}
SERIAL_SETTINGS = {"baudrate": 9600, "bytesize": 8, "parity": "N", "stopbits": 1}
_LETTERS = "".join(COMMANDS).encode()
_RE = re.compile(rb"^([" + _LETTERS + rb"])(0|-?[1-9][0-9]{0,4})\r\Z")
_QUERY_RE = re.compile(rb"^([" + _LETTERS + rb"])\?\r\Z")
_ANSWER_RE = re.compile(rb"^\xff*([" + _LETTERS + rb"])=(0|-?[1-9][0-9]{0,4})\xff*\r\Z")
_FILTER_QUERY_RE = re.compile(rb"^([hl])([0-9])\?\r\Z")
_FILTER_ANSWER_RE = re.compile(rb"^\xff*([hl])([0-9])=([0-9]+(?:\.[0-9]+)?MHz|All)\xff*\r\Z")


def _check(letter: str, value) -> int:
    if letter not in COMMANDS:
        raise ParameterError(f"command {letter!r} is not one of {''.join(COMMANDS)}")
    meaning, unit, lo, hi = COMMANDS[letter]
    if isinstance(value, bool) or int(value) != value or not lo <= value <= hi:
        raise ParameterError(f"{meaning} {letter}{value!r} is outside [{lo}, {hi}]{' ' + unit if unit else ''}")
    return int(value)


def encode_command(letter: str, value: int) -> bytes:
    """One command frame: the letter, the decimal value and CR.

    Parameters
    ----------
    letter : str
        One of :data:`COMMANDS`.
    value : int
        The setting, inside the letter's range (e.g. volts for ``V``, ns for ``W``).

    Raises
    ------
    ParameterError
        Unknown letter, or a value outside its range (the message names both).

    Example
    -------
    >>> encode_command("W", 125), encode_command("G", -120)
    (b'W125\\r', b'G-120\\r')
    """
    return f"{letter}{_check(letter, value)}\r".encode("ascii")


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


def encode_query(letter: str) -> bytes:
    """The query frame of a setting, e.g. ``encode_query("G") == b"G?\\r"``.

    Raises
    ------
    ParameterError
        ``letter`` is not one of :data:`QUERYABLE`.
    """
    if letter not in QUERYABLE:
        raise ParameterError(f"query {letter!r}? is not one the device is known to answer ({QUERYABLE})")
    return f"{letter}?\r".encode("ascii")


def parse_query(frame: bytes) -> str:
    """The letter of a ``X?\\r`` query frame (any command letter; ProtocolError otherwise)."""
    m = _QUERY_RE.match(bytes(frame))
    if not m:
        raise ProtocolError(f"not a CompactPulser query frame: {bytes(frame)[:16]!r}")
    return m.group(1).decode()


def format_answer(letter: str, value: int, padding: int = 0) -> bytes:
    """The device's answer to ``X?``: ``X=<value>``, ``padding`` 0xFF bytes, CR.

    Example
    -------
    >>> format_answer("H", 2, padding=2)
    b'H=2\\xff\\xff\\r'
    """
    return f"{letter}={_check(letter, value)}".encode("ascii") + b"\xff" * int(padding) + b"\r"


def parse_answer(frame: bytes, letter: str | None = None) -> tuple[str, int]:
    """Parse an ``X=<n>\\r`` answer, 0xFF padding stripped.

    Parameters
    ----------
    frame : bytes
        The answer up to and including CR.
    letter : str, optional
        The letter that was queried; a different one is a ProtocolError.

    Returns
    -------
    (str, int)
        The letter and the value (range checked).

    Example
    -------
    >>> parse_answer(b"H=2\\xff\\xff\\r", "H")
    ('H', 2)
    """
    m = _ANSWER_RE.match(bytes(frame))
    if not m:
        raise ProtocolError(f"not a CompactPulser answer frame: {bytes(frame)[:16]!r}")
    got, value = m.group(1).decode(), int(m.group(2))
    if letter is not None and got != letter:
        raise ProtocolError(f"answer {bytes(frame)[:16]!r} is for {got}, the query was {letter}?")
    meaning, unit, lo, hi = COMMANDS[got]
    if not lo <= value <= hi:
        raise ProtocolError(f"answered {meaning} {got}={value} is outside [{lo}, {hi}]")
    return got, value


def _filter_table(kind: str) -> dict:
    if kind not in ("H", "L"):
        raise ParameterError(f"filter kind {kind!r} must be 'H' (high-pass) or 'L' (low-pass)")
    return HIGHPASS if kind == "H" else LOWPASS


def encode_filter_query(kind: str, index: int) -> bytes:
    """``h<n>?\\r`` / ``l<n>?\\r``: ask for the cut-off of filter ``index`` of ``kind`` "H" or "L"."""
    table = _filter_table(kind)
    if isinstance(index, bool) or int(index) != index or index not in table:
        raise ParameterError(f"{kind} filter index {index!r} is outside [0, {len(table) - 1}]")
    return f"{kind.lower()}{int(index)}?\r".encode("ascii")


def parse_filter_query(frame: bytes) -> tuple[str, int]:
    """Kind ("H" or "L") and index of an ``h<n>?\\r`` / ``l<n>?\\r`` frame (ProtocolError otherwise)."""
    m = _FILTER_QUERY_RE.match(bytes(frame))
    if not m:
        raise ProtocolError(f"not a CompactPulser filter query: {bytes(frame)[:16]!r}")
    kind, index = m.group(1).decode().upper(), int(m.group(2))
    if index not in _filter_table(kind):
        raise ProtocolError(f"filter query {bytes(frame)[:16]!r}: {kind} index {index} does not exist")
    return kind, index


def format_filter_answer(kind: str, index: int, padding: int = 0) -> bytes:
    """The device's answer to a filter query, from :data:`HIGHPASS` / :data:`LOWPASS`.

    Example
    -------
    >>> format_filter_answer("H", 0), format_filter_answer("L", 7)
    (b'h0=0.6MHz\\r', b'l7=All\\r')
    """
    encode_filter_query(kind, index)
    hz = _filter_table(kind)[index]
    text = "All" if hz is None else f"{hz / 1e6:g}MHz"
    return f"{kind.lower()}{index}={text}".encode("ascii") + b"\xff" * int(padding) + b"\r"


def parse_filter_answer(frame: bytes) -> tuple[str, int, float | None]:
    """Parse ``h<n>=<f>MHz\\r`` / ``l<n>=<f>MHz\\r`` / ``l7=All\\r``.

    Returns
    -------
    (str, int, float or None)
        Kind ("H" or "L"), index, cut-off in Hz (None for "All": no filter).
    """
    m = _FILTER_ANSWER_RE.match(bytes(frame))
    if not m:
        raise ProtocolError(f"not a CompactPulser filter answer: {bytes(frame)[:20]!r}")
    kind, index, text = m.group(1).decode().upper(), int(m.group(2)), m.group(3)
    if index not in _filter_table(kind):
        raise ProtocolError(f"filter answer {bytes(frame)[:20]!r}: {kind} index {index} does not exist")
    return kind, index, None if text == b"All" else float(text[:-3]) * 1e6


def half_period_ns(frequency: float) -> int:
    """Pulse width (half a period) in ns for a centre frequency in Hz: ``floor(500 / f_MHz)``.

    Floor, as changbatterygroup/ultrasonicTesting computes it (``math.floor(500 / freq)``);
    the result differs from rounding by at most 1 ns (3.5 MHz: 142 ns, not 143).

    Raises
    ------
    ParameterError
        ``frequency`` outside [0.25e6, 50e6] Hz (widths 2000 .. 10 ns).

    Example
    -------
    >>> half_period_ns(3.5e6), half_period_ns(4e6)
    (142, 125)
    """
    if not 0.25e6 <= frequency <= 50e6:
        raise ParameterError(f"frequency = {frequency} Hz is outside [0.25e6, 50e6] Hz")
    # round first so that an exact quotient (500 / 4 MHz) is not floored below itself
    return math.floor(round(5e8 / frequency, 9))


class CompactPulser:
    """Driver: sets the pulser-receiver and reads its settings back.

    Open the port with ``SerialTransport(port, **SERIAL_SETTINGS)``.

    Parameters
    ----------
    transport : Transport
        The serial link.
    timeout : float
        How long to wait for the answer to a query, s.

    Example
    -------
    >>> from acquisition.transport import virtual_pair
    >>> host, dev = virtual_pair()
    >>> p = CompactPulser(host); p.configure(voltage=200, frequency=5e6)
    >>> dev.read(64, timeout=0.1)
    b'V200\\rW100\\r'
    """

    def __init__(self, transport: Transport, *, timeout: float = 1.0):
        self.t = transport
        self.timeout = float(timeout)
        #: what this driver last sent, letter -> value
        self.settings: dict[str, int] = {}

    def send(self, letter: str, value: int) -> None:
        """Send one setting (:func:`encode_command` checks its range)."""
        self.t.write(encode_command(letter, value))
        self.settings[letter] = int(value)

    def _ask(self, frame: bytes) -> bytes:
        self.t.write(frame)
        return self.t.read_until(b"\r", self.timeout, max_bytes=64)

    def query(self, letter: str) -> int:
        """Read one setting back from the device (``X?`` -> ``X=<n>``).

        Parameters
        ----------
        letter : str
            One of :data:`QUERYABLE` ("G", "V", "H", "L").

        Returns
        -------
        int
            The value the device reports (V in volts, the others as indices / settings).

        Raises
        ------
        ParameterError
            ``letter`` is not queryable.
        ProtocolError
            The answer is malformed, for another letter, or out of range.
        TransportTimeout
            No answer within :attr:`timeout` s.
        """
        frame = encode_query(letter)
        return parse_answer(self._ask(frame), letter)[1]

    def filter_cutoff(self, kind: str, index: int) -> float | None:
        """Cut-off of high-pass (``kind="H"``) or low-pass (``"L"``) filter ``index`` as the
        device reports it, in Hz (None for low-pass 7, "All": no low-pass filter)."""
        frame = encode_filter_query(kind, index)
        got_kind, got_index, hz = parse_filter_answer(self._ask(frame))
        if (got_kind, got_index) != (kind, index):
            raise ProtocolError(f"filter answer is for {got_kind}{got_index}, the query was {kind}{index}")
        return hz

    def confirm(self) -> dict[str, int]:
        """Read back every queryable setting this driver sent; raise if the device differs.

        Returns
        -------
        dict
            letter -> value the device reports, for the sent settings in :data:`QUERYABLE`.

        Raises
        ------
        ProtocolError
            A setting the device reports differs from the one sent (the message names both).
        """
        out = {}
        for letter in QUERYABLE:
            if letter in self.settings:
                out[letter] = got = self.query(letter)
                if got != self.settings[letter]:
                    meaning = COMMANDS[letter][0]
                    raise ProtocolError(f"{meaning}: sent {letter}{self.settings[letter]}, "
                                        f"the device reports {letter}={got}")
        return out

    def configure(self, *, voltage: int | None = None, pulse_width_ns: int | None = None,
                  frequency: float | None = None, damping: int | None = None, mode: int | None = None,
                  trigger: int | None = None, lowpass: int | None = None, highpass: int | None = None,
                  gain: int | None = None, confirm: bool = False) -> None:
        """Send the given settings.

        Parameters
        ----------
        voltage : int, optional
            Pulse voltage, V (40 .. 300).
        pulse_width_ns : int, optional
            Pulse width, ns; or give ``frequency`` (Hz), which sets
            :func:`half_period_ns` ``(frequency)`` = floor(500 / f_MHz) ns.
        damping, mode, trigger : int, optional
            Indices (trigger 0 = internal).
        lowpass, highpass : int, optional
            Filter indices, 0 .. 7 (:data:`LOWPASS`) and 0 .. 3 (:data:`HIGHPASS`).
        gain : int, optional
            Receiver gain setting, -120 .. 840 (unit not stated by the sources).
        confirm : bool
            Read the queryable settings back (:meth:`confirm`) and raise on a difference.
        """
        if frequency is not None:
            if pulse_width_ns is not None:
                raise ParameterError("give pulse_width_ns or frequency, not both")
            pulse_width_ns = half_period_ns(frequency)
        for letter, v in (("V", voltage), ("W", pulse_width_ns), ("D", damping), ("M", mode),
                          ("T", trigger), ("L", lowpass), ("H", highpass), ("G", gain)):
            if v is not None:
                self.send(letter, v)
        if confirm:
            self.confirm()

    def start(self, repetition: int = 500) -> None:
        """Start pulsing: ``P<repetition>``, PRF = 10 x repetition Hz (1 .. 500: 10 Hz .. 5 kHz)."""
        if repetition <= 0:
            raise ParameterError(f"repetition = {repetition} must be in [1, 500] (use stop() to stop)")
        self.send("P", repetition)

    @property
    def prf(self) -> float:
        """Pulse repetition frequency last set, Hz (10 x the ``P`` setting; 0 when stopped or unset)."""
        return 10.0 * self.settings.get("P", 0)

    def stop(self) -> None:
        """Stop pulsing (``P0``)."""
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
