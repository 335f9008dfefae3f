"""The EPOS2's USB port emulated at the USB level: an FTDI UART chip in front of a SerialGateway.

The device side of :mod:`robots.epos2.usb`. :func:`epos2_usb_chip` gives an
:class:`acquisition.devices.ftdi_emulator.FtdiChip` (FT232R type: one port, full speed,
VID 0x0403, PID 0xA8B0) whose UART pins carry the bytes to and from a
:class:`~robots.epos2.serial_v2_emulator.SerialGateway`; plug it into an
:class:`~acquisition.devices.ftdi_emulator.FtdiBackend` and open it with
:func:`robots.epos2.usb.open_epos2_usb`. The chip delivers the bytes only when the host
set the EPOS2's line settings (1 Mbaud within 3 %, 8N1); otherwise they are lost as
framing errors (``chip.ports[0].framing_errors``) and the host times out, as on the wire.
The string descriptors (manufacturer "maxon motor ag", product "EPOS2") are an
assumption: no descriptor dump of a real unit was at hand.
"""

from __future__ import annotations

from acquisition.devices.ftdi_emulator import FtdiChip, ft232r

from .usb import EPOS2_PID, EPOS2_USB_BAUD

__all__ = ["epos2_usb_chip"]


def epos2_usb_chip(gateway, *, serial: str | None = None, log: list | None = None) -> FtdiChip:
    """An emulated EPOS2 USB chip serving ``gateway`` (its ``handle(bytes) -> bytes``).

    Parameters
    ----------
    gateway : SerialGateway
        The nodes behind the USB port (no transport needed: the chip feeds it).
    serial : str, optional
        The USB serial-number string (None: none, as pyftdi then selects by index).
    log : list, optional
        Gets ``("rx", bytes)`` for every chunk the UART received from the host and
        ``("tx", bytes)`` for every answer, to compare with the serial path's frames.
    """
    chip = ft232r(pid=EPOS2_PID, product="EPOS2", manufacturer="maxon motor ag", serial=serial)
    port = chip.ports[0]
    port.device_baud = float(EPOS2_USB_BAUD)

    def uart(data: bytes) -> bytes:
        reply = gateway.handle(data)
        if log is not None:
            log.append(("rx", bytes(data)))
            if reply:
                log.append(("tx", bytes(reply)))
        return reply
    port.uart = uart
    return chip
