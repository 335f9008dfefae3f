"""EPOS2 over its USB port: pyftdi's serial back end on pyusb, an emulated FTDI UART, the SerialGateway.

The frames must be byte-identical to the serial path's (same codec, same command set);
the chip passes the bytes only at the EPOS2's line settings (1 Mbaud 8N1).
"""

from __future__ import annotations

import pytest

pytest.importorskip("pyftdi")
pytest.importorskip("usb")

from pyftdi.usbtools import UsbTools  # noqa: E402

from acquisition.devices.ftdi_emulator import FtdiBackend  # noqa: E402
from acquisition.errors import DeviceUnplugged, TransportError, TransportTimeout  # noqa: E402
from acquisition.transport import virtual_pair  # noqa: E402
from robots.clock import SimClock  # noqa: E402
from robots.epos2 import objects as od  # noqa: E402
from robots.epos2 import serial_v2 as sv2  # noqa: E402
from robots.epos2.driver import Epos2  # noqa: E402
from robots.epos2.driver_emulator import Epos2Emulator  # noqa: E402
from robots.epos2.objects import Cia402State, Mode  # noqa: E402
from robots.epos2.serial_v2_emulator import SerialGateway  # noqa: E402
from robots.epos2.usb import EPOS2_USB_URL, open_epos2_usb  # noqa: E402
from robots.epos2.usb_emulator import epos2_usb_chip  # noqa: E402
from ultrasound.errors import ParameterError  # noqa: E402


@pytest.fixture(autouse=True)
def hermetic_pyftdi():
    backends = UsbTools.BACKENDS
    UsbTools.release_all_devices()
    UsbTools.flush_cache()
    yield
    UsbTools.release_all_devices()
    UsbTools.flush_cache()
    assert UsbTools.BACKENDS == backends


def usb_rig(**chip_kw):
    clk = SimClock()
    emu = Epos2Emulator(clk)
    clk.register(emu)
    log = []
    chip = epos2_usb_chip(SerialGateway(None, [emu]), log=log, **chip_kw)
    return clk, emu, chip, FtdiBackend([chip]), log


def test_statusword_read_and_controlword_write_frames_equal_the_serial_path():
    clk, emu, chip, be, log = usb_rig()
    link = open_epos2_usb(EPOS2_USB_URL, backend=be, timeout=2.0)
    try:
        port = chip.ports[0]
        assert (port.baud, port.line, port.flow) == (1e6, (8, "N", 1), 0)     # what pyftdi set on the chip
        sw = int.from_bytes(link.read_raw(0, *od.STATUSWORD_IDX), "little")
        link.write_raw(0, *od.CONTROLWORD_IDX, (0x0006).to_bytes(2, "little"))
        sw2 = int.from_bytes(link.read_raw(0, *od.STATUSWORD_IDX), "little")
    finally:
        link.close()
    assert Cia402State.SWITCH_ON_DISABLED == od.state_from_statusword(sw)
    assert sw2 & 0x6F == 0x21                                  # ready to switch on
    usb_rx = b"".join(d for k, d in log if k == "rx")
    usb_tx = b"".join(d for k, d in log if k == "tx")
    # the same exchanges over the serial path (virtual link, gateway in its thread)
    clk2 = SimClock()
    emu2 = Epos2Emulator(clk2)
    clk2.register(emu2)
    host, dev = virtual_pair("epos2")
    spy = []
    gw = SerialGateway(dev, [emu2])
    handle = gw.handle

    def logged(chunk):
        spy.append(bytes(chunk))
        return handle(chunk)
    gw.handle = logged
    gw.start()
    try:
        ser = sv2.SerialV2Link(host, timeout=2.0)
        ser.read_raw(0, *od.STATUSWORD_IDX)
        ser.write_raw(0, *od.CONTROLWORD_IDX, (0x0006).to_bytes(2, "little"))
        ser.read_raw(0, *od.STATUSWORD_IDX)
    finally:
        gw.stop()
        host.close()
    expected = (sv2.read_object_request(0, 0x6041, 0) + sv2.write_object_request(0, 0x6040, 0, b"\x06\x00")
                + sv2.read_object_request(0, 0x6041, 0))
    assert usb_rx == b"".join(spy) == expected
    assert usb_rx[:3] == b"\x90\x02\x10"                      # EPOS2 ReadObject OpCode
    assert usb_tx == (sv2.read_object_response(0, sw.to_bytes(4, "little")) + sv2.write_object_response(0)
                      + sv2.read_object_response(0, sw2.to_bytes(4, "little")))


