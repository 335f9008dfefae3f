"""``rhinous devices [--json]``: the serial ports and FTDI devices present, and which
``rhinous acquire --device`` each likely is.

Serial ports come from :func:`serial.tools.list_ports.comports`; FTDI devices from pyftdi
(:meth:`pyftdi.ftdi.Ftdi.list_devices`, imported only here, with maxon's 0403:A8B0 added as a
custom product). Without pyftdi / pyusb or a libusb back end the FTDI part is one line
saying so. The guesses go by USB VID:PID (:data:`LIKELY`): 0403:A8B0 is a maxon EPOS2,
0403:6010 an FT2232H (the un0rick's chip, but also many other boards: a candidate only),
15D1:0000 a Hokuyo URG (USB CDC, a serial port). A CompactPulser sits behind an RS-232 or
USB-serial adapter and cannot be told by its VID:PID. Exit code 0, also when nothing is found.
"""

from __future__ import annotations

import json

__all__ = ["register", "run", "list_serial_ports", "list_ftdi_devices", "LIKELY"]

#: (VID, PID) -> (rhinous --device, what it is, ftdi:// interface or None)
LIKELY = {
    (0x0403, 0xA8B0): ("epos2", "maxon EPOS2 (USB)", 1),
    (0x0403, 0x6010): ("un0rick", "FT2232H: un0rick candidate (SPI on channel B)", 2),
    (0x15D1, 0x0000): ("hokuyo", "Hokuyo URG laser range finder (USB CDC)", None),
}


def _vidpid(vid, pid) -> str:
    return "-" if vid is None or pid is None else f"{vid:04X}:{pid:04X}"


def _guess(vid, pid) -> tuple[str | None, str]:
    dev, what, _ = LIKELY.get((vid, pid), (None, "", None))
    return dev, what


def list_serial_ports() -> list[dict]:
    """The serial ports present: ``port``, ``vid_pid``, ``serial_number``, ``description``,
    ``device`` (the likely ``--device`` or None) and ``likely`` (what it probably is)."""
    from serial.tools import list_ports

    out = []
    for p in sorted(list_ports.comports(), key=lambda p: p.device):
        dev, what = _guess(p.vid, p.pid)
        out.append({"port": p.device, "vid_pid": _vidpid(p.vid, p.pid), "serial_number": p.serial_number,
                    "description": p.description, "device": dev, "likely": what})
    return out


def list_ftdi_devices() -> tuple[list[dict], str | None]:
    """The FTDI devices pyftdi sees, and None; or ``[]`` and the one-line reason they cannot be listed.

    Each device: ``url`` (a pyftdi URL for ``rhinous acquire --url``), ``vid_pid``,
    ``serial_number``, ``description``, ``device``, ``likely``.
    """
    try:
        from pyftdi.ftdi import Ftdi
    except ImportError as exc:
        return [], f"pyftdi is not installed (pip install pyftdi pyusb): {exc}"
    try:
        try:
            Ftdi.add_custom_product(0x0403, 0xA8B0, "epos2")
        except ValueError:             # already added (a second call in the same process)
            pass
        found = Ftdi.list_devices()
    except ImportError as exc:
        return [], f"pyusb is not installed (pip install pyusb): {exc}"
    except Exception as exc:           # pyusb's NoBackendError / USBError, pyftdi's ValueError
        return [], (f"USB devices cannot be listed ({type(exc).__name__}: {exc}); install a libusb "
                    "back end (libusb-1.0) and check the USB permissions")
    out = []
    for desc, n_interfaces in found:
        dev, what = _guess(desc.vid, desc.pid)
        iface = LIKELY.get((desc.vid, desc.pid), (None, None, 1))[2] or 1
        sn = f":{desc.sn}" if desc.sn else ""
        out.append({"url": f"ftdi://0x{desc.vid:04x}:0x{desc.pid:04x}{sn}/{min(iface, max(n_interfaces, 1))}",
                    "vid_pid": _vidpid(desc.vid, desc.pid), "serial_number": desc.sn,
                    "description": desc.description, "interfaces": int(n_interfaces), "device": dev,
                    "likely": what})
    return out, None


def _line(name: str, d: dict) -> str:
    hint = f"  -> {d['likely']}: rhinous acquire --device {d['device']} --url {name}" if d["device"] else ""
    return (f"  {name}  {d['vid_pid']}  sn {d['serial_number'] or '-'}  "
            f"{d['description'] or '-'}{hint}")


def run(args) -> int:
    """``rhinous devices``: print (or ``--json``) the ports and FTDI devices present."""
    ports = list_serial_ports()
    ftdi, why = list_ftdi_devices()
    if args.json:
        print(json.dumps({"serial_ports": ports, "ftdi_devices": ftdi, "ftdi_unavailable": why}, indent=2))
        return 0
    print(f"serial ports: {len(ports) or 'none found'}")
    for d in ports:
        print(_line(d["port"], d))
    if why is not None:
        print(f"FTDI devices: not listed: {why}")
    else:
        print(f"FTDI devices: {len(ftdi) or 'none found'}")
        for d in ftdi:
            print(_line(d["url"], d))
    print("(a CompactPulser is on an RS-232 / USB-serial port: rhinous acquire --device compactpulser --url PORT)")
    return 0


def register(subparsers) -> None:
    """Add ``rhinous devices`` to the command line."""
    p = subparsers.add_parser("devices", help="list serial ports and FTDI devices and the rhinous device each "
                              "likely is",
                              description="List the serial ports (pyserial) and FTDI devices (pyftdi, if "
                              "installed) present, with VID:PID, serial number, description and the "
                              "`rhinous acquire --device` each likely is. Exit 0 also when none are found.")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(func=run)
