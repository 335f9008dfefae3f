"""un0rick driver and emulator against the maker's FPGA sources and real boards.

Every vector of ``shared/reference/device-vectors/un0rick_vectors.json`` is fed here
(register map, control words of the maker's library, real ADC codes, real-board
readback), plus the two real captures of ``shared/reference/data/un0rick``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from acquisition.devices import un0rick, un0rick_emulator
from acquisition.errors import ProtocolError, TransportTimeout
from ultrasound.errors import ParameterError

REF = Path("/work/shared/reference")
VECTORS = REF / "device-vectors" / "un0rick_vectors.json"
CAPTURES = sorted((REF / "data" / "un0rick").glob("*.npz"))

pytestmark = pytest.mark.skipif(not VECTORS.exists(), reason="shared reference vectors not present")


@pytest.fixture(scope="module")
def vectors():
    return json.loads(VECTORS.read_text())


class Spy:
    """An SPI port that records every exchange and forwards it to an emulator."""

    def __init__(self, emu):
        self.emu, self.log = emu, []

    def exchange(self, out, readlen=0):
        self.log.append((bytes(out), readlen))
        return self.emu.exchange(out, readlen)


class FakeClock:
    """``sleep`` advances ``now``; nothing really sleeps."""

    def __init__(self):
        self.now, self.sleeps = 0.0, []

    def sleep(self, s):
        self.sleeps.append(s)
        self.now += s

    def clock(self):
        return self.now


def quiet_emulator(**kw):
    return un0rick_emulator.Un0rickEmulator(lambda i: np.zeros(un0rick.RAM_WORDS_PER_LINE), **kw)


# ------------------------------------------------------------------ register map
def test_register_map_equals_the_firmware_csr_map(vectors):
    mode = {"rw": "rw", "ro": "r", "wo": "w"}
    regs = vectors["registers"]
    assert set(un0rick.REGISTERS) == set(regs)
    for name, v in regs.items():
        r = un0rick.REGISTERS[name]
        assert r.address == v["address"], name
        assert r.bits == v["size_bits"], name
        if v["type"] == "fifo":                 # one address; the FIFO's depth is a line
            assert r.length == 1 and un0rick.RAM_WORDS_PER_LINE == v["length"], name
        else:
            assert r.length == v["length"], name
        assert r.access == ("fifo" if v["type"] == "fifo" else mode[v["mode"]]), name
        resets = v["reset"] if isinstance(v["reset"], list) else [v["reset"]]
        assert [r.reset] * r.length == resets, name


def test_emulator_power_on_values_are_the_firmware_reset_values(vectors):
    drv = un0rick.Un0rick(quiet_emulator())
    for name, v in vectors["registers"].items():
        if v["type"] == "fifo":
            continue
        got = drv.read_register(name, v["length"])
        want = v["reset"] if isinstance(v["reset"], list) else [v["reset"]]
        assert got == want, name


def test_emulator_reads_back_what_a_real_board_read(vectors):
    """Real board (20210117173109): PONW 16, POFFW 128, INTERW 7, INITDEL 7, DACOUT 256, AUTHOR = VERSION = 1."""
    real = vectors["real_board_readback_20210117173109"]
    drv = un0rick.Un0rick(quiet_emulator())
    got = {"t_on": "PONW", "t_off": "POFFW", "t_inter": "INTERW", "t_delay": "INITDEL", "dac": "DACOUT"}
    for key, reg in got.items():
        assert drv.read_register(reg) == [real[key]], key
    assert drv.identity() == {"author": real["author"], "version": real["version"]}
    # the board was set to the maker's default TGC curve (un0usb fpga_ctrl.py)
    assert un0rick.default_tgc().tolist() == real["gain"]
    drv.set_tgc(un0rick.default_tgc())
    assert drv.read_register("DACGAIN", 32) == real["gain"]


# ------------------------------------------------------------------ control words
def test_control_words_of_the_makers_library_byte_for_byte(vectors):
    """The driver issues each transaction of un0usb with the same bytes."""
    for v in vectors["spi_transactions_from_un0usb_usage"]:
        ctrl = bytes.fromhex(v["ctrl_hex"])
        words = v.get("data_words", [])
        expect = (ctrl + b"".join(w.to_bytes(2, "big") for w in words), v.get("read_bytes", 0))
        spy = Spy(quiet_emulator())
        drv = un0rick.Un0rick(spy)
        tr = un0rick.decode_transaction(*expect)             # the emulator side accepts it
        assert un0rick.encode_transaction(tr) == expect, v["what"]
        name = un0rick.BY_ADDRESS[tr.address][0]
        if tr.write:
            drv.write_register(name, words if len(words) > 1 else words[0])
        else:
            drv.read_register(name, tr.n_words)
        assert spy.log == [expect], v["what"]


def test_the_registers_the_old_map_lacked_answer():
    """TOPTURN1 read (00 00 66) and RAMFINC write (80 00 a4 00 01) raised "does not exist"."""
    emu = quiet_emulator()
    emu.regs[un0rick.ADDR["JUMPER2"]] = 1           # a jumper set on the board
    assert emu.exchange(bytes.fromhex("000066"), 2) == b"\x00\x00"
    assert emu.exchange(bytes.fromhex("8000a400 01".replace(" ", "")), 0) == b""
    drv = un0rick.Un0rick(emu)
    assert drv.read_register("JUMPER2") == [1]
    drv.write_register("HVMUXSW", 0xFFFF)
    drv.write_register("HVMUXEN", 1)
    assert drv.read_register("HVMUXSW") == [0xFFFF] and drv.read_register("OUT1ICE") == [1]
    with pytest.raises(ParameterError, match="HVMUXSW = 65536 is outside"):
        drv.write_register("HVMUXSW", 65536)


def test_poffw_is_8_bit():
    """un0usb's own default Poff = 5000 does not fit the 8-bit POFFW (top.v PULSER_LEN_W = 8)."""
    drv = un0rick.Un0rick(quiet_emulator())
    with pytest.raises(ParameterError, match=r"POFFW = 5000 is outside \[0, 255\]"):
        drv.set_timings(poffw=5000)
    with pytest.raises(ProtocolError, match="does not fit POFFW"):
        drv.spi.exchange(bytes.fromhex("800002") + (5000).to_bytes(2, "big"))
    drv.set_timings(poffw=255)
    assert drv.read_register("POFFW") == [255]


