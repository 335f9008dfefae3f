"""The devices ``rhinous acquire`` records from: how each is opened, real or emulated.

One table (:data:`DEVICES`) names every ``--device``, its stream, its options and its
opener. An opener returns a :class:`Source`: the stream declaration, the run metadata and
``open()``, which :func:`acquisition.pump` calls for the first device and again after an
unplug. Real and emulated devices run the same driver code: serial devices get either a
real port (:func:`acquisition.ports.open_serial_port`, any pyserial URL) or
:func:`acquisition.ports.emulated_port` with the emulator behind it; ``ftdi://`` URLs go
through :func:`open_ftdi`, the one place that reaches for the pyftdi back ends.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field

from ultrasound.errors import ParameterError

__all__ = ["DEVICES", "Source", "open_source", "open_ftdi", "FTDI_OPENERS"]

#: ``--device`` -> (what it is, its own options). Options shared by all: --url, --emulate.
DEVICES = {
    "sim": ("simulated 14-channel phased-array pulser-receiver (RF)",
            ("scene", "realtime", "prf", "fs", "n_samples", "gain_db")),
    "un0rick": ("un0rick pulser-receiver over FTDI SPI (A-scan lines)", ("lines", "tgc")),
    "compactpulser": ("Ultratek CompactPulser over serial (settings snapshots)",
                      ("voltage", "pulse_width", "frequency", "damping", "lowpass", "highpass",
                       "receiver_gain", "prf", "period", "baudrate")),
    "hokuyo": ("Hokuyo UTM-30LX over serial, SCIP 2.0 (scans)", ("baudrate",)),
    "epos2": ("maxon EPOS2 over serial (MAXON SERIAL V2) or USB (position, velocity, statusword)",
              ("node", "period", "baudrate")),
}

#: ``--device`` -> (module, function) of the FTDI opener, ``opener(url, backend=None)``
FTDI_OPENERS = {"un0rick": ("acquisition.devices.un0rick", "open_un0rick"),
                "epos2": ("robots.epos2.usb", "open_epos2_usb")}

#: every device option (the ``dest`` of its flag) and the flag, for the error messages
OPTION_FLAGS = {"scene": "--scene", "realtime": "--realtime", "prf": "--prf", "fs": "--fs",
                "n_samples": "--n-samples", "gain_db": "--gain-db", "lines": "--lines", "tgc": "--tgc",
                "voltage": "--voltage", "pulse_width": "--pulse-width", "frequency": "--frequency",
                "damping": "--damping", "lowpass": "--lowpass", "highpass": "--highpass",
                "receiver_gain": "--receiver-gain", "period": "--period", "baudrate": "--baudrate",
                "node": "--node"}


@dataclass
class Source:
    """What ``rhinous acquire`` needs of a device: its stream and how to open it."""

    stream: str
    desc: dict
    open: object                     # () -> acquisition.device.Device
    metadata: dict = field(default_factory=dict)
    unit: str = "record"


def open_ftdi(device: str, url: str):
    """Open an FTDI device (``ftdi://`` URL) through its pyftdi opener, imported only now.

    Parameters
    ----------
    device : {"un0rick", "epos2"}
    url : str
        pyftdi URL, e.g. ``ftdi://ftdi:2232h/2`` (un0rick) or ``ftdi://0x0403:0xa8b0/1`` (EPOS2).

    Returns
    -------
    object
        What the opener returns: an :class:`acquisition.Un0rick` for the un0rick, a
        ``robots.epos2.link.Link`` (or an ``Epos2``) for the EPOS2.

    Raises
    ------
    ParameterError
        ``device`` has no FTDI interface, or the opener or pyftdi / pyusb are not installed.
    """
    if device not in FTDI_OPENERS:
        raise ParameterError(f"--device {device} has no ftdi:// interface (FTDI devices: "
                             f"{', '.join(FTDI_OPENERS)}); give it a serial port")
    module, name = FTDI_OPENERS[device]
    try:
        opener = getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError) as exc:
        raise ParameterError(f"ftdi:// URLs need {module}.{name} with pyftdi and pyusb installed "
                             f"(pip install pyftdi pyusb) and a libusb back end: {exc}") from None
    return opener(url)


def _check_options(args) -> None:
    allowed = set(DEVICES[args.device][1])
    given = [d for d in OPTION_FLAGS if d not in allowed and getattr(args, d, None) is not None
             and getattr(args, d) is not False]          # 0 and 0.0 are given values; False is an unset flag
    if given:
        own = ", ".join(OPTION_FLAGS[d] for d in DEVICES[args.device][1]) or "none"
        raise ParameterError(f"{', '.join(OPTION_FLAGS[d] for d in given)} does not apply to --device "
                             f"{args.device} (its options: {own}; and --url or --emulate)")


def _int_in(flag: str, value, lo: int, hi: int, unit: str = "") -> int:
    if value is None:
        return None
    if int(value) != value or not lo <= value <= hi:
        raise ParameterError(f"{flag} {value} is outside [{lo}, {hi}]{' ' + unit if unit else ''}")
    return int(value)


def _port(args, emulator_start, **settings):
    """The byte port of a serial device: the emulator's with --emulate, else --url's."""
    from acquisition.ports import emulated_port, open_serial_port
    if args.emulate:
        return emulated_port(emulator_start(), args.device)
    return open_serial_port(args.url, **settings)


def _baud(args, default: int) -> dict:
    b = default if args.baudrate is None else _int_in("--baudrate", args.baudrate, 50, 12_000_000, "bit/s")
    return {"baudrate": b}


def _reuse(first, opener):
    """``open()`` for pump: the device already opened (for describe) first, fresh ones after."""
    held = [first]

    def open_device():
        return held.pop() if held else opener()
    return open_device


# ------------------------------------------------------------------------ the devices
def _un0rick(args) -> Source:
    from acquisition.devices import un0rick, un0rick_emulator
    n_lines = _int_in("--lines", 1 if args.lines is None else args.lines, 1, un0rick.MAX_LINES, "lines")
    tgc = un0rick.default_tgc() if args.tgc is None else \
        [_int_in("--tgc", args.tgc, 0, 1023, "DAC code")] * un0rick.N_TGC

    def opener():
        if args.emulate:
            emu = un0rick_emulator.Un0rickEmulator()
            dev = un0rick.Un0rick(emu, config_gpio=emu.config_gpio, logic_gpio=emu.logic_gpio, n_lines=n_lines)
        else:
            if not args.url.lower().startswith("ftdi://"):
                raise ParameterError(f"--device un0rick takes an ftdi:// URL (e.g. ftdi://ftdi:2232h/2), "
                                     f"not {args.url!r}")
            dev = open_ftdi("un0rick", args.url)
            if not isinstance(dev, un0rick.Un0rick):
                raise ParameterError(f"open_un0rick({args.url!r}) returned a {type(dev).__name__}, "
                                     "not an acquisition.Un0rick")
            dev.n_lines = n_lines
        dev.set_tgc(tgc)
        return dev

    dev = opener()
    return Source(dev.stream, dev.describe(), _reuse(dev, opener), unit="record",
                  metadata={"lines": n_lines, "tgc": [int(g) for g in tgc]})


def _compactpulser(args) -> Source:
    from acquisition.devices import ultratek, ultratek_emulator
    from acquisition.pulser_settings import PulserSettingsDevice
    period = 1.0 if args.period is None else args.period
    rep = None
    if args.prf is not None:
        rep = args.prf / 10.0
        if rep != int(rep) or not 1 <= rep <= 500:
            raise ParameterError(f"--prf {args.prf:g} Hz must be a multiple of 10 Hz in [10, 5000] Hz "
                                 "(the CompactPulser's PRF is 10 P Hz, P = 1 .. 500)")
    settings = dict(voltage=args.voltage, pulse_width_ns=args.pulse_width, frequency=args.frequency,
                    damping=args.damping, lowpass=args.lowpass, highpass=args.highpass, gain=args.receiver_gain)

    def opener():
        port = _port(args, lambda: _serve(ultratek_emulator.CompactPulserEmulator()),
                     **{**ultratek.SERIAL_SETTINGS, **_baud(args, ultratek.SERIAL_SETTINGS["baudrate"])})
        pulser = ultratek.CompactPulser(port)
        try:
            pulser.configure(**settings, confirm=True)
            if rep is not None:
                pulser.start(int(rep))
            return PulserSettingsDevice(pulser, period=period)
        except BaseException:
            port.close()
            raise

    dev = opener()
    return Source(dev.stream, dev.describe(), _reuse(dev, opener), unit="snapshot",
                  metadata={"sent": dict(dev.pulser.settings), "prf_hz": dev.pulser.prf, "period_s": period})


def _serve(emulator):
    from acquisition.ports import serve_in_thread
    return serve_in_thread(emulator)


class _StopOnClose:
    """A UTM-30LX that is told to stop streaming (``QT``, laser off) before its port closes.

    :meth:`UTM30LX.close` only closes the port, which leaves a real sensor streaming scans
    into the next session's replies; on a link that is already gone the ``QT`` is skipped.
    """

    def __init__(self, lidar):
        self.lidar = lidar
        self.stream = lidar.stream
        self.params = lidar.params

    def describe(self) -> dict:
        return self.lidar.describe()

    def read(self, timeout: float):
        return self.lidar.read(timeout)

    def close(self) -> None:
        from acquisition.errors import ProtocolError, TransportError
        try:
            self.lidar.stop()
        except (TransportError, ProtocolError):
            pass
        finally:
            self.lidar.close()


def _hokuyo(args) -> Source:
    from acquisition.devices import scip, scip_emulator

    def opener():
        lidar = scip.UTM30LX(_port(args, lambda: _serve(scip_emulator.ScipEmulator()), **_baud(args, 115200)))
        try:
            lidar.stop()             # QT first: a sensor left streaming by an earlier session stops
            lidar.parameters()
            return _StopOnClose(lidar)
        except BaseException:
            lidar.close()
            raise

    dev = opener()
    return Source(dev.stream, dev.describe(), _reuse(dev, opener), unit="scan",
                  metadata={"params": dict(dev.params)})


def _epos2(args) -> Source:
    from robots.clock import WallClock
    from robots.drive_sampler import DriveSampler
    from robots.epos2.driver import Epos2
    from robots.epos2.driver_emulator import Epos2Emulator
    from robots.epos2.link import Link
    from robots.epos2.serial_v2 import SerialV2Link
    from robots.epos2.serial_v2_emulator import SerialGateway
    node = _int_in("--node", 0 if args.node is None else args.node, 0, 127)
    period = 0.01 if args.period is None else args.period
    clock = WallClock()

    def opener():
        if not args.emulate and args.url.lower().startswith("ftdi://"):
            got = open_ftdi("epos2", args.url)
            drive = got if isinstance(got, Epos2) else Epos2(got, node, clock=clock) if isinstance(got, Link) \
                else None
            if drive is None:
                raise ParameterError(f"open_epos2_usb({args.url!r}) returned a {type(got).__name__}, "
                                     "not a robots.epos2.link.Link or Epos2")
        else:
            port = _port(args, lambda: (lambda t: SerialGateway(t, [Epos2Emulator(clock)]).start().stop),
                         **_baud(args, 115200))
            drive = Epos2(SerialV2Link(port), node, clock=clock)
        return DriveSampler(drive, period=period)

    dev = opener()
    return Source(dev.stream, dev.describe(), _reuse(dev, opener), unit="sample",
                  metadata={"node_id": node, "period_s": period})


_OPENERS = {"un0rick": _un0rick, "compactpulser": _compactpulser, "hokuyo": _hokuyo, "epos2": _epos2}


def open_source(args) -> Source:
    """Check ``--device``, ``--url`` / ``--emulate`` and the device options; open the device.

    Raises
    ------
    ParameterError
        An unknown device (the message lists them), a missing or superfluous ``--url``,
        an option of another device, a value out of range.
    """
    if args.device not in DEVICES:
        raise ParameterError(f"--device {args.device!r} is not one of {', '.join(DEVICES)}")
    _check_options(args)
    if args.device == "sim":
        if args.url is not None or args.emulate:
            raise ParameterError("--device sim is simulated: it takes no --url and no --emulate")
        return None
    if args.emulate and args.url is not None:
        raise ParameterError("give --url or --emulate, not both")
    if not args.emulate and args.url is None:
        raise ParameterError(f"--device {args.device} needs --url PORT (a serial port such as /dev/ttyUSB0, "
                             "COM3, loop://, socket://host:port, or an ftdi:// URL for un0rick / epos2) "
                             "or --emulate")
    if args.period is not None and (not args.period >= 0 or args.period == float("inf")):
        raise ParameterError(f"--period {args.period} s must be finite and >= 0")
    return _OPENERS[args.device](args)
