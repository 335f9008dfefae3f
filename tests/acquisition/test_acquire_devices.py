"""``rhinous acquire`` on the real-device drivers: emulated, over a real pseudo-terminal port, through
the FTDI factory; the new Device adapters; the one-line errors; recovery of a killed run."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from acquisition import Device, open_recording, open_run
from acquisition.devices import scip_emulator, ultratek, ultratek_emulator, un0rick, un0rick_emulator
from acquisition.errors import ProtocolError
from acquisition.ports import emulated_port, open_serial_port, serve_in_thread
from acquisition.pulser_settings import PulserSettingsDevice
from acquisition.transport import pty_pair
from fusion.cli import main
from ultrasound.errors import ParameterError

ROOT = Path(__file__).resolve().parents[2]


def acquire(tmp_path, *argv):
    return main(["acquire", *argv, "--out", str(tmp_path / "run"), "--quiet"])


def inspect_json(run, capsys):
    capsys.readouterr()
    assert main(["inspect", str(run), "--json", "--verify"]) == 0
    return json.loads(capsys.readouterr().out)


@pytest.mark.parametrize("device, extra, stream, shape", [
    ("un0rick", ["--lines", "2", "--tgc", "600"], "un0rick", [2, 16384]),
    ("compactpulser", ["--voltage", "250", "--frequency", "5e6", "--lowpass", "3", "--highpass", "1",
                       "--receiver-gain", "120", "--prf", "1000", "--period", "0.01"], "pulser", [4]),
    ("hokuyo", [], "lidar", [1081]),
    ("epos2", ["--period", "0.005"], "epos2", [3]),
])
def test_each_device_emulated_gives_a_run_file_inspect_reads(tmp_path, capsys, device, extra, stream, shape):
    n = 4
    assert acquire(tmp_path, "--device", device, "--emulate", "--records", str(n), *extra) == 0
    out = capsys.readouterr().out
    assert f"{stream}: {n} records" in out and "(emulated)" in out
    info = inspect_json(tmp_path / "run", capsys)
    assert info["verified"] and list(info["streams"]) == [stream]
    s = info["streams"][stream]
    assert (s["records"], s["shape"], s["seq_first"], s["seq_last"], s["gaps"]) == (n, shape, 0, n - 1, [])
    assert info["metadata"]["metadata"]["device"] == device and info["metadata"]["metadata"]["url"] == "emulated"
    with open_run(tmp_path / "run" / "run.h5") as run:
        v = run[stream]
        data = v.read()
        if device == "un0rick":        # the settings written are the settings recorded
            with open_recording(tmp_path / "run") as rec:
                assert rec[stream].rf.n_channels == 2 and rec[stream].rf.device == "un0rick"
            meta = v.metadata(0)
            assert meta["registers"]["DACGAIN"] == [600] * 32
            assert data.dtype == np.uint16 and data.max() <= 1023 and data.std() > 0
        elif device == "compactpulser":     # G, V, H, L as the pulser reports them
            np.testing.assert_array_equal(data, np.tile([120, 250, 1, 3], (n, 1)))
            meta = v.metadata(0)
            assert meta["sent"]["W"] == 100 and meta["sent"]["P"] == 100 and meta["prf_hz"] == 1000.0
        elif device == "hokuyo":            # the emulator's ray-circle ranges, 25 ms apart on its clock
            truth = scip_emulator.ScipEmulator().ranges_mm(0, 1080)
            np.testing.assert_array_equal(data, np.tile(truth, (n, 1)))
            np.testing.assert_allclose(np.diff(v.read("t_device")), 0.025, atol=1e-9)
        else:                               # a booted EPOS2: at rest, switch on disabled (0x0140)
            np.testing.assert_array_equal(data, np.tile([0, 0, 0x0140], (n, 1)))
            assert v.metadata(0)["state"] == "switch on disabled"


def test_hokuyo_over_a_real_serial_port(tmp_path, capsys):
    """--url PORT: the driver opens a pseudo-terminal with pyserial, the emulator serves the master.

    The sensor was left streaming by an earlier session: acquire stops it first (QT) and
    leaves it stopped, laser off."""
    master, path = pty_pair("utm30lx")
    stop = threading.Event()
    emu = scip_emulator.ScipEmulator()
    assert emu.feed(b"MD0000108001000\n").startswith(b"MD0000108001000\n00")
    th = threading.Thread(target=emu.serve, args=(master, stop), daemon=True)
    th.start()
    time.sleep(0.1)                                  # scans of the old stream are waiting on the port
    try:
        assert acquire(tmp_path, "--device", "hokuyo", "--url", path, "--records", "3") == 0
        assert emu._stream is None and not emu.laser
    finally:
        stop.set()
        th.join(5)
        master.close()
    assert "acquired 3 scans of lidar from hokuyo" in capsys.readouterr().out
    info = inspect_json(tmp_path / "run", capsys)
    assert info["streams"]["lidar"]["records"] == 3 and info["metadata"]["metadata"]["url"] == path


def test_ftdi_urls_go_through_the_factory(tmp_path, capsys, monkeypatch):
    """An ftdi:// URL calls open_un0rick(url) when it exists; without it, one line naming what is missing."""
    import acquisition.devices as devices
    from fusion.cli import _devices

    monkeypatch.setitem(_devices.FTDI_OPENERS, "un0rick", ("acquisition.devices", "no_such_opener"))
    assert acquire(tmp_path, "--device", "un0rick", "--url", "ftdi://ftdi:2232h/2", "--records", "1") == 1
    err = capsys.readouterr().err
    assert "ftdi:// URLs need acquisition.devices.no_such_opener" in err and "pip install pyftdi" in err
    seen = []

    def fake_open(url, backend=None):
        seen.append(url)
        emu = un0rick_emulator.Un0rickEmulator(lambda i: np.zeros(16384))
        return un0rick.Un0rick(emu)
    monkeypatch.setattr(devices, "fake_open_un0rick", fake_open, raising=False)
    monkeypatch.setitem(_devices.FTDI_OPENERS, "un0rick", ("acquisition.devices", "fake_open_un0rick"))
    assert acquire(tmp_path, "--device", "un0rick", "--url", "ftdi://ftdi:2232h/2", "--records", "2") == 0
    assert seen == ["ftdi://ftdi:2232h/2"]
    assert inspect_json(tmp_path / "run", capsys)["streams"]["un0rick"]["records"] == 2