def test_pulse_registers_fire_on_any_write_and_read_zero():
    emu = quiet_emulator(busy_polls=0)
    drv = un0rick.Un0rick(emu)
    drv.write_register("ACQSTART", 0)                # csr.v: acq_start <= 1 on any write
    assert emu.regs[un0rick.ADDR["ACQBUSY"]] == 1
    assert drv.read_register("ACQDONE") == [1]
    assert drv.read_register("ACQSTART") == [0] and drv.read_register("RAMRADDRRST") == [0]
    emu.exchange(un0rick.encode_control(False, False, 100, 0xA0), 200)
    assert emu.ptr == 100
    drv.write_register("RAMRADDRRST", 0)
    assert emu.ptr == 0


# ------------------------------------------------------------------ clocks, volts
def test_clocks_and_volts_scale():
    assert un0rick.FS == 63.75e6 and un0rick.TIMING_CLOCK_HZ == 127.5e6
    assert un0rick.TGC_STEP_S * un0rick.FS == pytest.approx(512)
    codes = np.arange(1024)
    un0usb = (2 / 1024) * ((codes & 1023) - 512)      # the maker's conversion, fpga_ctrl.py
    np.testing.assert_array_equal(un0rick.codes_to_volts(codes), un0usb)
    np.testing.assert_array_equal(un0rick.volts_to_codes(un0usb), codes)
    assert un0rick.codes_to_volts(1023) == pytest.approx(0.998046875)
    with pytest.raises(ParameterError, match="finite"):
        un0rick.volts_to_codes([np.nan])
    info = un0rick.Un0rick(quiet_emulator()).describe()["attrs"]
    assert info["fs_hz"] == 63.75e6 and info["timing_clock_hz"] == 127.5e6


