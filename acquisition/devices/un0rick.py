"""un0rick open-hardware pulser-receiver: SPI register protocol and driver (host side).

Protocol (``acquisition-anchors.md`` section 1.1, from kelu124/python-usb-un0rick
[verified]): an FTDI FT2232H, SPI master on channel B (mode 0, MSB first, SCK <= 8 MHz),
GPIO on channel A (ADBUS7 active-low FPGA configuration reset; BDBUS7 active-high logic
reset). A transaction is a 3-byte control word, then big-endian 16-bit words:

* bit 23: 1 = write, 0 = read; bit 22: 1 = incrementing burst, 0 = fixed address;
* bits 21..8: number of words minus 1 (1..16384 words); bits 7..0: register address.

Acquisition: write TGC gains (DACGAIN, 32 steps of 8 us) and NBLINES (lines - 1), write
ACQSTART = 1, poll ACQDONE, write RAMRADDRRST, read each line as one fixed-address burst
of 16384 RAMDATA words; a sample is the low 10 bits, offset binary (512 = 0 V), 64 Msps.

The driver talks to any object with pyftdi's ``SpiPort.exchange(out, readlen)``
signature (so ``pyftdi.spi.SpiController().get_port(cs=0, freq=8e6, mode=0)`` works as
is); :class:`acquisition.devices.un0rick_emulator.Un0rickEmulator` is such an object.
Register widths not given in the sources (PONW, POFFW, INTERW, NBLINES above 5 bits) are
marked below as assumptions. :class:`Un0rick` is an :class:`acquisition.device.Device`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ultrasound.errors import ParameterError, ShapeError

from ..errors import ProtocolError, TransportTimeout
from ..records import Record, now_ns

__all__ = ["REGISTERS", "BY_ADDRESS", "ADDR", "RAM_WORDS_PER_LINE", "MAX_LINES", "FS", "TGC_STEP_S",
           "N_TGC", "TIMING_CLOCK_HZ", "encode_control", "encode_transaction", "decode_transaction",
           "Transaction", "Un0rick", "codes_to_volts"]

FS = 64e6                    #: sampling rate, Hz
RAM_WORDS_PER_LINE = 16384   #: samples per line (256 us at 64 Msps)
MAX_LINES = 32
TGC_STEP_S = 8e-6            #: one DACGAIN value per 8 us segment
N_TGC = 32
#: timing register clock, Hz (register comments say 127.5 MHz, the guide 1/128 us; recorded in metadata)
TIMING_CLOCK_HZ = 128e6

# name: (address, number of registers, bits, access)  access: "rw", "r", "w", "fifo"
REGISTERS = {
    "INITDEL": (0x00, 1, 8, "rw"),
    "PONW": (0x01, 1, 8, "rw"),         # width: assumption (8 bit)
    "POFFW": (0x02, 1, 16, "rw"),       # width: assumption (16 bit)
    "INTERW": (0x03, 1, 8, "rw"),       # width: assumption (8 bit)
    "DRMODE": (0x04, 1, 1, "rw"),
    "DACOUT": (0x07, 1, 10, "rw"),
    "DACGAIN": (0x20, N_TGC, 10, "rw"),
    "ACQSTART": (0x50, 1, 1, "w"),
    "ACQDONE": (0x51, 1, 1, "r"),
    "NBLINES": (0x52, 1, 5, "rw"),      # lines - 1, up to 32 lines
    "ACQBUSY": (0x53, 1, 1, "r"),
    "LED1": (0x63, 1, 1, "rw"), "LED2": (0x64, 1, 1, "rw"), "LED3": (0x65, 1, 1, "rw"),
    "RAMDATA": (0xA0, 1, 16, "fifo"),
    "RAMRADDRRST": (0xA1, 1, 1, "w"),
    "AUTHOR": (0xF0, 1, 16, "r"),
    "VERSION": (0xF1, 1, 16, "r"),
}
#: address -> (register name, bits, access), one entry per register word
BY_ADDRESS = {}
for _name, (_a, _n, _bits, _acc) in REGISTERS.items():
    for _k in range(_n):
        BY_ADDRESS[_a + _k] = (_name, _bits, _acc)
ADDR = {name: spec[0] for name, spec in REGISTERS.items()}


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
    """
    out = bytes(out)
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
    elif spec[2] == "w":
        raise ProtocolError(f"register {spec[0]} (0x{addr:02x}) is write-only")
    return Transaction(write, burst, addr, n, words)