@pytest.mark.parametrize("argv, match", [
    (["--device", "sonar", "--emulate"], "--device 'sonar' is not one of sim, un0rick, compactpulser, hokuyo, epos2"),
    (["--device", "hokuyo"], "--device hokuyo needs --url PORT"),
    (["--device", "hokuyo", "--emulate", "--url", "loop://"], "give --url or --emulate, not both"),
    (["--device", "hokuyo", "--url", "ftdi://ftdi:2232h/2"], "is an FTDI URL; this device takes a serial port"),
    (["--device", "compactpulser", "--url", "nosuch://x"], "cannot open serial port 'nosuch://x'"),
    (["--device", "un0rick", "--url", "/dev/ttyUSB0"], "--device un0rick takes an ftdi:// URL"),
    (["--device", "hokuyo", "--emulate", "--voltage", "200"],
     r"--voltage does not apply to --device hokuyo \(its options: --baudrate"),
    (["--device", "hokuyo", "--emulate", "--node", "0"], "--node does not apply to --device hokuyo"),
    (["--device", "sim", "--emulate"], "--device sim is simulated: it takes no --url and no --emulate"),
    (["--device", "epos2", "--emulate", "--scene", "demo-tank"], "--scene does not apply to --device epos2"),
    (["--device", "compactpulser", "--emulate", "--prf", "15"], "--prf 15 Hz must be a multiple of 10 Hz"),
    (["--device", "compactpulser", "--emulate", "--voltage", "500"], r"pulse voltage V500 is outside \[40, 300\] V"),
    (["--device", "un0rick", "--emulate", "--lines", "40"], r"--lines 40 is outside \[1, 32\] lines"),
    (["--device", "un0rick", "--emulate", "--tgc", "2000"], r"--tgc 2000 is outside \[0, 1023\]"),
    (["--device", "epos2", "--emulate", "--node", "200"], r"--node 200 is outside \[0, 127\]"),
    (["--device", "epos2", "--emulate", "--period", "-1"], "--period -1.0 s must be finite and >= 0"),
    (["--device", "hokuyo", "--emulate", "--on-unplug", "retry"], "policy mode 'retry' must be 'error' or 'reconnect'"),
    (["--device", "hokuyo", "--emulate", "--records", "0"], "--records 0 must be >= 1"),
])
def test_bad_devices_urls_and_options_are_one_line_errors(tmp_path, capsys, argv, match):
    import re
    records = [] if "--records" in argv else ["--records", "1"]
    assert acquire(tmp_path, *argv, *records) == 1
    err = capsys.readouterr().err
    assert err.startswith("rhinous acquire: error: ") and err.count("\n") == 1 and re.search(match, err), err
    assert not (tmp_path / "run" / "journal").exists()


