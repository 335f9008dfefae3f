"""The EPOS2's USB port through pyftdi on pyusb (host side): MAXON SERIAL V2 over an FTDI UART.

The EPOS2's USB port is an FTDI USB-to-UART chip (VID 0x0403, PID 0xA8B0) running at
1 Mbaud, 8 data bits, no parity, 1 stop bit; the MAXON SERIAL V2 frames
(:mod:`robots.epos2.serial_v2`) go through it unchanged. :func:`open_epos2_usb` opens it
with pyftdi's pyserial back end (:func:`acquisition.devices.ftdi.open_usb_serial`) and
returns the same :class:`~robots.epos2.serial_v2.SerialV2Link` the RS232 and
pseudo-terminal paths use. The device side is :mod:`robots.epos2.usb_emulator`.
"""

from __future__ import annotations

from ultrasound.errors import ParameterError

from .serial_v2 import SerialV2Link

__all__ = ["open_epos2_usb", "EPOS2_VID", "EPOS2_PID", "EPOS2_USB_BAUD", "EPOS2_USB_URL"]

EPOS2_VID, EPOS2_PID = 0x0403, 0xA8B0
#: line rate of the EPOS2's USB UART, baud (8N1)
EPOS2_USB_BAUD = 1_000_000
#: pyftdi URL of the first (only) EPOS2 on the bus; ``ftdi://0x0403:0xa8b0:SERIAL/1`` picks one by serial
EPOS2_USB_URL = "ftdi://0x0403:0xa8b0/1"


def open_epos2_usb(url: str = EPOS2_USB_URL, backend=None, *, timeout: float = 0.5,
                   command_set="epos2") -> SerialV2Link:
    """Open an EPOS2's USB port: a :class:`SerialV2Link` on its FTDI UART at 1 Mbaud 8N1.

    Parameters
    ----------
    url : str
        pyftdi URL, ``ftdi://0x0403:0xa8b0[:serial|:index]/1`` (``ftdi://ftdi:epos2/1``
        also works: the product is registered with pyftdi under the name ``epos2``).
    backend : usb.backend.IBackend, optional
        pyusb backend to enumerate through (None: pyftdi finds the system's libusb);
        tests pass :class:`acquisition.devices.ftdi_emulator.FtdiBackend`.
    timeout : float
        Limit of one request / answer exchange, s.
    command_set : {"epos2", "epos4"} or CommandSet
        As for :class:`SerialV2Link` (EPOS2 by default).

    Returns
    -------
    SerialV2Link
        Over an :class:`acquisition.transport.SerialTransport`; an unplug raises
        :class:`~acquisition.errors.DeviceUnplugged`.

    Raises
    ------
    ParameterError
        ``url`` is not a pyftdi URL of interface 1.
    TransportError
        No such device, or pyftdi could not configure it.
    """
    from acquisition.devices.ftdi import open_usb_serial

    if not isinstance(url, str) or not url.startswith("ftdi://") or not url.endswith("/1"):
        raise ParameterError(f"url = {url!r} must be a pyftdi URL of the EPOS2's one UART port, "
                             "ftdi://0x0403:0xa8b0[:serial]/1")
    transport = open_usb_serial(url, EPOS2_USB_BAUD, backend=backend, products=((EPOS2_VID, EPOS2_PID, "epos2"),))
    return SerialV2Link(transport, timeout=timeout, command_set=command_set)
