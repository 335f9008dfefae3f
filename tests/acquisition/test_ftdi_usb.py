"""un0rick through the real USB stack: pyftdi on pyusb over an FTDI chip emulated at the USB level.

Every byte goes through pyftdi's SpiController / GpioAsyncController and pyusb's core
into :class:`acquisition.devices.ftdi_emulator.FtdiBackend`, whose chip interprets the
FTDI vendor requests and the MPSSE commands and feeds the SPI bytes to the un0rick
emulator. pyftdi's process-wide caches are reset around every test.
"""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("pyftdi")
pytest.importorskip("usb")

from pyftdi.ftdi import Ftdi  # noqa: E402
from pyftdi.spi import SpiController  # noqa: E402
from pyftdi.usbtools import UsbTools  # noqa: E402

from acquisition import Recorder, ReconnectPolicy, open_run, pump  # noqa: E402
from acquisition.devices import ftdi, un0rick, un0rick_emulator  # noqa: E402
from acquisition.devices.ftdi_emulator import (FtdiBackend, FtdiChip, decode_baud_divisor, ft2232h,  # noqa: E402
                                               un0rick_chip)
from acquisition.errors import DeviceUnplugged, ProtocolError, TransportError  # noqa: E402
from ultrasound.errors import ParameterError  # noqa: E402

URL = "ftdi://ftdi:2232h/2"
N = un0rick.RAM_WORDS_PER_LINE


@pytest.fixture(autouse=True)
def hermetic_pyftdi():
    """pyftdi's enumeration cache and open-device table start and end empty; its backend list is restored."""
    backends = UsbTools.BACKENDS
    UsbTools.release_all_devices()
    UsbTools.flush_cache()
    yield
    UsbTools.release_all_devices()
    UsbTools.flush_cache()
    assert UsbTools.BACKENDS == backends


class FakeClock:
    def __init__(self):
        self.now, self.sleeps = 0.0, []

    def sleep(self, s):
        self.sleeps.append(s)
        self.now += s

    def clock(self):
        return self.now


def board(source=None, **emu_kw):
    """A fresh un0rick emulator behind its FT2232H, plugged into a fresh backend."""
    emu = un0rick_emulator.Un0rickEmulator(source or (lambda i: np.zeros(N)), **emu_kw)
    chip = un0rick_chip(emu)
    return emu, chip, FtdiBackend([chip])


def test_descriptors_and_strings_as_pyftdi_enumerates_them():
    emu, chip, be = board()
    with ftdi.usb_backend(be):
        found = Ftdi.list_devices(URL)
    assert len(found) == 1
    desc, n_ports = found[0]
    assert (desc.vid, desc.pid, n_ports, desc.description, desc.sn) == (0x0403, 0x6010, 2, "Dual RS232-HS", None)
    # nothing is found once the block is left: the default backends are back and the cache is flushed
    assert UsbTools.UsbDevices == {}


def test_registers_read_and_write_over_usb():
    emu, chip, be = board()
    dev = un0rick.open_un0rick(URL, backend=be)
    try:
        assert dev.identity() == {"author": 1, "version": 1}
        assert dev.read_register("PONW") == [0x10]           # the firmware's reset value
        dev.write_register("PONW", 33)
        dev.set_tgc(np.arange(32) * 31)
        assert dev.read_register("PONW") == [33]
        assert dev.read_register("DACGAIN", 32) == list(np.arange(32) * 31)
        assert emu.regs[un0rick.ADDR["PONW"]] == 33          # the emulator behind the chip holds it
        slave = chip.ports[1].spi
        assert slave.errors == [] and slave.transactions == emu.transactions == 7
        b = chip.ports[1].mpsse
        assert b.sck_hz <= 8e6 and b.bad_commands == 0 and not b.loopback and not b.three_phase
        assert dev.spi.exchanges == 7
    finally:
        dev.close()
    assert UsbTools.Devices == {}                            # close released both interfaces


def test_acquisition_of_several_lines_decodes_strictly_and_equals_the_direct_path():
    rng = np.random.default_rng(7)
    rf = rng.normal(0.0, 0.2, (5, N))
    emu, chip, be = board(lambda i: rf[i], volts_per_unit=1.0, pmod=5)
    dev = un0rick.open_un0rick(URL, backend=be, n_lines=5)
    try:
        gains = un0rick.default_tgc()
        dev.set_tgc(gains)
        rec = dev.read(timeout=1.0)
        expected = un0rick_emulator.adc_codes(rf, gains, volts_per_unit=1.0)
        assert rec.payload.shape == (5, N) and rec.payload.dtype == np.uint16
        np.testing.assert_array_equal(rec.payload, expected)
        assert (dev.pmod == 5).all()
        # the raw words crossed USB with their line bits (strict decode checked each line)
        words = emu.ram[:5 * N].reshape(5, N)
        assert [int(w[0] >> 10 & 3) for w in words] == [0, 1, 2, 3, 0]
        assert chip.ports[1].spi.errors == []
    finally:
        dev.close()