def test_the_driver_moves_the_motor_over_usb():
    clk, emu, chip, be, log = usb_rig()
    link = open_epos2_usb("ftdi://ftdi:epos2/1", backend=be, timeout=2.0)   # the product name pyftdi learnt
    try:
        d = Epos2(link, 0, clock=clk)
        d.set_mode(Mode.PROFILE_POSITION)
        d.enable()
        st = d.move_to(2500, wait=True)
        assert abs(st.position - 2500) <= 20
    finally:
        link.close()
    assert chip.ports[0].framing_errors == 0


def test_unplug_mid_exchange_raises_device_unplugged():
    clk, emu, chip, be, log = usb_rig()
    link = open_epos2_usb(backend=be, timeout=2.0)
    link.read_raw(0, *od.STATUSWORD_IDX)
    chip.unplug(after_bytes=5)                 # the answer frame is 14 bytes: cut inside it
    with pytest.raises(DeviceUnplugged, match="Errno 19"):
        link.read_raw(0, *od.STATUSWORD_IDX)
    link.close()
    with pytest.raises(TransportError, match="cannot open serial port"):
        open_epos2_usb(backend=be)


def test_wrong_line_rate_loses_the_bytes_and_times_out():
    """At 115200 baud the EPOS2 (1 Mbaud) sees framing errors and never answers."""
    from acquisition.devices.ftdi import open_usb_serial
    clk, emu, chip, be, log = usb_rig()
    t = open_usb_serial(EPOS2_USB_URL, 115200, backend=be, products=((0x0403, 0xA8B0, "epos2"),))
    link = sv2.SerialV2Link(t, timeout=0.3)
    try:
        with pytest.raises(TransportTimeout, match="no complete answer"):
            link.read_raw(0, *od.STATUSWORD_IDX)
    finally:
        link.close()
    assert chip.ports[0].framing_errors == 10 and log == []


def test_bad_urls_are_refused():
    clk, emu, chip, be, log = usb_rig()
    with pytest.raises(ParameterError, match=r"url = 'ftdi://0x0403:0xa8b0/2'"):
        open_epos2_usb("ftdi://0x0403:0xa8b0/2", backend=be)
    with pytest.raises(ParameterError, match=r"url = '/dev/ttyUSB0'"):
        open_epos2_usb("/dev/ttyUSB0", backend=be)
    with pytest.raises(TransportError, match="cannot open serial port"):
        open_epos2_usb(backend=FtdiBackend())          # nothing plugged in


def test_rhinous_acquire_samples_an_epos2_over_the_usb_stack(tmp_path, monkeypatch):
    """`rhinous acquire --device epos2 --url ftdi://...` through the CLI's FTDI factory, pyftdi, pyusb,
    the emulated FTDI UART and the SerialGateway: the sampled statusword is the drive's."""
    import numpy as np

    from acquisition import open_run
    from fusion.cli import _devices, main

    clk, emu, chip, be, log = usb_rig()
    monkeypatch.setitem(_devices.FTDI_OPENERS, "epos2", (__name__, "_open_on_emulated_bus"))
    globals()["_open_on_emulated_bus"] = lambda url: open_epos2_usb(url, backend=be, timeout=2.0)
    out = tmp_path / "run"
    assert main(["acquire", "--device", "epos2", "--url", EPOS2_USB_URL, "--records", "3", "--period", "0.001",
                 "--out", str(out), "--quiet"]) == 0
    with open_run(out / "run.h5") as run:
        data = run["epos2"].read()
    sw = emu.read(*od.STATUSWORD_IDX)
    assert data.shape == (3, 3) and sw == 0x0140                                   # switch on disabled
    assert np.all(data[:, 2] == sw)
    # what went over the emulated USB UART: EPOS2-set reads (opcode 0x10), never an EPOS4 0x60
    rx = [b for d, b in log if d == "rx"]
    assert rx and any(b"\x90\x02\x10" in b for b in rx) and not any(b"\x90\x02\x60" in b for b in rx)
