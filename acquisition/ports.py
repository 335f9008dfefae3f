"""Ports for real devices and for their emulators, behind one byte interface.

A serial device driver (:class:`~acquisition.devices.scip.UTM30LX`,
:class:`~acquisition.devices.ultratek.CompactPulser`, the EPOS2's
``robots.epos2.serial_v2.SerialV2Link``) talks to a :class:`~acquisition.transport.Transport`.
:func:`open_serial_port` opens the real one from a pyserial port name or URL
(``/dev/ttyUSB0``, ``COM3``, ``loop://``, ``socket://host:port``, through
:func:`serial.serial_for_url`); :func:`emulated_port` gives a transport of the same
interface with an emulator serving the other end, so the driver code is the same and
only the port differs (``rhinous acquire --emulate``).

Example
-------
>>> from acquisition.devices.ultratek import CompactPulser
>>> from acquisition.devices.ultratek_emulator import CompactPulserEmulator
>>> port = emulated_port(serve_in_thread(CompactPulserEmulator()), "compactpulser")
>>> p = CompactPulser(port); p.configure(voltage=200, confirm=True); p.query("V")
200
>>> p.close()
"""

from __future__ import annotations

import threading

from ultrasound.errors import ParameterError

from .transport import SerialTransport, Transport, virtual_pair

__all__ = ["open_serial_port", "emulated_port", "serve_in_thread", "EmulatedPort", "FTDI_SCHEME"]

#: URL scheme of the FTDI devices (pyftdi URLs: ``ftdi://ftdi:2232h/2``)
FTDI_SCHEME = "ftdi://"


def open_serial_port(url: str, **settings) -> SerialTransport:
    """Open a real serial port as a transport.

    Parameters
    ----------
    url : str
        A port name (``/dev/ttyUSB0``, ``/dev/ttyACM0``, ``COM3``) or a pyserial URL
        (``loop://``, ``socket://host:port``, ``rfc2217://host:port``).
    **settings
        pyserial settings (``baudrate`` in bit/s, ``bytesize``, ``parity``, ``stopbits``).

    Raises
    ------
    ParameterError
        ``url`` is empty or an ``ftdi://`` URL (an FTDI device, not a serial port).
    TransportError
        The port cannot be opened (the message names it and says why).
    """
    if not isinstance(url, str) or not url.strip():
        raise ParameterError(f"serial port URL {url!r} is empty: give a port such as /dev/ttyUSB0, COM3, "
                             "loop:// or socket://host:port")
    if url.lower().startswith(FTDI_SCHEME):
        raise ParameterError(f"{url!r} is an FTDI URL; this device takes a serial port "
                             "(/dev/ttyUSB0, /dev/ttyACM0, COM3, loop://, socket://host:port)")
    return SerialTransport(url, **settings)


def serve_in_thread(emulator):
    """A starter for :func:`emulated_port`: ``emulator.serve(transport, stop)`` in a daemon thread.

    For the emulators with a ``serve(transport, stop_event)`` method
    (:class:`~acquisition.devices.scip_emulator.ScipEmulator`,
    :class:`~acquisition.devices.ultratek_emulator.CompactPulserEmulator`).
    """
    def start(transport):
        stop = threading.Event()
        th = threading.Thread(target=emulator.serve, args=(transport, stop), daemon=True,
                              name=f"rhinous-{type(emulator).__name__}")
        th.start()

        def halt():
            stop.set()
            th.join(5.0)
        return halt
    return start


class EmulatedPort(Transport):
    """The host end of an in-memory link whose other end an emulator serves.

    Same interface as a :class:`~acquisition.transport.SerialTransport`; :meth:`close`
    also stops the emulator. Made by :func:`emulated_port`.
    """

    def __init__(self, start, name: str = "emulator"):
        self._host, self._dev = virtual_pair(name)
        self.name = f"emulated {name}"
        self._halt = start(self._dev)
        self._closed = False

    def _read(self, n: int, timeout: float) -> bytes:
        return self._host.read(n, timeout)

    def write(self, data: bytes) -> None:
        self._host.write(data)

    def unplug(self) -> None:
        """Simulate pulling the cable (reads and writes fail with DeviceUnplugged)."""
        self._host.unplug()

    def close(self) -> None:
        """Close the link and stop the emulator (idempotent)."""
        if self._closed:
            return
        self._closed = True
        self._host.close()
        try:
            self._halt()
        finally:
            self._dev.close()


def emulated_port(start, name: str = "emulator") -> EmulatedPort:
    """A transport with an emulator on the other end.

    Parameters
    ----------
    start : callable
        ``start(device_transport) -> halt``: starts the emulator serving
        ``device_transport`` and returns a callable that stops it, e.g.
        :func:`serve_in_thread` ``(emulator)``, or for the EPOS2
        ``lambda t: SerialGateway(t, [node]).start().stop``.
    name : str
        Name used in error messages.
    """
    return EmulatedPort(start, name)
