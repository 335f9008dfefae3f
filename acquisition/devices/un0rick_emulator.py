"""un0rick emulator: the board behind a fake SPI port, for tests and the simulated rig.

The device side of :mod:`acquisition.devices.un0rick` (the host side: codec and driver).
:class:`Un0rickEmulator` parses every transaction with the same strict decoder the
protocol defines (:func:`~acquisition.devices.un0rick.decode_transaction`), holds the
register file (power-on values: the firmware's reset values, csr_map.yaml) and the
external RAM (32 x 16384 words). On ACQSTART it fills the RAM with simulated lines
quantised by :func:`adc_codes` through the emulator's TGC model :func:`tgc_gain_db`,
stored as the FPGA stores them (:func:`~acquisition.devices.un0rick.encode_ram_words`:
PMOD inputs, line % 4, ADC code). RAMFINC / RAMFDEC fill the RAM with the firmware's
test patterns (ram_filler.v).
"""

from __future__ import annotations

import numpy as np

from ultrasound.errors import ParameterError, ShapeError

from .un0rick import (ADDR, BY_ADDRESS, FS, N_TGC, RAM_WORDS, RAM_WORDS_PER_LINE, REGISTERS,
                      decode_transaction, encode_ram_words, ram_test_pattern, volts_to_codes)

__all__ = ["Un0rickEmulator", "tgc_gain_db", "adc_codes"]


def tgc_gain_db(dac_values) -> np.ndarray:
    """Emulator's TGC model: gain in dB of DAC codes 0..1023, linear from -4.5 to +43.5 dB.

    An assumption for the emulator (an AD8331-like linear-in-dB amplifier), not a
    calibration of the real board.
    """
    return -4.5 + 48.0 * np.asarray(dac_values, dtype=np.float64) / 1023.0