def test_a_shifted_read_fails_the_strict_line_check():
    """One byte lost on the wire shifts every word: the line bits catch it (ProtocolError)."""
    emu, chip, be = board()
    dev = un0rick.open_un0rick(URL, backend=be)
    try:
        dev.acquire(2)
        port = chip.ports[1]
        orig = port.to_host

        def drop_first_byte_of_line_1(data, state={"n": 0}):
            state["n"] += len(data)
            if len(data) == 2 * N and state["n"] > 2 * N:
                data = data[1:] + b"\x00"
            orig(data)
        port.to_host = drop_first_byte_of_line_1
        with pytest.raises(ProtocolError, match="line 1"):
            dev.acquire(2)
    finally:
        dev.close()


def test_reset_and_reload_lines_toggle_as_the_driver_asks():
    emu, chip, be = board()
    clk = FakeClock()
    dev = un0rick.open_un0rick(URL, backend=be, sleep=clk.sleep, clock=clk.clock)
    try:
        a, b = chip.ports
        assert a.bitmode == 0x01 and a.bitmask == 0x80 and b.bitmode == 0x02   # bit-bang A, MPSSE B
        assert emu.config_gpio.value & 0x80 and not emu.logic_gpio.value & 0x80
        dev.write_register("PONW", 99)
        dev.reset()                                  # BDBUS7 high 10 ms, then low
        assert list(dev.logic_gpio.writes) == [0x80, 0x00] and emu.logic_gpio.edges == 1
        assert b.mpsse.low & 0x80 == 0 and b.mpsse.low_dir & 0x80
        assert dev.read_register("PONW") == [0x10]   # registers back to their reset values
        dev.write_register("PONW", 99)
        dev.reload()                                 # ADBUS7 low 10 ms, high, 0.5 s boot
        assert list(dev.config_gpio.writes) == [0x00, 0x80] and emu.config_gpio.edges == 1
        assert a.pins & 0x80 and dev.read_register("PONW") == [0x10]
        assert clk.sleeps == [un0rick.RESET_HOLD_S, un0rick.RELOAD_HOLD_S, un0rick.RELOAD_BOOT_S]
    finally:
        dev.close()


def test_unplug_mid_line_raises_device_unplugged():
    emu, chip, be = board()
    dev = un0rick.open_un0rick(URL, backend=be)
    dev.acquire(1)
    chip.unplug(after_bytes=N)                       # half-way through the next line's 2 N bytes
    with pytest.raises(DeviceUnplugged, match="Errno 19"):
        dev.acquire(1)
    dev.close()                                      # closing a vanished device is quiet
    with pytest.raises(TransportError, match="cannot open the un0rick"):
        un0rick.open_un0rick(URL, backend=be)        # it is gone from the bus


@pytest.mark.parametrize("mode", ["error", "reconnect"])
def test_unplug_while_recording_is_a_gap(tmp_path, mode):
    be = FtdiBackend()
    chips = []

    def open_device():
        emu = un0rick_emulator.Un0rickEmulator(lambda i: np.zeros(N))
        chips.append(be.plug(un0rick_chip(emu)))
        return un0rick.open_un0rick(URL, backend=be, n_lines=2)

    def unplug_after_3(record, state={"n": 0}):
        state["n"] += 1
        if state["n"] == 3:
            chips[-1].unplug(after_bytes=3 * N)     # in the middle of the 2nd line of the next read

    rec = Recorder(tmp_path / "run")
    rec.add_stream("un0rick", **un0rick.un0rick_stream_description(2))
    policy = ReconnectPolicy(mode, max_attempts=3, backoff=0.01)
    if mode == "error":
        with pytest.raises(DeviceUnplugged):
            pump(open_device, rec, "un0rick", n_records=6, policy=policy, on_record=unplug_after_3)
    else:
        stats = pump(open_device, rec, "un0rick", n_records=6, policy=policy, on_record=unplug_after_3)
        assert stats.records == 6 and stats.reconnects == 1 and len(chips) == 2
    rec.close()
    with open_run(tmp_path / "run" / "run.h5") as f:
        s = f["un0rick"]
        gaps = s.gaps
        assert len(gaps) == 1 and gaps[0]["seq_before"] == 2 and b"DeviceUnplugged" in gaps[0]["reason"]
        assert len(s) == (6 if mode == "reconnect" else 3)
        np.testing.assert_array_equal(s.read("seq"), np.arange(len(s)))