# ------------------------------------------------------------------ RAM words
def test_ram_word_layout_round_trip_and_strict_checks():
    codes = np.array([0, 512, 1023, 77], np.uint16)
    for line in range(32):
        w = un0rick.encode_ram_words(codes, line, pmod=[0, 5, 7, 2])
        assert np.all((w >> 10) & 3 == line % 4) and not np.any(w >> 15)
        c, p = un0rick.decode_ram_words(w, line)
        assert c.tolist() == codes.tolist() and p.tolist() == [0, 5, 7, 2]
    with pytest.raises(ProtocolError, match=r"line 1: 0 RAM words have bit 15 set and 4 carry"):
        un0rick.decode_ram_words(codes, 1)             # words without their line bits
    with pytest.raises(ProtocolError, match="1 RAM words have bit 15 set"):
        un0rick.decode_ram_words([0x8000 | 0x0400], 1)
    assert un0rick.decode_ram_words(codes, 1, strict=False)[0].tolist() == codes.tolist()
    with pytest.raises(ParameterError, match=r"outside \[0, 1023\]"):
        un0rick.encode_ram_words([1024], 0)
    with pytest.raises(ParameterError, match=r"pmod = 8..8 is outside \[0, 7\]"):
        un0rick.encode_ram_words([0], 0, pmod=8)


def real_codes(path):
    d = np.load(path)
    codes = d["signal"] * 512 + 512
    assert np.all(codes == np.rint(codes))
    return np.rint(codes).astype(np.uint16)


@pytest.mark.skipif(not CAPTURES, reason="real captures not present")
def test_real_adc_codes_and_a_real_32_line_acquisition_decode_strictly(vectors):
    """The real capture, stored in RAM as the FPGA stores it (line bits set, PMOD 0), decodes
    with the default strict=True, and equals the 4 x 64 real codes of the vectors."""
    codes = real_codes(REF / "data" / "un0rick" / "20210117173109.npz")
    excerpt = vectors["real_codes_excerpt_samples_2000_2063"]
    for line, vals in excerpt.items():
        assert codes[int(line), 2000:2064].tolist() == vals
    emu = quiet_emulator(pmod=5)
    emu._acquire_orig = emu._acquire

    def real_board():
        emu._acquire_orig()
        for k in range(32):
            emu.ram[k * 16384:(k + 1) * 16384] = un0rick.encode_ram_words(codes[k], k, pmod=5)
    emu._acquire = real_board
    drv = un0rick.Un0rick(emu)
    got = drv.acquire(32)
    np.testing.assert_array_equal(got, codes)
    assert np.all(drv.pmod == 5)
    # the old layout check (no bits above 9) fails on line 1 of this very acquisition
    with pytest.raises(ProtocolError, match="line 1"):
        un0rick.decode_ram_words(emu.ram[16384:32768] & 0x3FF, 1)


def test_emulator_writes_line_bits_and_pmod_into_ram():
    emu = un0rick_emulator.Un0rickEmulator(lambda i: np.full(16384, 0.01 * i), volts_per_unit=1.0, pmod=3)
    drv = un0rick.Un0rick(emu)
    drv.set_tgc(np.full(32, 96))            # about 0 dB in the emulator's TGC model
    lines = drv.acquire(6)
    for k in range(6):
        words = emu.ram[k * 16384:(k + 1) * 16384]
        assert np.all((words >> 10) & 3 == k % 4) and np.all(words >> 12 == 3)
    assert lines[5, 0] == un0rick.volts_to_codes(0.05 * 10 ** (un0rick_emulator.tgc_gain_db(96) / 20))