def codes_to_volts(codes) -> np.ndarray:
    """ADC codes (low 10 bits, offset binary) to volts (+-1 V full scale)."""
    return (np.asarray(codes, dtype=np.float64) - 512.0) / 511.0


class Un0rick:
    """Driver for the un0rick pulser-receiver.

    Parameters
    ----------
    spi : object
        Has ``exchange(out, readlen) -> bytes`` (pyftdi SpiPort, or
        :class:`~acquisition.devices.un0rick_emulator.Un0rickEmulator`).
    gpio : object, optional
        Has ``write(value)`` for the reset line (pyftdi GpioAsyncController on channel A).
    strict : bool
        Reject RAM words with any of the upper 6 bits set (the emulator never sets
        them; whether the real FPGA does is unverified).
    stream : str
        Stream name of the records :meth:`read` returns.
    n_lines : int
        Lines per record of :meth:`read` (1..32).
    probe, c, f0 : optional
        The transducer (probe name or path), the speed of sound (m/s) and the transmit
        centre frequency (Hz), stated in :meth:`describe`'s RF stream attributes; the
        board itself knows none of them (None: not stated).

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

    def __init__(self, spi, gpio=None, *, strict: bool = True, stream: str = "un0rick", n_lines: int = 1,
                 probe: str | None = None, c: float | None = None, f0: float | None = None):
        self.spi = spi
        self.gpio = gpio
        self.strict = strict
        self.stream = stream
        self.n_lines = self._check_lines(n_lines)
        self.probe, self.c, self.f0 = probe, c, f0
        self._seq = 0

    @staticmethod
    def _check_lines(n_lines) -> int:
        if isinstance(n_lines, bool) or int(n_lines) != n_lines or not 1 <= int(n_lines) <= MAX_LINES:
            raise ParameterError(f"n_lines = {n_lines} is outside [1, {MAX_LINES}]")
        return int(n_lines)

    # -- registers
    def read_register(self, name_or_addr, n: int = 1) -> list[int]:
        """Read ``n`` consecutive registers."""
        addr = ADDR[name_or_addr] if isinstance(name_or_addr, str) else int(name_or_addr)
        ctrl = encode_control(False, n > 1, n, addr)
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
        return {"author": self.read_register("AUTHOR")[0], "version": self.read_register("VERSION")[0]}

    def set_timings(self, *, initdel: int = 0, ponw: int = 16, interw: int = 0, poffw: int = 100) -> None:
        """Pulse timings in timing-clock periods (see ``TIMING_CLOCK_HZ``); PONW ~16 suits 4 MHz."""
        self.write_register("INITDEL", initdel)
        self.write_register("PONW", ponw)
        self.write_register("INTERW", interw)
        self.write_register("POFFW", poffw)

    def set_tgc(self, gains) -> None:
        """32 DACGAIN values (0..1023), one per 8 us segment."""
        g = np.asarray(gains)
        if g.shape != (N_TGC,):
            raise ShapeError(f"gains must have shape ({N_TGC},), got {g.shape}")
        self.write_register("DACGAIN", g)

    def set_double_rate(self, on: bool) -> None:
        self.write_register("DRMODE", int(bool(on)))

    def reset(self) -> None:
        """Pulse the FPGA reset line low then high (needs ``gpio``)."""
        if self.gpio is None:
            raise ParameterError("reset() needs the GPIO port (channel A) given as gpio=")
        self.gpio.write(0x00)
        self.gpio.write(0x80)

    # -- acquisition
    def acquire(self, n_lines: int = 1, *, timeout: float = 1.0) -> np.ndarray:
        """Acquire ``n_lines`` lines; returns raw 10-bit codes, shape (n_lines, 16384) uint16."""
        if not 1 <= int(n_lines) <= MAX_LINES:
            raise ParameterError(f"n_lines = {n_lines} is outside [1, {MAX_LINES}]")
        self.write_register("NBLINES", int(n_lines) - 1)
        self.write_register("ACQSTART", 1)
        deadline = time.monotonic() + timeout
        while not self.read_register("ACQDONE")[0]:
            if time.monotonic() > deadline:
                raise TransportTimeout(f"un0rick acquisition not done after {timeout} s")
            time.sleep(0.0005)
        self.write_register("RAMRADDRRST", 1)
        out = np.empty((n_lines, RAM_WORDS_PER_LINE), np.uint16)
        for k in range(n_lines):
            raw = self.spi.exchange(encode_control(False, False, RAM_WORDS_PER_LINE, ADDR["RAMDATA"]),
                                    2 * RAM_WORDS_PER_LINE)
            if len(raw) != 2 * RAM_WORDS_PER_LINE:
                raise ProtocolError(f"line {k}: RAMDATA returned {len(raw)} bytes, expected "
                                    f"{2 * RAM_WORDS_PER_LINE}")
            words = np.frombuffer(raw, ">u2")
            if self.strict and np.any(words >> 10):
                bad = int(np.count_nonzero(words >> 10))
                raise ProtocolError(f"line {k}: {bad} RAM words have bits above the 10-bit sample set")
            out[k] = words & 0x3FF
        return out

    # -- the Device contract (acquisition.device.Device)
    def describe(self) -> dict:
        """Stream description (``Recorder.add_stream`` keywords) with the RF stream attributes.

        The lines of one record are successive acquisitions on the board's one channel:
        ``n_channels`` of the RF schema counts them (payload ``(n_lines, 16384)``).
        """
        from ..rfstream import RFStreamInfo
        info = RFStreamInfo(fs_hz=FS, n_channels=self.n_lines, n_samples=RAM_WORDS_PER_LINE, dtype="uint16",
                            t0_s=0.0, c_m_s=self.c, f0_hz=self.f0, probe=self.probe, stream=self.stream,
                            channel_order="successive acquisitions (lines) of the single channel",
                            counts_full_scale=1023, device="un0rick")
        return {"dtype": "uint16", "shape": (self.n_lines, RAM_WORDS_PER_LINE),
                "units": "counts (10-bit offset binary, 512 = 0 V)",
                "description": "un0rick A-scan lines, raw ADC codes",
                "attrs": {**info.to_attrs(), "timing_clock_hz": TIMING_CLOCK_HZ}}

    def read(self, timeout: float = 1.0, *, n_lines: int | None = None) -> Record:
        """Acquire and wrap the lines in a Record (stream ``self.stream``, metadata: settings).

        ``n_lines`` overrides the constructor's lines per record for this read.
        """
        n = self.n_lines if n_lines is None else self._check_lines(n_lines)
        t = now_ns()
        lines = self.acquire(n, timeout=timeout)
        regs = {name: self.read_register(name, REGISTERS[name][1])
                for name in ("INITDEL", "PONW", "POFFW", "INTERW", "DRMODE", "DACOUT", "DACGAIN")}
        meta = {"fs_hz": FS, "timing_clock_hz": TIMING_CLOCK_HZ, "registers": regs, **self.identity()}
        rec = Record(self.stream, self._seq, t, None, lines, meta)
        self._seq += 1
        return rec

    def close(self) -> None:
        """Release the SPI and GPIO ports where they can be closed (pyftdi ports are closed by
        their controller, so nothing is done for them)."""
        for port in (self.spi, self.gpio):
            close = getattr(port, "close", None)
            if callable(close):
                close()