def test_bad_url_and_clock_are_refused_naming_the_value():
    emu, chip, be = board()
    with pytest.raises(ParameterError, match=r"url = 'ftdi://ftdi:2232h/1'.*channel B"):
        un0rick.open_un0rick("ftdi://ftdi:2232h/1", backend=be)
    with pytest.raises(ParameterError, match=r"url = '/dev/ttyUSB0'"):
        un0rick.open_un0rick("/dev/ttyUSB0", backend=be)
    with pytest.raises(ParameterError, match=r"freq = 16000000.0 Hz is outside \(0, 8000000\]"):
        un0rick.open_un0rick(URL, backend=be, freq=16e6)
    with pytest.raises(TransportError, match="cannot open the un0rick"):
        un0rick.open_un0rick(URL, backend=FtdiBackend())     # an empty bus
    with pytest.raises(ParameterError, match="bcd_device = 0x0500"):
        FtdiChip(0x6010, 0x0500, product="x")


def test_un0usb_prefix_url_and_serial_selection():
    emu1, emu2 = (un0rick_emulator.Un0rickEmulator(lambda i: np.zeros(N)) for _ in range(2))
    emu2.regs[un0rick.ADDR["PONW"]] = 77
    be = FtdiBackend([un0rick_chip(emu1, serial="UN0A"), un0rick_chip(emu2, serial="UN0B")])
    dev = un0rick.open_un0rick("ftdi://ftdi:2232h:UN0B/", backend=be)
    try:
        assert dev.read_register("PONW") == [77]
    finally:
        dev.close()


def test_the_chip_flags_what_the_fpga_would_get_wrong():
    """pyftdi at 15 MHz (above the FPGA's 8 MHz): the emulated slave records every transaction."""
    emu, chip, be = board()
    ctrl = SpiController(cs_count=1)
    with ftdi.usb_backend(be):
        ctrl.configure(URL)
    try:
        port = ctrl.get_port(cs=0, freq=15e6, mode=0)
        port.exchange(un0rick.encode_control(False, False, 1, un0rick.ADDR["AUTHOR"]), 2)
        errors = chip.ports[1].spi.errors
        assert errors and "above the FPGA's 8 MHz" in str(errors[0])
    finally:
        ctrl.close()


def test_mpsse_bad_command_echo_and_gpio_read_back():
    emu, chip, be = board()
    f = Ftdi()
    with ftdi.usb_backend(be):
        f.open_mpsse_from_url(URL, direction=0x8B, initial=0x08)
    try:
        f.write_data(bytes((0xAB, Ftdi.SEND_IMMEDIATE)))
        assert bytes(f.read_data_bytes(2, 4)) == b"\xfa\xab"     # AN_108 "bad command"
        f.write_data(bytes((Ftdi.SET_BITS_LOW, 0x88, 0x8B, Ftdi.GET_BITS_LOW, Ftdi.SEND_IMMEDIATE)))
        # outputs read back as driven (0x88), the inputs MISO (bit 2) and bits 4..6 read pulled up
        assert f.read_data_bytes(1, 4)[0] == 0x88 | 0x04 | 0x70
        assert emu.logic_gpio.edges == 0 and emu.logic_gpio.asserted   # BDBUS7 driven high: logic in reset
    finally:
        f.close()


def test_baud_divisor_decoding_inverts_pyftdi():
    """The chip's decoding of SET_BAUDRATE against pyftdi's own encoder, both chip kinds."""
    for bcd, port in ((0x0600, 1), (0x0700, 2)):
        f = Ftdi()
        chip = FtdiChip(0x6001 if bcd == 0x0600 else 0x6010, bcd, product="t")
        be = FtdiBackend([chip])
        with ftdi.usb_backend(be):
            f.open_from_url(f"ftdi://ftdi:{'232r' if bcd == 0x0600 else '2232h'}/{port}")
        try:
            for baud in (9600, 115200, 460800, 1_000_000, 2_000_000, 3_000_000):
                actual, value, index = f._convert_baudrate(baud)
                assert decode_baud_divisor(value, index, h_series=bcd == 0x0700) == pytest.approx(actual, rel=1e-3)
                assert f.set_baudrate(baud) == actual
                assert chip.ports[port - 1].baud == pytest.approx(actual, rel=1e-3)
        finally:
            f.close()