# ------------------------------------------------------------------ RAM self-test
def test_ram_test_patterns_are_the_makers_golden_data():
    """test_ram.py's golden data, computed its own way (a running counter)."""
    inc, dec, g_inc, g_dec = un0rick.ram_test_pattern("inc"), un0rick.ram_test_pattern("dec"), 0, 0xFFFFFFF
    for line in (0, 3, 31):
        start = line * 16384
        assert inc[line].tolist() == [(g_inc + start + w) & 0xFFFF for w in range(16384)]
        assert dec[line].tolist() == [(g_dec - start - w) & 0xFFFF for w in range(16384)]
    with pytest.raises(ParameterError, match="'inc' or 'dec'"):
        un0rick.ram_test_pattern("walk")


def test_ram_self_test_passes_on_a_good_ram_and_finds_a_stuck_bit():
    clk = FakeClock()
    emu = quiet_emulator(busy_polls=3)
    drv = un0rick.Un0rick(emu, sleep=clk.sleep, clock=clk.clock)
    assert drv.ram_self_test() == {"inc": 0, "dec": 0, "first_bad": {}}
    assert drv.read_register("RAMFDONE") == [1]
    fill = emu._fill

    def stuck(kind):                         # data bit 3 of RAM address 0x12345 stuck at 1
        fill(kind)
        emu.ram[0x12345] |= 0x0008
    emu._fill = stuck
    # inc writes 0x2345 there (bit 3 clear: the stuck bit shows), dec 0xdcba (bit 3 set: it hides)
    assert drv.ram_self_test() == {"inc": 1, "dec": 0, "first_bad": {"inc": 0x12345}}
    never = quiet_emulator(busy_polls=10**9)
    with pytest.raises(TransportTimeout, match=r"RAM fill \(RAMFINC\) not done after 0.05 s"):
        un0rick.Un0rick(never, sleep=clk.sleep, clock=clk.clock).ram_self_test(timeout=0.05)


# ------------------------------------------------------------------ reset and reload
def test_reset_and_reload_are_two_lines_with_the_makers_timing():
    clk = FakeClock()
    emu = quiet_emulator()
    writes = []

    class Port:
        def __init__(self, line, tag):
            self.line, self.tag = line, tag

        def write(self, v):
            writes.append((self.tag, v, clk.now))
            self.line.write(v)
    drv = un0rick.Un0rick(emu, config_gpio=Port(emu.config_gpio, "ADBUS7"),
                          logic_gpio=Port(emu.logic_gpio, "BDBUS7"), sleep=clk.sleep, clock=clk.clock)
    drv.write_register("LED2", 1)
    drv.reset()
    assert writes == [("BDBUS7", 0x80, 0.0), ("BDBUS7", 0x00, 0.01)] and clk.sleeps == [0.01]
    assert drv.read_register("LED2") == [0] and emu.logic_gpio.edges == 1 and emu.config_gpio.edges == 0
    writes.clear()
    drv.write_register("PONW", 3)
    drv.reload()
    assert writes == [("ADBUS7", 0x00, 0.01), ("ADBUS7", 0x80, 0.02)]
    assert clk.sleeps == [0.01, 0.01, 0.5] and clk.now == pytest.approx(0.52)
    assert drv.read_register("PONW") == [16] and emu.config_gpio.edges == 1
    bare = un0rick.Un0rick(emu)
    with pytest.raises(ParameterError, match="logic_gpio = None"):
        bare.reset()
    with pytest.raises(ParameterError, match="config_gpio = None"):
        bare.reload()


def test_acquisition_timeout_uses_the_injected_clock():
    clk = FakeClock()
    drv = un0rick.Un0rick(quiet_emulator(busy_polls=10**9), sleep=clk.sleep, clock=clk.clock)
    with pytest.raises(TransportTimeout, match="acquisition not done after 2.0 s"):
        drv.acquire(1, timeout=2.0)
    assert 2.0 < clk.now < 2.01