def adc_codes(rf, dac_gains, *, volts_per_unit: float = 1.0) -> np.ndarray:
    """Quantise RF (arbitrary units, last axis time) to 10-bit offset-binary ADC codes.

    Each sample is multiplied by ``volts_per_unit`` and by the TGC gain of its segment
    (acq.v: 16384 / 32 = 512 samples, :data:`~acquisition.devices.un0rick.TGC_STEP_S`
    = 8.03 us at 63.75 Msps; :func:`tgc_gain_db` of ``dac_gains``), then converted by
    :func:`~acquisition.devices.un0rick.volts_to_codes` (``clip(round(512 + 512 v), 0,
    1023)``, +-1 V input range).
    """
    rf = np.asarray(rf, dtype=np.float64)
    g = np.asarray(dac_gains)
    if g.shape != (N_TGC,):
        raise ShapeError(f"dac_gains must have shape ({N_TGC},), got {g.shape}")
    seg = np.minimum(np.arange(rf.shape[-1]) // (RAM_WORDS_PER_LINE // N_TGC), N_TGC - 1)
    lin = 10.0 ** (tgc_gain_db(g)[seg] / 20.0)
    return volts_to_codes(rf * volts_per_unit * lin)


class _ResetLine:
    """One emulated GPIO port whose bit 7 drives a reset line of the FPGA.

    ``active_low``: ADBUS7 (configuration reset): a rising edge reloads the configuration.
    Otherwise BDBUS7 (logic reset): a falling edge releases the logic from reset.
    Either way the registers return to their reset values; the external RAM keeps its words.
    """

    def __init__(self, emu, *, active_low: bool):
        self.emu = emu
        self.active_low = active_low
        self.value = 0x80 if active_low else 0x00
        self.edges = 0

    def write(self, value: int) -> None:
        was, now = bool(self.value & 0x80), bool(value & 0x80)
        self.value = int(value) & 0xFF
        if was != now and now == self.active_low:      # leaving the reset state
            self.edges += 1
            self.emu.reset()

    @property
    def asserted(self) -> bool:
        return bool(self.value & 0x80) != self.active_low


class Un0rickEmulator:
    """An un0rick behind a fake SPI port: a register file plus the external RAM.

    On any write to ACQSTART the RAM is filled with ``(NBLINES & 31) + 1`` lines of
    ``ascan_source(line)`` (RF in arbitrary units, 16384 samples at 63.75 Msps) quantised
    by :func:`adc_codes` with the DACGAIN values in force. The default source simulates
    a single-element 3.5 MHz transducer in water facing point reflectors at 5 and 10 cm
    with ``ultrasound.simulate.transmit``.

    Parameters
    ----------
    ascan_source : callable, optional
        ``f(line_index) -> (16384,) float array``.
    volts_per_unit : float
        Scale from simulator units to volts at the ADC before the TGC.
    busy_polls : int
        ACQDONE (or RAMFDONE) reads that return 0 before the acquisition (fill) completes.
    pmod : int
        The PMOD inputs (0..7) the FPGA samples into bits 14:12 of every RAM word.

    Attributes
    ----------
    config_gpio, logic_gpio : GPIO ports
        ADBUS7 (channel A, active-low configuration reset) and BDBUS7 (channel B,
        active-high logic reset), for the driver's ``config_gpio=`` / ``logic_gpio=``.
    """

    #: AUTHOR and VERSION as a real board reads them (csr.v, two real captures)
    AUTHOR = REGISTERS["AUTHOR"].reset
    VERSION = REGISTERS["VERSION"].reset

    def __init__(self, ascan_source=None, *, volts_per_unit: float = None, busy_polls: int = 2, pmod: int = 0):
        self.ascan_source = ascan_source or self._simulated_ascan
        self._vpu = volts_per_unit
        self.busy_polls = int(busy_polls)
        if not 0 <= int(pmod) <= 7:
            raise ParameterError(f"pmod = {pmod} is outside [0, 7]")
        self.pmod = int(pmod)
        self.config_gpio = _ResetLine(self, active_low=True)
        self.logic_gpio = _ResetLine(self, active_low=False)
        self.transactions = 0
        self.ram = np.zeros(RAM_WORDS, np.uint16)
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
        """Register state after power-on or a reset: the firmware's reset values (csr_map.yaml).

        The external RAM keeps its contents (it is a separate SRAM chip).
        """
        self.regs = {}
        for r in REGISTERS.values():
            for k in range(r.length):
                self.regs[r.address + k] = r.reset
        self.rf_lines = None
        self.ptr = 0
        self._polls_left = 0
        self._fill_polls = 0

    def _acquire(self) -> None:
        n_lines = (self.regs[ADDR["NBLINES"]] & 0x1F) + 1          # acq.v: bits 4:0 only
        gains = np.array([self.regs[ADDR["DACGAIN"] + k] for k in range(N_TGC)])
        rf = np.stack([np.asarray(self.ascan_source(i), dtype=np.float64) for i in range(n_lines)])
        if rf.shape != (n_lines, RAM_WORDS_PER_LINE):
            raise ShapeError(f"ascan_source must return ({RAM_WORDS_PER_LINE},) per line, got {rf.shape[1:]}")
        if self._vpu is None:             # strongest echo at 0.05 V before the TGC
            peak = float(np.max(np.abs(rf))) or 1.0
            self._vpu = 0.05 / peak
        self.rf_lines = rf
        codes = adc_codes(rf, gains, volts_per_unit=self._vpu)
        for k in range(n_lines):
            self.ram[k * RAM_WORDS_PER_LINE:(k + 1) * RAM_WORDS_PER_LINE] = encode_ram_words(codes[k], k, self.pmod)
        self.ptr = 0
        self._polls_left = self.busy_polls
        self.regs[ADDR["ACQBUSY"]] = 1
        self.regs[ADDR["ACQDONE"]] = 0

    def _fill(self, kind: str) -> None:
        self.ram[:] = ram_test_pattern(kind).ravel()
        self.regs[ADDR["RAMFDONE"]] = 0
        self._fill_polls = self.busy_polls + 1

    def exchange(self, out: bytes = b"", readlen: int = 0, **_ignored) -> bytes:
        """pyftdi ``SpiPort.exchange`` signature: send ``out``, return ``readlen`` bytes."""
        tr = decode_transaction(out, readlen)
        self.transactions += 1
        if tr.write:
            addrs = [tr.address + i for i in range(tr.n_words)] if tr.burst else [tr.address] * tr.n_words
            for a, w in zip(addrs, tr.words):
                name = BY_ADDRESS[a][0]
                if BY_ADDRESS[a][2] == "w":                  # pulse registers: any write triggers
                    if name == "ACQSTART":
                        self._acquire()
                    elif name == "RAMRADDRRST":
                        self.ptr = 0
                    elif name == "RAMFINC":
                        self._fill("inc")
                    elif name == "RAMFDEC":
                        self._fill("dec")
                else:
                    self.regs[a] = w
            return b""
        if tr.address == ADDR["RAMDATA"]:
            idx = (self.ptr + np.arange(tr.n_words)) % RAM_WORDS       # 19-bit address wraps
            self.ptr = (self.ptr + tr.n_words) % RAM_WORDS
            return self.ram[idx].astype(">u2").tobytes()
        vals = []
        for i in range(tr.n_words):
            a = tr.address + i if tr.burst else tr.address
            if a == ADDR["ACQDONE"] and self.regs[ADDR["ACQBUSY"]]:
                if self._polls_left > 0:
                    self._polls_left -= 1
                else:
                    self.regs[ADDR["ACQBUSY"]] = 0
                    self.regs[ADDR["ACQDONE"]] = 1
            if a == ADDR["RAMFDONE"] and self._fill_polls:
                self._fill_polls -= 1
                if not self._fill_polls:
                    self.regs[a] = 1
            vals.append(0 if BY_ADDRESS[a][2] == "w" else self.regs[a])
        return b"".join(int(v).to_bytes(2, "big") for v in vals)