def test_pulser_settings_device_is_a_device_and_catches_a_changed_setting():
    emu = ultratek_emulator.CompactPulserEmulator(padding=2)
    p = ultratek.CompactPulser(emulated_port(serve_in_thread(emu), "pulser"))
    p.configure(voltage=180, gain=-40, lowpass=7)
    dev = PulserSettingsDevice(p, period=0.0)
    try:
        assert isinstance(dev, Device)
        desc = dev.describe()
        r = dev.read(timeout=5.0)
        assert r.payload.dtype == np.dtype(desc["dtype"]) and r.payload.shape == desc["shape"]
        assert dict(zip(desc["attrs"]["fields"], r.payload.tolist())) == {"G": -40, "V": 180, "H": 0, "L": 7}
        emu.state["V"] = 40                      # the pulser was reset behind the driver's back
        with pytest.raises(ProtocolError, match="sent V180, the device reports V=40"):
            dev.read(timeout=5.0)
    finally:
        dev.close()
    assert emu.state["P"] == 0                   # closing stopped the pulsing
    with pytest.raises(ParameterError, match="period"):
        PulserSettingsDevice(p, period=-1.0)


def test_drive_sampler_follows_a_profile_move():
    """The sampler's position is the emulated drive's, during and after a profile-position move."""
    from acquisition.transport import virtual_pair
    from robots import Epos2, Epos2Emulator, Mode, SerialGateway, SerialV2Link, SimClock
    from robots.drive_sampler import DriveSampler

    clk = SimClock()
    host, devend = virtual_pair()
    emu = Epos2Emulator(clk)
    clk.register(emu)
    gw = SerialGateway(devend, [emu]).start()
    drive = Epos2(SerialV2Link(host), 0, clock=clk)
    s = DriveSampler(drive, period=0.0)
    try:
        assert isinstance(s, Device)
        drive.set_mode(Mode.PROFILE_POSITION)
        drive.enable()
        drive.move_to(4000, wait=True)
        r = s.read(timeout=1.0)
        pos, vel, sw = r.payload.tolist()
        assert abs(pos - 4000) <= 20 and pos == emu.read(0x6064, 0) and sw & 0x6F == 0x27 and sw & 0x400
        assert r.metadata["state"] == "operation enabled" and r.payload.shape == s.describe()["shape"]
    finally:
        gw.stop()
        s.close()


def test_open_serial_port_refuses_empty_and_ftdi_urls():
    with pytest.raises(ParameterError, match="is empty"):
        open_serial_port("")
    with pytest.raises(ParameterError, match="FTDI URL"):
        open_serial_port("ftdi://ftdi:2232h/1")
    t = open_serial_port("loop://")
    t.write(b"QT\n")
    assert t.read_until(b"\n", 1.0) == b"QT\n"
    t.close()


def test_recover_a_killed_emulated_device_run(tmp_path, capsys):
    """SIGKILL ``rhinous acquire --device hokuyo --emulate``; ``rhinous recover`` keeps the durable scans."""
    run = tmp_path / "run"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-c", "import sys; from fusion.cli import main; sys.exit(main())",
                             "acquire", "--device", "hokuyo", "--emulate", "--duration", "120", "--out", str(run),
                             "--quiet", "--fsync-every", "1"], env=env, cwd=str(tmp_path),
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    seg = run / "journal" / "lidar"
    deadline = time.monotonic() + 60
    try:
        while sum(f.stat().st_size for f in seg.glob("*")) < 20 * 4000 if seg.exists() else True:
            assert proc.poll() is None, proc.stderr.read().decode()
            assert time.monotonic() < deadline, "no scans journalled within 60 s"
            time.sleep(0.05)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    assert not (run / "run.h5").exists()
    assert main(["recover", str(run)]) == 0
    info = inspect_json(run, capsys)
    n = info["streams"]["lidar"]["records"]
    assert n >= 10 and info["streams"]["lidar"]["seq_last"] == n - 1
    with open_run(run / "run.h5") as f:
        np.testing.assert_array_equal(f["lidar"].read("data", n - 1), scip_emulator.ScipEmulator().ranges_mm(0, 1080))


