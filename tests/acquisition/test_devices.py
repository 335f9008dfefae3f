"""Drivers against their emulators over real transports (pyserial pseudo-terminals, virtual links)."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from acquisition.devices import scip, scip_emulator, ultratek, ultratek_emulator, un0rick, un0rick_emulator
from acquisition.errors import DeviceUnplugged, ProtocolError, TransportTimeout
from acquisition.transport import SerialTransport, pty_pair, virtual_pair
from ultrasound.errors import ParameterError, ShapeError


def wait_for(cond, timeout=20.0):
    """Poll ``cond`` until true or ``timeout`` s (generous: the machines are shared)."""
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.005)
    return True


def serve_in_thread(emu, transport):
    """Serve ``emu`` on ``transport`` in a daemon thread; returns ``halt()`` (stops and joins it)."""
    stop = threading.Event()
    th = threading.Thread(target=emu.serve, args=(transport, stop), daemon=True)
    th.start()

    def halt():
        stop.set()
        th.join(5)
    return halt


@pytest.fixture
def lidar():
    """A UTM-30LX emulator served on a pty master; the driver opens the slave with pyserial."""
    master, path = pty_pair("utm30lx")
    emu = scip_emulator.ScipEmulator(start_ms=1000)
    halt = serve_in_thread(emu, master)
    drv = scip.UTM30LX(SerialTransport(path), timeout=10.0)
    yield drv, emu
    halt()
    drv.close()
    master.close()


def test_scip_spec_examples_and_checksum():
    assert scip.decode(b"CB") == 1234 and scip.decode(b"1Dh") == 5432 and scip.decode(b"m2@0") == 16_000_000
    assert scip.encode(1234, 2) == b"CB" and scip.encode(5432, 3) == b"1Dh" and scip.encode(16_000_000, 4) == b"m2@0"
    assert chr(scip.checksum(b"00")) == "P" and chr(scip.checksum(b"99")) == "b"
    v = np.random.default_rng(1).integers(0, 1 << 18, 1081)
    np.testing.assert_array_equal(scip.decode_values(scip.encode_values(v, 3), 3), v)
    with pytest.raises(ProtocolError):
        scip.decode(b"C\x7f")
    with pytest.raises(ParameterError):
        scip.encode(4096, 2)


def test_lidar_round_trip(lidar):
    drv, emu = lidar
    params = drv.parameters()
    assert params["ARES"] == 1440 and params["AFRT"] == 540 and params["AMAX"] == 1080
    with pytest.raises(ProtocolError, match="laser is off"):
        drv.scan()
    drv.laser_on()
    s = drv.scan()
    assert s.ranges.shape == (1081,)
    np.testing.assert_array_equal(s.raw, emu.ranges_mm(0, 1080))
    # analytic check: the ray at step 540 (front, +x) hits the r = 1.5 m wall at x = 1.5 - 0.3 ... from (0.3, -0.2)
    px, py = emu.position
    assert s.ranges[540] == pytest.approx(np.sqrt(1.5**2 - py**2) - px, abs=1e-3)
    assert s.angles[0] == pytest.approx(-135 * np.pi / 180) and s.angles[-1] == pytest.approx(135 * np.pi / 180)
    part = drv.scan(100, 200, 3)
    assert part.ranges.shape == (34,)
    emu.set_clock_ms(scip.TIMESTAMP_WRAP_MS - 30)                # the 24-bit clock wraps in 30 ms
    drv.start_continuous(scans=4)
    stamps = [drv.read_scan().timestamp_ms for _ in range(4)]
    assert np.all(np.diff(stamps) == 25)                           # unwrapped across 2**24 ms, 40 Hz
    assert stamps[-1] > scip.TIMESTAMP_WRAP_MS
    drv.start_continuous()
    drv.read_scan()
    drv.stop()
    assert not emu.laser and emu._stream is None
    offset = drv.time_sync(2)
    assert np.isfinite(offset)
    drv.reset()
    with pytest.raises(ParameterError):
        drv.scan(10, 5)


def test_lidar_unplug_is_a_clear_error():
    master, path = pty_pair()
    drv = scip.UTM30LX(SerialTransport(path), timeout=0.3)
    with pytest.raises(TransportTimeout):
        drv.laser_on()                    # nobody answers
    master.close()
    with pytest.raises(DeviceUnplugged):
        drv.laser_on()
    drv.close()


@pytest.fixture(scope="module")
def simulated_un0rick():
    emu = un0rick_emulator.Un0rickEmulator()
    drv = un0rick.Un0rick(emu, config_gpio=emu.config_gpio, logic_gpio=emu.logic_gpio, sleep=lambda s: None)
    return emu, drv


def test_un0rick_returns_the_simulated_ascan_bit_exactly(simulated_un0rick):
    from ultrasound.array import LinearArray
    from ultrasound.simulate import ReceiveWindow, transmit

    emu, drv = simulated_un0rick
    gains = np.linspace(100, 900, 32).astype(int)
    drv.set_tgc(gains)
    drv.set_timings(ponw=16)
    lines = drv.acquire(2)
    # independent truth: the simulator's A-scan, the TGC and the 10-bit offset-binary ADC
    probe = LinearArray(1, 6e-3, 3.5e6, element_width=6e-3)
    rf = transmit(probe, np.zeros(1), [[0.05, 0, 0], [0.10, 0, 0]], [1.0, 0.5],
                  window=ReceiveWindow(1480.0, 63.75e6, 16384))[0].astype(np.float64)
    g_db = -4.5 + 48.0 * gains[np.arange(16384) // 512] / 1023.0      # acq.v: 32 segments of 512 samples
    vpu = 0.05 / np.max(np.abs(rf))
    expect = np.clip(np.rint(512 + 512 * rf * vpu * 10 ** (g_db / 20)), 0, 1023).astype(np.uint16)
    np.testing.assert_array_equal(lines[0], expect)
    np.testing.assert_array_equal(lines[1], expect)
    # the echo of the 5 cm reflector arrives at 2 * 0.05 / 1480 s
    env = np.abs(un0rick.codes_to_volts(lines[0]))
    k = np.argmax(env[: int(0.08 * 2 / 1480 * 63.75e6)])
    assert k / 63.75e6 == pytest.approx(2 * 0.05 / 1480, abs=1e-6)
    assert np.all(drv.pmod == 0)
    rec = drv.read(n_lines=1)
    assert rec.payload.shape == (1, 16384) and rec.metadata["registers"]["PONW"] == [16]
    assert rec.metadata["registers"]["DACGAIN"] == gains.tolist() and rec.metadata["author"] == 1


def test_un0rick_driver_checks(simulated_un0rick):
    emu, drv = simulated_un0rick
    with pytest.raises(ParameterError, match="DACGAIN = 1024"):
        drv.write_register("DACGAIN", 1024)
    with pytest.raises(ParameterError, match="not writable"):
        drv.write_register("ACQDONE", 1)
    with pytest.raises(ShapeError):
        drv.set_tgc(np.zeros(31))
    with pytest.raises(ParameterError, match="n_lines"):
        drv.acquire(33)
    with pytest.raises(ProtocolError, match="read-only"):
        emu.exchange(un0rick.encode_control(True, False, 1, 0xF0) + b"\x00\x01")
    drv.write_register("LED1", 1)
    drv.reset()
    assert emu.regs[0x63] == 0                  # the logic reset cleared the registers
    assert emu.logic_gpio.edges == 1 and not emu.logic_gpio.asserted and emu.config_gpio.edges == 0
    slow = un0rick_emulator.Un0rickEmulator(lambda i: np.zeros(16384), busy_polls=10**9)
    with pytest.raises(TransportTimeout, match="not done"):
        un0rick.Un0rick(slow).acquire(1, timeout=0.05)
    lying = un0rick_emulator.Un0rickEmulator(lambda i: np.zeros(16384))
    orig = lying.exchange
    lying.exchange = lambda out, readlen=0: (bytes(b | 0x80 if i % 2 == 0 else b for i, b in
                                                   enumerate(orig(out, readlen))) if readlen > 64 else orig(out, readlen))
    with pytest.raises(ProtocolError, match="bit 15 set"):
        un0rick.Un0rick(lying).acquire(1)


def test_ultratek_round_trip_over_virtual_link():
    host, dev = virtual_pair("compactpulser")
    emu = ultratek_emulator.CompactPulserEmulator(padding=2)
    halt = serve_in_thread(emu, dev)
    with ultratek.CompactPulser(host, timeout=10.0) as p:
        p.configure(voltage=300, frequency=4e6, damping=3, mode=0, trigger=0, lowpass=7, highpass=1,
                    gain=-40, confirm=True)
        p.start()
        with pytest.raises(ParameterError, match=r"pulse voltage V400 is outside \[40, 300\] V"):
            p.configure(voltage=400)
        assert wait_for(lambda: emu.accepted == 9)
        assert emu.state == {"V": 300, "W": 125, "P": 500, "D": 3, "M": 0, "T": 0, "L": 7, "H": 1, "G": -40}
        assert emu.pulsing and p.prf == 5000.0
        assert {k: p.query(k) for k in "GVHL"} == {"G": -40, "V": 300, "H": 1, "L": 7}
        assert p.filter_cutoff("H", 1) == 0.8e6 and p.filter_cutoff("L", 7) is None
        emu.state["V"] = 250                      # the device no longer holds what was sent
        with pytest.raises(ProtocolError, match="sent V300, the device reports V=250"):
            p.confirm()
    assert wait_for(lambda: not emu.pulsing) and emu.rejected == 0       # close() stopped the pulser
    halt()


def test_virtual_unplug():
    host, dev = virtual_pair()
    dev.unplug()
    with pytest.raises(DeviceUnplugged, match="unplugged"):
        host.write(b"V1\r")
    with pytest.raises(DeviceUnplugged):
        host.read(1, 0.1)


# ------------------------------------------------------------------ the device contract
def _device_cases():
    """(name, open_device, cleanup) for every device class: real drivers over their emulators,
    the simulated array device and the simulated encoder."""
    from acquisition import SimulatedArrayDevice, SimulatedEncoder

    def un0rick_dev():
        emu = un0rick_emulator.Un0rickEmulator(lambda i: np.sin(np.arange(16384) * 0.3 + i))
        return un0rick.Un0rick(emu, n_lines=2), lambda: None

    def un0rick_usb_dev():
        """The same driver opened from a pyftdi URL over the FT2232H emulated at the USB level."""
        from pyftdi.usbtools import UsbTools

        from acquisition.devices.ftdi_emulator import FtdiBackend, un0rick_chip
        emu = un0rick_emulator.Un0rickEmulator(lambda i: np.sin(np.arange(16384) * 0.3 + i))
        dev = un0rick.open_un0rick("ftdi://ftdi:2232h/2", backend=FtdiBackend([un0rick_chip(emu)]), n_lines=2)

        def cleanup():
            dev.close()
            UsbTools.release_all_devices()
            UsbTools.flush_cache()
        return dev, cleanup

    def lidar_dev():
        host, dev = virtual_pair("contract-utm30lx")
        halt = serve_in_thread(scip_emulator.ScipEmulator(), dev)
        return scip.UTM30LX(host, timeout=10.0), lambda: (halt(), dev.close())

    def sim_dev():
        d = SimulatedArrayDevice("demo-tank", n_samples=400)
        d.arm()
        return d, lambda: None

    def encoder_dev():
        return SimulatedEncoder(speed=0.01, metres_per_count=1e-4, rate=100.0), lambda: None

    return {"un0rick": un0rick_dev, "un0rick-usb": un0rick_usb_dev, "utm30lx": lidar_dev, "simulated-array": sim_dev, "encoder": encoder_dev}


@pytest.mark.parametrize("name", list(_device_cases()))
def test_every_device_implements_the_device_contract(tmp_path, name):
    """Each device is a Device, its records match what describe() declares, and pump records them."""
    import inspect

    from acquisition import Device, Recorder, RFStreamInfo, open_run, pump

    dev, cleanup = _device_cases()[name]()
    try:
        assert isinstance(dev, Device)
        assert list(inspect.signature(dev.read).parameters)[0] == "timeout"
        desc = dev.describe()
        assert set(desc) == {"dtype", "shape", "units", "description", "attrs"}
        r = dev.read(timeout=5.0)
        assert r.stream == dev.stream
        assert r.payload.dtype == np.dtype(desc["dtype"]) and r.payload.shape == tuple(desc["shape"])
        if "rf_schema" in desc["attrs"]:        # RF devices state the RF stream schema
            info = RFStreamInfo.from_attrs(desc["attrs"])
            assert (info.n_channels, info.n_samples, info.dtype) == (*r.payload.shape[-2:], r.payload.dtype.name)
            assert info.stream == dev.stream
        rec = Recorder(tmp_path / "run")
        rec.add_stream(dev.stream, **desc)
        stats = pump(lambda: dev, rec, dev.stream, n_records=3, read_timeout=5.0)
        assert stats.records == 3 and rec.last_seq(dev.stream) == 2
        rec.close()
    finally:
        cleanup()
    with open_run(tmp_path / "run" / "run.h5") as run:
        assert len(run[dev.stream]) == 3


def test_the_pulser_only_device_is_not_a_record_device():
    """The CompactPulser answers queries but yields no records, so it is not a Device (nothing to pump)."""
    from acquisition import Device
    host, dev = virtual_pair()
    p = ultratek.CompactPulser(host)
    assert not isinstance(p, Device)
    p.close()
    dev.close()
