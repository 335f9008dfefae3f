"""un0rick emulator: the board behind a fake SPI port, for tests and the simulated rig.

The device side of :mod:`acquisition.devices.un0rick` (the host side: codec and driver).
:class:`Un0rickEmulator` parses every transaction with the same strict decoder the
protocol defines (:func:`~acquisition.devices.un0rick.decode_transaction`), holds the
register file and a RAM of A-scans, and fills the RAM on ACQSTART with simulated lines
quantised by :func:`adc_codes` through the emulator's TGC model :func:`tgc_gain_db`.
"""

from __future__ import annotations

import numpy as np

from ultrasound.errors import ShapeError

from .un0rick import ADDR, BY_ADDRESS, FS, N_TGC, RAM_WORDS_PER_LINE, TGC_STEP_S, decode_transaction

__all__ = ["Un0rickEmulator", "tgc_gain_db", "adc_codes"]


def tgc_gain_db(dac_values) -> np.ndarray:
    """Emulator's TGC model: gain in dB of DAC codes 0..1023, linear from -4.5 to +43.5 dB.

    An assumption for the emulator (an AD8331-like linear-in-dB amplifier), not a
    calibration of the real board.
    """
    return -4.5 + 48.0 * np.asarray(dac_values, dtype=np.float64) / 1023.0


def adc_codes(rf, dac_gains, *, volts_per_unit: float = 1.0, fs: float = FS) -> np.ndarray:
    """Quantise RF (arbitrary units, last axis time) to 10-bit offset-binary ADC codes.

    Each sample is multiplied by ``volts_per_unit`` and by the TGC gain of its 8 us
    segment (:func:`tgc_gain_db` of ``dac_gains``), then mapped to
    ``clip(round(512 + 511 v), 0, 1023)`` for a +-1 V input range.
    """
    rf = np.asarray(rf, dtype=np.float64)
    g = np.asarray(dac_gains)
    if g.shape != (N_TGC,):
        raise ShapeError(f"dac_gains must have shape ({N_TGC},), got {g.shape}")
    seg = np.minimum((np.arange(rf.shape[-1]) / fs / TGC_STEP_S).astype(np.int64), N_TGC - 1)
    lin = 10.0 ** (tgc_gain_db(g)[seg] / 20.0)
    v = rf * volts_per_unit * lin
    return np.clip(np.rint(512.0 + 511.0 * v), 0, 1023).astype(np.uint16)


class _Gpio:
    """The emulated channel-A/B GPIO: writing bit 7 low then high reloads the FPGA."""

    def __init__(self, emu):
        self.emu = emu
        self.value = 0x80

    def write(self, value: int) -> None:
        if self.value & 0x80 and not value & 0x80:
            self.emu.reset()
        self.value = value & 0xFF


class Un0rickEmulator:
    """An un0rick behind a fake SPI port: a register file plus a RAM of A-scans.

    On ACQSTART the RAM is filled with ``NBLINES + 1`` lines of ``ascan_source(line)``
    (RF in arbitrary units, 16384 samples at 64 Msps) quantised by :func:`adc_codes`
    with the DACGAIN values in force. The default source simulates a single-element
    3.5 MHz transducer in water facing point reflectors at 5 and 10 cm with
    ``ultrasound.simulate.transmit``.

    Parameters
    ----------
    ascan_source : callable, optional
        ``f(line_index) -> (16384,) float array``.
    volts_per_unit : float
        Scale from simulator units to volts at the ADC before the TGC.
    busy_polls : int
        ACQDONE reads that return 0 before the acquisition completes.
    """

    AUTHOR = 0x0C0D
    VERSION = 0x0003

    def __init__(self, ascan_source=None, *, volts_per_unit: float = None, busy_polls: int = 2):
        self.ascan_source = ascan_source or self._simulated_ascan
        self._vpu = volts_per_unit
        self.busy_polls = int(busy_polls)
        self.gpio = _Gpio(self)
        self.transactions = 0
        self.reset()

    # -- default A-scan: the project's simulator
    def _simulated_ascan(self, line: int) -> np.ndarray:
        from ultrasound.array import LinearArray
        from ultrasound.simulate import ReceiveWindow, transmit

        if not hasattr(self, "_probe"):
            self._probe = LinearArray(1, 6e-3, 3.5e6, element_width=6e-3, name="un0rick-emulated")
        scat = [[0.05, 0.0, 0.0], [0.10, 0.0, 0.0]]
        rf = transmit(self._probe, np.zeros(1), scat, [1.0, 0.5],
                      window=ReceiveWindow(1480.0, FS, RAM_WORDS_PER_LINE))
        return rf[0]

    def reset(self) -> None:
        """Power-on register state."""
        self.regs = {a: 0 for a in BY_ADDRESS}
        self.regs[ADDR["AUTHOR"]] = self.AUTHOR
        self.regs[ADDR["VERSION"]] = self.VERSION
        self.ram = np.zeros(0, np.uint16)
        self.rf_lines = None
        self.ptr = 0
        self._polls_left = 0

    def _acquire(self) -> None:
        n_lines = self.regs[ADDR["NBLINES"]] + 1
        gains = np.array([self.regs[ADDR["DACGAIN"] + k] for k in range(N_TGC)])
        rf = np.stack([np.asarray(self.ascan_source(i), dtype=np.float64) for i in range(n_lines)])
        if rf.shape != (n_lines, RAM_WORDS_PER_LINE):
            raise ShapeError(f"ascan_source must return ({RAM_WORDS_PER_LINE},) per line, got {rf.shape[1:]}")
        if self._vpu is None:             # strongest echo at 0.05 V before the TGC
            peak = float(np.max(np.abs(rf))) or 1.0
            self._vpu = 0.05 / peak
        self.rf_lines = rf
        self.ram = adc_codes(rf, gains, volts_per_unit=self._vpu).ravel()
        self.ptr = 0
        self._polls_left = self.busy_polls
        self.regs[ADDR["ACQBUSY"]] = 1
        self.regs[ADDR["ACQDONE"]] = 0

    def exchange(self, out: bytes = b"", readlen: int = 0, **_ignored) -> bytes:
        """pyftdi ``SpiPort.exchange`` signature: send ``out``, return ``readlen`` bytes."""
        tr = decode_transaction(out, readlen)
        self.transactions += 1
        if tr.write:
            addrs = [tr.address + i for i in range(tr.n_words)] if tr.burst else [tr.address] * tr.n_words
            for a, w in zip(addrs, tr.words):
                self.regs[a] = w
                if a == ADDR["ACQSTART"] and w:
                    self._acquire()
                if a == ADDR["RAMRADDRRST"] and w:
                    self.ptr = 0
            return b""
        if tr.address == ADDR["RAMDATA"]:
            words = self.ram[self.ptr:self.ptr + tr.n_words]
            words = np.concatenate([words, np.zeros(tr.n_words - len(words), np.uint16)])
            self.ptr += tr.n_words
            return words.astype(">u2").tobytes()
        vals = []
        for i in range(tr.n_words):
            a = tr.address + i if tr.burst else tr.address
            if a == ADDR["ACQDONE"] and self.regs[ADDR["ACQBUSY"]]:
                if self._polls_left > 0:
                    self._polls_left -= 1
                else:
                    self.regs[ADDR["ACQBUSY"]] = 0
                    self.regs[ADDR["ACQDONE"]] = 1
            vals.append(self.regs[a])
        return b"".join(int(v).to_bytes(2, "big") for v in vals)