# ------------------------------------------------------------------ rhinous devices
class _Port:
    def __init__(self, device, vid, pid, sn, description):
        self.device, self.vid, self.pid, self.serial_number, self.description = device, vid, pid, sn, description


def test_devices_lists_ports_and_ftdi_devices_with_their_likely_device(capsys, monkeypatch):
    from pyftdi.ftdi import Ftdi
    from pyftdi.usbtools import UsbDeviceDescriptor
    from serial.tools import list_ports

    monkeypatch.setattr(list_ports, "comports", lambda: [
        _Port("/dev/ttyUSB0", 0x067B, 0x2303, None, "USB-Serial Controller"),
        _Port("/dev/ttyACM0", 0x15D1, 0x0000, "H1102", "URG-Series USB Driver")])
    found = [(UsbDeviceDescriptor(0x0403, 0xA8B0, 1, 4, "EPOS2-77", None, "EPOS2"), 1),
             (UsbDeviceDescriptor(0x0403, 0x6010, 1, 5, "FT5ABC", None, "Dual RS232-HS"), 2)]
    monkeypatch.setattr(Ftdi, "list_devices", staticmethod(lambda url=None: found))
    assert main(["devices"]) == 0
    out = capsys.readouterr().out
    assert "serial ports: 2" in out and "FTDI devices: 2" in out
    assert ("/dev/ttyACM0  15D1:0000  sn H1102  URG-Series USB Driver  -> Hokuyo URG laser range finder "
            "(USB CDC): rhinous acquire --device hokuyo --url /dev/ttyACM0") in out
    assert "/dev/ttyUSB0  067B:2303  sn -  USB-Serial Controller\n" in out
    assert "--device epos2 --url ftdi://0x0403:0xa8b0:EPOS2-77/1" in out
    assert "un0rick candidate (SPI on channel B): rhinous acquire --device un0rick --url ftdi://0x0403:0x6010:FT5ABC/2" in out
    assert main(["devices", "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert [d["device"] for d in info["serial_ports"]] == ["hokuyo", None]
    assert [d["device"] for d in info["ftdi_devices"]] == ["epos2", "un0rick"] and info["ftdi_unavailable"] is None


def test_devices_without_pyftdi_or_a_usb_backend_says_so_in_one_line(capsys, monkeypatch):
    from pyftdi.ftdi import Ftdi
    from serial.tools import list_ports

    monkeypatch.setattr(list_ports, "comports", lambda: [])

    def no_backend(url=None):
        raise ValueError("No backend available")
    monkeypatch.setattr(Ftdi, "list_devices", staticmethod(no_backend))
    assert main(["devices"]) == 0
    out = capsys.readouterr().out
    assert "serial ports: none found" in out
    assert "FTDI devices: not listed: USB devices cannot be listed (ValueError: No backend available); " \
           "install a libusb back end" in out
    monkeypatch.setitem(sys.modules, "pyftdi.ftdi", None)      # import pyftdi.ftdi raises ImportError
    assert main(["devices"]) == 0
    assert "FTDI devices: not listed: pyftdi is not installed (pip install pyftdi pyusb)" in capsys.readouterr().out


def test_acquire_help_names_every_device_and_the_port_forms(capsys):
    with pytest.raises(SystemExit):
        main(["acquire", "--help"])
    text = capsys.readouterr().out
    for word in ("sim:", "un0rick:", "compactpulser:", "hokuyo:", "epos2:", "--url", "--emulate", "loop://",
                 "socket://host:port", "ftdi://", "rhinous devices"):
        assert word in text, word