def test_unknown_vendor_request_stalls_and_bulk_in_carries_status_bytes():
    import usb.core
    chip = ft2232h()
    be = FtdiBackend([chip])
    dev = usb.core.find(idVendor=0x0403, idProduct=0x6010, backend=be)
    with pytest.raises(usb.core.USBError, match="Pipe error"):
        dev.ctrl_transfer(0x40, 0x55, 0, 1, b"")
    assert bytes(dev.ctrl_transfer(0xC0, 0x05, 0, 1, 2)) == b"\x01\x60"      # modem status
    assert bytes(dev.read(0x81, 512)) == b"\x01\x60"                        # nothing pending
    usb.util.dispose_resources(dev)


def test_pyftdi_and_pyusb_are_imported_only_when_a_device_is_opened():
    """Importing the packages and the driver modules loads neither; ultrasound never imports them."""
    import ast
    import subprocess
    import sys
    from pathlib import Path

    code = ("import sys, acquisition, robots, acquisition.devices.un0rick, acquisition.devices.ftdi, "
            "robots.epos2.usb\n"
            "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('pyftdi', 'usb'))\n"
            "print(bad)")
    root = Path(__file__).resolve().parents[2]
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=root,
                       env={"PYTHONPATH": str(root), "PATH": "/usr/bin:/bin"})
    assert r.returncode == 0 and r.stdout.strip() == "[]", r.stderr + r.stdout
    for f in sorted((root / "ultrasound").rglob("*.py")):
        for node in ast.walk(ast.parse(f.read_text())):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import) else
                     [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            assert not any(n.split(".")[0] in ("pyftdi", "usb") for n in names), f"{f} imports {names}"


def test_listed_urls_open_the_board_they_name():
    """list_urls gives pyftdi's URLs (serial, else bus:address); each channel-B URL opens its own board."""
    from acquisition.devices.ftdi_emulator import ft232r
    emus = [un0rick_emulator.Un0rickEmulator(lambda i: np.zeros(N)) for _ in range(2)]
    for k, e in enumerate(emus):
        e.regs[un0rick.ADDR["PONW"]] = 40 + k
    be = FtdiBackend([un0rick_chip(emus[0]), un0rick_chip(emus[1], serial="UN0B"),
                      ft232r(pid=0xA8B0, product="EPOS2")])
    urls = ftdi.list_urls(be, products=((0x0403, 0xA8B0, "epos2"),))
    bus = f"{be.bus:x}"
    assert urls == [(f"ftdi://ftdi:2232:{bus}:1/1", "(Dual RS232-HS)"), (f"ftdi://ftdi:2232:{bus}:1/2", "(Dual RS232-HS)"),
                    ("ftdi://ftdi:2232:UN0B/1", "(Dual RS232-HS)"), ("ftdi://ftdi:2232:UN0B/2", "(Dual RS232-HS)"),
                    (f"ftdi://ftdi:epos2:{bus}:3/1", "(EPOS2)")]
    for url, ponw in ((urls[1][0], 40), (urls[3][0], 41)):
        dev = un0rick.open_un0rick(url, backend=be)
        try:
            assert dev.read_register("PONW") == [ponw]
        finally:
            dev.close()


def test_rhinous_acquire_records_an_un0rick_over_the_usb_stack(tmp_path, capsys, monkeypatch):
    """`rhinous acquire --device un0rick --url ftdi://...` through the CLI's FTDI factory, pyftdi and
    pyusb, the emulated FT2232H and the FPGA emulator: the recorded lines are the board's codes."""
    from fusion.cli import _devices, main

    rng = np.random.default_rng(5)
    lines = rng.integers(0, 1024, (4, N))
    emu, _, be = board(lambda i: (lines[i % 4] - 512) / 512.0)
    monkeypatch.setitem(_devices.FTDI_OPENERS, "un0rick", (__name__, "_open_on_emulated_bus"))
    globals()["_open_on_emulated_bus"] = lambda url: un0rick.open_un0rick(url, backend=be)
    out = tmp_path / "run"
    assert main(["acquire", "--device", "un0rick", "--url", URL, "--lines", "4", "--records", "2",
                 "--out", str(out), "--quiet"]) == 0
    with open_run(out / "run.h5") as run:
        data = run["un0rick"].read()
    assert data.shape[0] == 2 and data.dtype == np.uint16
    ram = np.asarray(emu.ram[:4 * N]).reshape(4, N)                  # the last acquisition, as stored
    assert np.array_equal(data[1].reshape(4, N), ram & 0x3FF)
    assert np.array_equal((ram >> 10) & 3, np.arange(4)[:, None] % 4 + 0 * ram)   # the line bits went over USB
    assert data[1].std() > 100                                       # the random lines, not a constant
