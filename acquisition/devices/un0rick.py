"""un0rick open-hardware pulser-receiver: SPI register protocol and driver (host side).

Protocol (``acquisition-anchors.md`` section 1.1; checked against the maker's FPGA
sources kelu124/un0rick ``usb/verilog`` and library kelu124/python-usb-un0rick ``un0usb``,
``device-check.md`` section 1): an FTDI FT2232H, SPI master on channel B (mode 0, MSB
first, SCK <= 8 MHz). Two GPIO lines: ADBUS7 (channel A, active low) holds the FPGA in
configuration reset (:meth:`Un0rick.reload`); BDBUS7 (channel B, active high) resets the
FPGA logic (:meth:`Un0rick.reset`). A transaction is a 3-byte control word, then
big-endian 16-bit words:

* bit 23: 1 = write, 0 = read; bit 22: 1 = incrementing burst, 0 = fixed address;
* bits 21..8: number of words minus 1 (1..16384 words); bits 7..0: register address.

Acquisition: write TGC gains (DACGAIN, 32 segments of 512 samples) and NBLINES
(lines - 1), write ACQSTART (any write starts it), poll ACQDONE, write RAMRADDRRST, read
each line as one fixed-address burst of 16384 RAMDATA words. A RAM word is
``{0, PMOD inputs[2:0], line % 4 [1:0], adc[9:0]}`` (acq.v); the sample is the low
10 bits, offset binary, volts = (code - 512) / 512; the ADC runs at :data:`FS` =
63.75 MHz and the pulse timing registers count periods of :data:`TIMING_CLOCK_HZ` =
127.5 MHz (sys_pll.v).

The driver talks to any object with pyftdi's ``SpiPort.exchange(out, readlen)``
signature (so ``pyftdi.spi.SpiController().get_port(cs=0, freq=8e6, mode=0)`` works as
is); :class:`acquisition.devices.un0rick_emulator.Un0rickEmulator` is such an object.
:class:`Un0rick` is an :class:`acquisition.device.Device`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from ultrasound.errors import ParameterError, ShapeError

from ..errors import ProtocolError, TransportTimeout
from ..records import Record, now_ns
from ..transport import wire_bytes

__all__ = ["REGISTERS", "BY_ADDRESS", "ADDR", "Register", "RAM_WORDS_PER_LINE", "RAM_WORDS", "MAX_LINES", "FS",
           "TGC_STEP_S", "N_TGC", "TIMING_CLOCK_HZ", "encode_control", "encode_transaction",
           "decode_transaction", "Transaction", "Un0rick", "codes_to_volts", "volts_to_codes",
           "decode_ram_words", "encode_ram_words", "ram_test_pattern", "default_tgc",
           "un0rick_stream_description", "SETTINGS_REGISTERS", "open_un0rick", "MAX_SCK_HZ"]

FS = 63.75e6                 #: ADC sampling rate, Hz (sys_pll.v: "64 MHz - 63.75 MHz actually")
RAM_WORDS_PER_LINE = 16384   #: samples per line (257 us at 63.75 Msps)
MAX_LINES = 32
RAM_WORDS = MAX_LINES * RAM_WORDS_PER_LINE   #: words of the external RAM (19-bit address)
N_TGC = 32
#: one DACGAIN value per segment of 16384 / 32 = 512 samples (8.03 us at 63.75 Msps)
TGC_STEP_S = RAM_WORDS_PER_LINE / N_TGC / FS
#: pulse-timing register clock, Hz (sys_pll.v: "128 MHz - 127.5 MHz actually")
TIMING_CLOCK_HZ = 127.5e6
#: reload: ADBUS7 held low (s), then the FPGA's configuration time (s) (un0usb fpga_ctrl.py)
RELOAD_HOLD_S, RELOAD_BOOT_S = 0.01, 0.5
#: logic reset: BDBUS7 held high (s)
RESET_HOLD_S = 0.01
#: fastest SPI clock the FPGA takes (spi2csr.v: SCK at least 8 times below the 64 MHz system clock)
MAX_SCK_HZ = 8e6


class Register(NamedTuple):
    """One entry of the register file (kelu124/un0rick usb/verilog/util/csr_map/csr_map.yaml).

    ``access``: ``"rw"``, ``"r"`` (csr_map ``ro``), ``"w"`` (``wo``: a pulse on any write,
    reads return 0) or ``"fifo"`` (RAMDATA: fixed-address reads, the RAM address
    increments after every word). ``reset``: the firmware's value after a reset, per word.
    """

    address: int
    length: int
    bits: int
    access: str
    reset: int


REGISTERS = {
    "INITDEL": Register(0x00, 1, 8, "rw", 0x07),      # delay before the pulse, timing-clock periods
    "PONW": Register(0x01, 1, 8, "rw", 0x10),         # pulse-on width
    "POFFW": Register(0x02, 1, 8, "rw", 0x80),        # damping width (top.v PULSER_LEN_W = 8)
    "INTERW": Register(0x03, 1, 8, "rw", 0x07),       # gap between pulse and damping
    "DRMODE": Register(0x04, 1, 1, "rw", 0),          # double rate: INITDEL + 1 on even lines
    "DACOUT": Register(0x07, 1, 10, "rw", 0x100),     # idle TGC level
    "DACGAIN": Register(0x20, N_TGC, 10, "rw", 0x200),
    "ACQSTART": Register(0x50, 1, 1, "w", 0),
    "ACQDONE": Register(0x51, 1, 1, "r", 0),
    "NBLINES": Register(0x52, 1, 8, "rw", 0),         # lines - 1; acq.v uses bits 4:0 only
    "ACQBUSY": Register(0x53, 1, 1, "r", 0),
    "LED1": Register(0x63, 1, 1, "rw", 0), "LED2": Register(0x64, 1, 1, "rw", 0),
    "LED3": Register(0x65, 1, 1, "rw", 0),
    "TOPTURN1": Register(0x66, 1, 1, "r", 0), "TOPTURN2": Register(0x67, 1, 1, "r", 0),
    "TOPTURN3": Register(0x68, 1, 1, "r", 0),
    "JUMPER1": Register(0x69, 1, 1, "r", 0), "JUMPER2": Register(0x6A, 1, 1, "r", 0),
    "JUMPER3": Register(0x6B, 1, 1, "r", 0),
    "OUT1ICE": Register(0x6C, 1, 1, "rw", 1), "OUT2ICE": Register(0x6D, 1, 1, "rw", 0),
    "OUT3ICE": Register(0x6E, 1, 1, "rw", 1),
    "HVMUXEN": Register(0x6F, 1, 1, "rw", 0),
    "HVMUXSW": Register(0x70, 1, 16, "rw", 0),
    "RAMDATA": Register(0xA0, 1, 16, "fifo", 0),
    "RAMRADDRRST": Register(0xA1, 1, 1, "w", 0),
    "RAMFINC": Register(0xA4, 1, 1, "w", 0),          # fill the RAM with an incrementing pattern
    "RAMFDEC": Register(0xA5, 1, 1, "w", 0),          # ... with a decrementing pattern
    "RAMFDONE": Register(0xA6, 1, 1, "r", 0),
    "AUTHOR": Register(0xF0, 1, 8, "r", 0x01),
    "VERSION": Register(0xF1, 1, 8, "r", 0x01),
}
#: address -> (register name, bits, access), one entry per register word
BY_ADDRESS = {}
for _name, _r in REGISTERS.items():
    for _k in range(_r.length):
        BY_ADDRESS[_r.address + _k] = (_name, _r.bits, _r.access)
ADDR = {name: spec.address for name, spec in REGISTERS.items()}


def encode_control(write: bool, burst: bool, n_words: int, address: int) -> bytes:
    """The 3-byte control word (write bit, burst bit, 14-bit length - 1, 8-bit address).

    Example
    -------
    >>> encode_control(True, True, 32, 0x20).hex()
    'c01f20'
    """
    if not 1 <= n_words <= 16384 or not 0 <= address <= 0xFF:
        raise ParameterError(f"n_words = {n_words} must be in [1, 16384] and address = {address} in [0, 255]")
    word = (int(write) << 23) | (int(burst) << 22) | ((n_words - 1) << 8) | address
    return word.to_bytes(3, "big")


@dataclass(frozen=True)
class Transaction:
    """A decoded SPI transaction."""

    write: bool
    burst: bool
    address: int
    n_words: int
    words: tuple[int, ...] = ()


def encode_transaction(tr: Transaction) -> tuple[bytes, int]:
    """(bytes to send, number of bytes to read back) of a transaction."""
    ctrl = encode_control(tr.write, tr.burst, tr.n_words, tr.address)
    if tr.write:
        return ctrl + b"".join(int(w).to_bytes(2, "big") for w in tr.words), 0
    return ctrl, 2 * tr.n_words


def decode_transaction(out: bytes, readlen: int = 0) -> Transaction:
    """Decode and check what the SPI master clocked out (the emulator side's parser).

    Raises :class:`ProtocolError` on a short control word, a data length that does not
    match the control word, an unknown register, a write to a read-only register, a
    value wider than the register, or a burst running over registers of another kind.
    Reading a write-only (pulse) register is allowed: the firmware answers 0 (csr.v).
    ``out`` that is not bytes, or a ``readlen`` that is not an integer >= 0, is a
    :class:`ProtocolError` too.
    """
    out = wire_bytes(out, "SPI transaction")
    if isinstance(readlen, bool) or not isinstance(readlen, int) or readlen < 0:
        raise ProtocolError(f"SPI read length {readlen!r} must be an integer >= 0 (bytes)")
    if len(out) < 3:
        raise ProtocolError(f"SPI transaction of {len(out)} bytes has no 3-byte control word")
    ctrl = int.from_bytes(out[:3], "big")
    write, burst = bool(ctrl >> 23 & 1), bool(ctrl >> 22 & 1)
    n = ((ctrl >> 8) & 0x3FFF) + 1
    addr = ctrl & 0xFF
    if write:
        if readlen != 0 or len(out) != 3 + 2 * n:
            raise ProtocolError(f"write of {n} words to 0x{addr:02x} carries {len(out) - 3} data bytes "
                                f"(expected {2 * n}) and readlen {readlen} (expected 0)")
        words = tuple(int.from_bytes(out[3 + 2 * i:5 + 2 * i], "big") for i in range(n))
    else:
        if len(out) != 3 or readlen != 2 * n:
            raise ProtocolError(f"read of {n} words from 0x{addr:02x} sends {len(out) - 3} extra bytes "
                                f"and reads {readlen} bytes (expected 0 and {2 * n})")
        words = ()
    addrs = [addr + i for i in range(n)] if burst else [addr]
    if burst and addrs[-1] > 0xFF:
        raise ProtocolError(f"burst of {n} words from 0x{addr:02x} runs past address 0xff")
    kinds = set()
    for a in addrs:
        spec = BY_ADDRESS.get(a)
        if spec is None:
            raise ProtocolError(f"register 0x{a:02x} does not exist")
        kinds.add(spec[2])
    spec = BY_ADDRESS[addr]
    if spec[2] == "fifo":
        if write or burst:
            raise ProtocolError(f"{spec[0]} is a fixed-address read-only FIFO")
    elif not burst and n > 1:
        raise ProtocolError(f"fixed-address transfer of {n} words is only allowed for RAMDATA")
    if len(kinds) > 1:
        raise ProtocolError(f"burst from 0x{addr:02x} mixes register kinds {sorted(kinds)}")
    if write:
        for a, w in zip(addrs if burst else [addr] * n, words):
            name, bits, acc = BY_ADDRESS[a]
            if acc == "r":
                raise ProtocolError(f"register {name} (0x{a:02x}) is read-only")
            if w >> bits:
                raise ProtocolError(f"value {w} does not fit {name} (0x{a:02x}, {bits} bit)")
    return Transaction(write, burst, addr, n, words)



def codes_to_volts(codes) -> np.ndarray:
    """ADC codes to volts at the ADC input.

    Parameters
    ----------
    codes : array_like of int
        10-bit offset-binary codes (0..1023, 512 = 0 V); only the low 10 bits are used,
        as the maker's library does (un0usb fpga_ctrl.py ``(2/1024) * ((w & 1023) - 512)``).

    Returns
    -------
    volts : ndarray of float64
        ``(code - 512) / 512``, V (-1 V .. +0.998 V).

    Example
    -------
    >>> codes_to_volts([0, 512, 1023]).tolist()
    [-1.0, 0.0, 0.998046875]
    """
    return ((np.asarray(codes).astype(np.int64) & 0x3FF) - 512.0) / 512.0


def volts_to_codes(volts) -> np.ndarray:
    """Volts at the ADC input to 10-bit codes, the inverse of :func:`codes_to_volts`.

    Parameters
    ----------
    volts : array_like of float
        Input voltage, V; the ADC saturates outside -1 V .. +0.998 V (codes clipped to
        0..1023, as a real converter does).

    Returns
    -------
    codes : ndarray of uint16
        ``clip(round(512 + 512 v), 0, 1023)``.

    Example
    -------
    >>> volts_to_codes([-1.0, 0.0, 0.5, 2.0]).tolist()
    [0, 512, 768, 1023]
    """
    v = np.asarray(volts, dtype=np.float64)
    if not np.all(np.isfinite(v)):
        raise ParameterError("volts must be finite (got NaN or inf)")
    return np.clip(np.rint(512.0 + 512.0 * v), 0, 1023).astype(np.uint16)


def encode_ram_words(codes, line: int, pmod: int = 0) -> np.ndarray:
    """RAM words as the FPGA stores them: ``{0, pmod[2:0], line % 4 [1:0], adc[9:0]}`` (acq.v).

    Parameters
    ----------
    codes : array_like of int
        ADC codes 0..1023 of one line.
    line : int
        Line index in the acquisition (0..31).
    pmod : int or array_like of int
        PMOD input bits 0..7 sampled with each word.

    Returns
    -------
    words : ndarray of uint16
    """
    c = np.asarray(codes).astype(np.int64)
    if c.size and (c.min() < 0 or c.max() > 1023):
        raise ParameterError(f"ADC codes span [{c.min()}, {c.max()}], outside [0, 1023]")
    if not 0 <= int(line) < MAX_LINES:
        raise ParameterError(f"line = {line} is outside [0, {MAX_LINES - 1}]")
    pm = np.asarray(pmod).astype(np.int64)
    if pm.size and (pm.min() < 0 or pm.max() > 7):
        raise ParameterError(f"pmod = {pm.min()}..{pm.max()} is outside [0, 7]")
    return ((pm << 12) | ((int(line) % 4) << 10) | c).astype(np.uint16)


def decode_ram_words(words, line: int, *, strict: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Split RAM words into ADC codes and PMOD input bits, checking the layout.

    Parameters
    ----------
    words : array_like of uint16
        RAMDATA words of one line.
    line : int
        Line index in the acquisition; bits 11:10 of every word must equal ``line % 4``.
    strict : bool
        Check bit 15 (always 0) and the line bits (a free integrity check of the read
        pointer: a word of another line, or a shifted read, shows up here).

    Returns
    -------
    codes : ndarray of uint16
        The 10-bit ADC codes (bits 9:0).
    pmod : ndarray of uint8
        The PMOD inputs (bits 14:12) at each sample.

    Example
    -------
    >>> codes, pmod = decode_ram_words([0x0600, 0x35ff], 1)
    >>> codes.tolist(), pmod.tolist()
    ([512, 511], [0, 3])
    """
    w = np.asarray(words).astype(np.uint16)
    if strict:
        high = np.count_nonzero(w >> 15)
        wrong = np.count_nonzero(((w >> 10) & 0x3) != int(line) % 4)
        if high or wrong:
            raise ProtocolError(f"line {line}: {high} RAM words have bit 15 set and {wrong} carry a line "
                                f"number other than {int(line) % 4} (line % 4) in bits 11:10")
    return (w & 0x3FF).astype(np.uint16), ((w >> 12) & 0x7).astype(np.uint8)


def ram_test_pattern(kind: str) -> np.ndarray:
    """What the RAM holds after the firmware's fill (ram_filler.v, checked by test_ram.py).

    Parameters
    ----------
    kind : {"inc", "dec"}
        RAMFINC fills word ``k`` with ``k mod 65536``; RAMFDEC with ``65535 - (k mod 65536)``.

    Returns
    -------
    words : (32, 16384) ndarray of uint16
        The words of the 32 lines, in read order.
    """
    k = np.arange(RAM_WORDS, dtype=np.int64) & 0xFFFF
    if kind == "inc":
        w = k
    elif kind == "dec":
        w = 0xFFFF - k
    else:
        raise ParameterError(f"kind = {kind!r} must be 'inc' or 'dec'")
    return w.astype(np.uint16).reshape(MAX_LINES, RAM_WORDS_PER_LINE)


def default_tgc() -> np.ndarray:
    """The maker's default TGC curve (un0usb fpga_ctrl.py): ``int(100 + 900 x^3 / 32^3)``, x = 0..31.

    A cubic rise from DAC code 100 to 918 over the 32 segments of a line; both real
    captures in ``shared/reference/data/un0rick`` were taken with it.

    Returns
    -------
    gains : (32,) ndarray of int64
        DACGAIN codes (0..1023).
    """
    x = np.arange(N_TGC)
    return (100 + (1000 - 100) * x * x * x // (32 * 32 * 32)).astype(np.int64)


class Un0rick:
    """Driver for the un0rick pulser-receiver.

    Parameters
    ----------
    spi : object
        Has ``exchange(out, readlen) -> bytes`` (pyftdi SpiPort, or
        :class:`~acquisition.devices.un0rick_emulator.Un0rickEmulator`).
    config_gpio : object, optional
        Has ``write(value)``: the channel-A GPIO port whose bit 7 is ADBUS7, the active-low
        FPGA configuration reset (:meth:`reload`).
    logic_gpio : object, optional
        Has ``write(value)``: the channel-B GPIO port whose bit 7 is BDBUS7, the active-high
        FPGA logic reset (:meth:`reset`); with pyftdi, ``SpiController.get_gpio()``.
    strict : bool
        Check every RAM word's layout (:func:`decode_ram_words`: bit 15 zero, bits 11:10
        equal to the line number modulo 4).
    stream : str
        Stream name of the records :meth:`read` returns.
    n_lines : int
        Lines per record of :meth:`read` (1..32).
    probe, c, f0 : optional
        The transducer (probe name or path), the speed of sound (m/s) and the transmit
        centre frequency (Hz), stated in :meth:`describe`'s RF stream attributes; the
        board itself knows none of them (None: not stated).
    sleep, clock : callable, optional
        ``sleep(seconds)`` and a monotonic ``clock() -> seconds`` for the reset holds and
        the polling timeouts (default :func:`time.sleep`, :func:`time.monotonic`; tests
        pass a simulated clock).

    Example
    -------
    >>> from acquisition.devices.un0rick_emulator import Un0rickEmulator
    >>> emu = Un0rickEmulator(lambda i: np.zeros(RAM_WORDS_PER_LINE))
    >>> dev = Un0rick(emu)
    >>> dev.set_tgc(np.full(32, 512)); lines = dev.acquire(2)
    >>> lines.shape, int(lines[0, 0])
    ((2, 16384), 512)
    >>> r = dev.read(); r.stream, r.payload.shape == dev.describe()["shape"]
    ('un0rick', True)
    """

    def __init__(self, spi, *, config_gpio=None, logic_gpio=None, strict: bool = True, stream: str = "un0rick",
                 n_lines: int = 1, probe: str | None = None, c: float | None = None, f0: float | None = None,
                 sleep=time.sleep, clock=time.monotonic):
        self.spi = spi
        self.config_gpio = config_gpio
        self.logic_gpio = logic_gpio
        self.strict = strict
        self.stream = stream
        self.n_lines = self._check_lines(n_lines)
        self.probe, self.c, self.f0 = probe, c, f0
        self._sleep, self._clock = sleep, clock
        self._seq = 0
        #: PMOD input bits (14:12 of each RAM word) of the last :meth:`acquire`, (n_lines, 16384) uint8
        self.pmod = None

    @staticmethod
    def _check_lines(n_lines) -> int:
        if isinstance(n_lines, bool) or int(n_lines) != n_lines or not 1 <= int(n_lines) <= MAX_LINES:
            raise ParameterError(f"n_lines = {n_lines} is outside [1, {MAX_LINES}]")
        return int(n_lines)

    # -- registers
    def read_register(self, name_or_addr, n: int = 1) -> list[int]:
        """Read ``n`` consecutive registers (a write-only register reads 0), or ``n`` words
        of the RAMDATA FIFO (a fixed-address burst)."""
        addr = ADDR[name_or_addr] if isinstance(name_or_addr, str) else int(name_or_addr)
        fifo = BY_ADDRESS.get(addr, ("", 0, ""))[2] == "fifo"
        ctrl = encode_control(False, n > 1 and not fifo, n, addr)
        raw = self.spi.exchange(ctrl, 2 * n)
        if len(raw) != 2 * n:
            raise ProtocolError(f"read of {n} words at 0x{addr:02x} returned {len(raw)} bytes")
        return [int.from_bytes(raw[2 * i:2 * i + 2], "big") for i in range(n)]

    def write_register(self, name_or_addr, values) -> None:
        """Write one value or an incrementing burst of values."""
        addr = ADDR[name_or_addr] if isinstance(name_or_addr, str) else int(name_or_addr)
        vals = [int(v) for v in np.atleast_1d(values)]
        for i, v in enumerate(vals):
            spec = BY_ADDRESS.get(addr + i)
            if spec is None or spec[2] in ("r", "fifo"):
                raise ParameterError(f"register 0x{addr + i:02x} is not writable")
            if not 0 <= v < 1 << spec[1]:
                raise ParameterError(f"{spec[0]} = {v} is outside [0, {(1 << spec[1]) - 1}]")
        self.spi.exchange(encode_control(True, len(vals) > 1, len(vals), addr)
                          + b"".join(v.to_bytes(2, "big") for v in vals), 0)

    # -- settings
    def identity(self) -> dict:
        """``{"author": AUTHOR, "version": VERSION}`` (8-bit registers; a real board reads 1 and 1)."""
        return {"author": self.read_register("AUTHOR")[0], "version": self.read_register("VERSION")[0]}

    def set_timings(self, *, initdel: int = 0, ponw: int = 16, interw: int = 0, poffw: int = 100) -> None:
        """Pulse timings in periods of ``TIMING_CLOCK_HZ`` (7.84 ns), each 0..255.

        ``initdel``: delay before the pulse; ``ponw``: pulse-on width (~16 suits 4 MHz);
        ``interw``: gap between pulse and damping; ``poffw``: damping width.
        """
        self.write_register("INITDEL", initdel)
        self.write_register("PONW", ponw)
        self.write_register("INTERW", interw)
        self.write_register("POFFW", poffw)

    def set_tgc(self, gains) -> None:
        """32 DACGAIN values (0..1023), one per segment of 512 samples (8.03 us);
        :func:`default_tgc` is the maker's curve."""
        g = np.asarray(gains)
        if g.shape != (N_TGC,):
            raise ShapeError(f"gains must have shape ({N_TGC},), got {g.shape}")
        self.write_register("DACGAIN", g)

    def set_double_rate(self, on: bool) -> None:
        self.write_register("DRMODE", int(bool(on)))

    def _gpio(self, name: str):
        port = getattr(self, name)
        if port is None:
            raise ParameterError(f"{name} = None: give the GPIO port as {name}= to the driver")
        return port

    def reset(self) -> None:
        """Reset the FPGA logic: BDBUS7 high for 10 ms, then low (un0usb ``reset()``).

        The registers return to their reset values; the FPGA stays configured.
        """
        port = self._gpio("logic_gpio")
        port.write(0x80)
        self._sleep(RESET_HOLD_S)
        port.write(0x00)

    def reload(self) -> None:
        """Reload the FPGA configuration: ADBUS7 low for 10 ms, high, then wait 0.5 s for the
        FPGA to boot from its flash (un0usb ``reload()``)."""
        port = self._gpio("config_gpio")
        port.write(0x00)
        self._sleep(RELOAD_HOLD_S)
        port.write(0x80)
        self._sleep(RELOAD_BOOT_S)

    def _poll(self, name: str, timeout: float, what: str) -> None:
        deadline = self._clock() + timeout
        while not self.read_register(name)[0]:
            if self._clock() > deadline:
                raise TransportTimeout(f"un0rick {what} not done after {timeout} s")
            self._sleep(0.0005)

    def _read_words(self, n_lines: int) -> np.ndarray:
        self.write_register("RAMRADDRRST", 1)
        out = np.empty((n_lines, RAM_WORDS_PER_LINE), np.uint16)
        for k in range(n_lines):
            raw = self.spi.exchange(encode_control(False, False, RAM_WORDS_PER_LINE, ADDR["RAMDATA"]),
                                    2 * RAM_WORDS_PER_LINE)
            if len(raw) != 2 * RAM_WORDS_PER_LINE:
                raise ProtocolError(f"line {k}: RAMDATA returned {len(raw)} bytes, expected "
                                    f"{2 * RAM_WORDS_PER_LINE}")
            out[k] = np.frombuffer(raw, ">u2")
        return out

    def ram_self_test(self, *, timeout: float = 1.0) -> dict:
        """The board's RAM self-test (the maker's test_ram.py): fill the RAM with the
        incrementing pattern (RAMFINC), read all 32 lines back, then the same with the
        decrementing pattern (RAMFDEC).

        Parameters
        ----------
        timeout : float
            Seconds to wait for RAMFDONE after each fill.

        Returns
        -------
        dict
            ``{"inc": n_bad_words, "dec": n_bad_words, "first_bad": {kind: RAM address}}``;
            0 bad words in both means the RAM and its read path work. The RAM no longer
            holds the last acquisition afterwards.
        """
        res, first = {}, {}
        for kind, reg in (("inc", "RAMFINC"), ("dec", "RAMFDEC")):
            self.write_register(reg, 1)
            self._poll("RAMFDONE", timeout, f"RAM fill ({reg})")
            got = self._read_words(MAX_LINES)
            bad = np.flatnonzero(got.ravel() != ram_test_pattern(kind).ravel())
            res[kind] = int(bad.size)
            if bad.size:
                first[kind] = int(bad[0])
        res["first_bad"] = first
        return res

    # -- acquisition
    def acquire(self, n_lines: int = 1, *, timeout: float = 1.0) -> np.ndarray:
        """Acquire ``n_lines`` lines; returns the 10-bit ADC codes, shape (n_lines, 16384) uint16.

        The PMOD input bits of the same words are kept in :attr:`pmod`.
        """
        n_lines = self._check_lines(n_lines)
        self.write_register("NBLINES", n_lines - 1)
        self.write_register("ACQSTART", 1)
        self._poll("ACQDONE", timeout, "acquisition")
        words = self._read_words(n_lines)
        out = np.empty((n_lines, RAM_WORDS_PER_LINE), np.uint16)
        pmod = np.empty((n_lines, RAM_WORDS_PER_LINE), np.uint8)
        for k in range(n_lines):
            out[k], pmod[k] = decode_ram_words(words[k], k, strict=self.strict)
        self.pmod = pmod
        return out

    # -- the Device contract (acquisition.device.Device)
    def describe(self) -> dict:
        """Stream description (``Recorder.add_stream`` keywords) with the RF stream attributes.

        The lines of one record are successive acquisitions on the board's one channel:
        ``n_channels`` of the RF schema counts them (payload ``(n_lines, 16384)``).
        """
        return un0rick_stream_description(self.n_lines, stream=self.stream, probe=self.probe, c=self.c,
                                          f0=self.f0)

    def read(self, timeout: float = 1.0, *, n_lines: int | None = None) -> Record:
        """Acquire and wrap the lines in a Record (stream ``self.stream``, metadata: settings).

        ``n_lines`` overrides the constructor's lines per record for this read.
        """
        n = self.n_lines if n_lines is None else self._check_lines(n_lines)
        t = now_ns()
        lines = self.acquire(n, timeout=timeout)
        regs = {name: self.read_register(name, REGISTERS[name].length) for name in SETTINGS_REGISTERS}
        meta = {"fs_hz": FS, "timing_clock_hz": TIMING_CLOCK_HZ, "registers": regs, **self.identity()}
        rec = Record(self.stream, self._seq, t, None, lines, meta)
        self._seq += 1
        return rec

    def close(self) -> None:
        """Release the SPI and GPIO ports where they can be closed (pyftdi ports are closed by
        their controller, so nothing is done for them)."""
        for port in (self.spi, self.config_gpio, self.logic_gpio):
            close = getattr(port, "close", None)
            if callable(close):
                close()


#: The registers a record's metadata states (the acquisition settings).
SETTINGS_REGISTERS = ("INITDEL", "PONW", "POFFW", "INTERW", "DRMODE", "DACOUT", "DACGAIN")


def un0rick_stream_description(n_lines: int, *, stream: str = "un0rick", probe: str | None = None,
                               c: float | None = None, f0: float | None = None) -> dict:
    """``Recorder.add_stream`` keywords of an un0rick stream of ``n_lines`` lines per record.

    Used by :meth:`Un0rick.describe` and by the capture import
    (:mod:`acquisition.devices.un0rick_import`), so live and imported runs read alike.
    """
    from ..rfstream import RFStreamInfo
    info = RFStreamInfo(fs_hz=FS, n_channels=n_lines, n_samples=RAM_WORDS_PER_LINE, dtype="uint16",
                        t0_s=0.0, c_m_s=c, f0_hz=f0, probe=probe, stream=stream,
                        channel_order="successive acquisitions (lines) of the single channel",
                        counts_full_scale=1023, device="un0rick")
    return {"dtype": "uint16", "shape": (n_lines, RAM_WORDS_PER_LINE),
            "units": "counts (10-bit offset binary, 512 = 0 V, volts = (code - 512) / 512)",
            "description": "un0rick A-scan lines, raw ADC codes",
            "attrs": {**info.to_attrs(), "timing_clock_hz": TIMING_CLOCK_HZ}}


def open_un0rick(url: str = "ftdi://ftdi:2232h/2", backend=None, *, freq: float = MAX_SCK_HZ,
                 **driver_kwargs) -> Un0rick:
    """Open a real un0rick through pyftdi: SPI on channel B, the two reset lines, the driver.

    As the maker's library does (un0usb ``ftdi_dev.py``): channel B (interface 2) is an
    MPSSE SPI master (``SpiController``, /CS 0, mode 0, ``freq``) whose BDBUS7 is an
    output held low (the logic reset, :meth:`Un0rick.reset`); channel A (interface 1) is
    an async bit-bang port (``GpioAsyncController``, 1 MHz) with ADBUS7 an output held
    high (the configuration reset, :meth:`Un0rick.reload`).

    Parameters
    ----------
    url : str
        pyftdi URL of channel B, ``ftdi://ftdi:2232h[:serial|:index|:bus:addr]/2`` (or the
        same ending in ``/``, as un0usb takes it); channel A is the same device's ``/1``.
    backend : usb.backend.IBackend, optional
        pyusb backend to enumerate through (None: pyftdi finds the system's libusb);
        tests pass :class:`acquisition.devices.ftdi_emulator.FtdiBackend`.
    freq : float
        SPI clock, Hz, in (0, 8 MHz] (the FPGA's limit; pyftdi picks the nearest divisor
        at or below the 30 MHz base clock).
    **driver_kwargs
        Passed to :class:`Un0rick` (``n_lines``, ``stream``, ``probe``, ``c``, ``f0``, ``strict``).

    Returns
    -------
    Un0rick
        Its ``spi`` is an :class:`~acquisition.devices.ftdi.FtdiSpi`, its GPIO ports
        :class:`~acquisition.devices.ftdi.FtdiGpio`; :meth:`Un0rick.close` releases the USB
        interfaces. A USB failure while it runs raises
        :class:`~acquisition.errors.DeviceUnplugged` (errno 19) or
        :class:`~acquisition.errors.TransportError`.

    Raises
    ------
    ParameterError
        ``url`` not an ``ftdi://`` URL ending in ``/2`` or ``/``, or ``freq`` out of range.
    TransportError
        No such device, or pyftdi could not configure it.
    """
    from ..errors import TransportError
    from . import ftdi

    if not isinstance(url, str) or not url.startswith("ftdi://") or not (url.endswith("/2") or url.endswith("/")):
        raise ParameterError(f"url = {url!r} must be a pyftdi URL of channel B of the FT2232H, "
                             "ftdi://ftdi:2232h[:serial]/2 (or ending in '/')")
    if not 0 < float(freq) <= MAX_SCK_HZ:
        raise ParameterError(f"freq = {freq} Hz is outside (0, {MAX_SCK_HZ:.0f}] Hz")
    base = url[:url.rindex("/") + 1]
    from pyftdi.gpio import GpioAsyncController
    from pyftdi.spi import SpiController

    spi_ctrl, gpio_a = SpiController(cs_count=1), GpioAsyncController()
    try:
        with ftdi.usb_backend(backend):
            spi_ctrl.configure(base + "2")
            port = spi_ctrl.get_port(cs=0, freq=float(freq), mode=0)
            gpio_b = spi_ctrl.get_gpio()
            gpio_b.set_direction(0x80, 0x80)
            gpio_b.write(0x00)
            gpio_a.configure(base + "1", direction=0x80, frequency=1e6, initial=0x80)
    except (*ftdi.usb_error_types(), OSError, ValueError) as exc:
        for c in (gpio_a, spi_ctrl):
            try:
                c.close()
            except (*ftdi.usb_error_types(), OSError):
                pass
        raise TransportError(f"cannot open the un0rick at {url!r}: {type(exc).__name__}: {exc}") from None
    return Un0rick(ftdi.FtdiSpi(port, spi_ctrl, base + "2"),
                   config_gpio=ftdi.FtdiGpio(gpio_a, base + "1 (ADBUS7)", owner=True),
                   logic_gpio=ftdi.FtdiGpio(gpio_b, base + "2 (BDBUS7)", owner=False), **driver_kwargs)
