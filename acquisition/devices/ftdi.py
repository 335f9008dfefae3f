"""FTDI USB chips through pyftdi on pyusb (host side): URLs, backend selection, adapters.

pyftdi names a port with a URL, ``ftdi://vendor:product[:serial|:index|:bus:addr]/interface``
(interface 1 = channel A, 2 = channel B; e.g. ``ftdi://ftdi:2232h/2``,
``ftdi://0x0403:0xa8b0/1``). This module gives the drivers' existing contracts on top
of it, nothing new:

* :class:`FtdiSpi` is an SPI port for :class:`~acquisition.devices.un0rick.Un0rick`
  (``exchange(out, readlen) -> bytes``) and :class:`FtdiGpio` a GPIO port (``write(value)``);
* :func:`open_usb_serial` gives a :class:`~acquisition.transport.SerialTransport` on an
  FTDI UART (pyftdi's pyserial back end, ``pyftdi.serialext``), the byte transport the
  serial drivers already take.

Failures of the USB layer (pyftdi ``FtdiError``, pyusb ``USBError``) become the
project's errors (:func:`transport_error`): a vanished device (errno 19, "No such device
(it may have been disconnected)") :class:`~acquisition.errors.DeviceUnplugged`, anything
else :class:`~acquisition.errors.TransportError`; :func:`acquisition.pump` journals
either as a gap.

Backends: pyftdi's ``UsbTools`` looks for a pyusb backend itself (libusb 1.0, then
0.1) and caches enumerated devices process-wide. :func:`usb_backend` points it at a
given ``usb.backend.IBackend`` instance for the duration of an open (under ``UsbTools``'
lock, with its enumeration cache flushed before and after), which is how the tests run
pyftdi over :class:`acquisition.devices.ftdi_emulator.FtdiBackend`, and how a caller
can pass e.g. ``usb.backend.libusb1.get_backend(find_library=...)``. pyftdi is imported
only when a device is opened.
"""

from __future__ import annotations

import collections
import contextlib
import threading

from ..errors import DeviceUnplugged, TransportError

__all__ = ["usb_backend", "get_backend", "transport_error", "FtdiSpi", "FtdiGpio", "open_usb_serial",
           "usb_error_types", "list_urls", "register_products"]

_selected = None
_select_lock = threading.Lock()


def get_backend():
    """The backend :func:`usb_backend` selected: the hook pyftdi's ``UsbTools`` calls.

    ``UsbTools`` imports each module named in ``UsbTools.BACKENDS`` and calls its
    ``get_backend()``; while :func:`usb_backend` is active that tuple names this module.
    """
    return _selected


@contextlib.contextmanager
def usb_backend(backend):
    """Make pyftdi enumerate and open devices through ``backend`` inside the ``with`` block.

    Parameters
    ----------
    backend : usb.backend.IBackend or None
        None leaves pyftdi's own backend search (the system's libusb) alone.

    Notes
    -----
    Holds ``UsbTools.Lock`` for the whole block, so no other thread's open sees the
    substitution; pyftdi's enumeration cache (``UsbTools.UsbDevices``) is flushed on
    entry and exit, so devices of one backend are never found through another. Devices
    opened inside the block keep talking to ``backend`` after it (pyusb devices hold
    their backend).
    """
    if backend is None:
        yield
        return
    from pyftdi.usbtools import UsbTools

    global _selected
    with UsbTools.Lock, _select_lock:
        saved = UsbTools.BACKENDS
        UsbTools.BACKENDS = (__name__,)
        _selected = backend
        UsbTools.flush_cache()
        try:
            yield
        finally:
            UsbTools.BACKENDS = saved
            _selected = None
            UsbTools.flush_cache()


def usb_error_types() -> tuple:
    """The exception types the USB stack raises: pyftdi ``FtdiError`` (an ``OSError``; its
    ``SpiIOError`` too), pyusb ``USBError``, pyftdi ``UsbToolsError`` (bad or unmatched URL).

    A function, so that pyftdi and pyusb are imported only when a device is used.
    """
    from pyftdi.ftdi import FtdiError
    from pyftdi.usbtools import UsbToolsError
    from usb.core import USBError
    return FtdiError, USBError, UsbToolsError


def transport_error(exc: BaseException, what: str) -> TransportError:
    """The project's error for a pyftdi / pyusb failure of ``what``.

    Errno 19 (ENODEV, libusb's "No such device (it may have been disconnected)") and
    pyftdi's wrapping of it (``FtdiError("UsbError: [Errno 19] ...")``) give
    :class:`DeviceUnplugged`; anything else :class:`TransportError`. The message names
    ``what`` and the original error.
    """
    text = str(exc)
    gone = getattr(exc, "errno", None) == 19 or "Errno 19" in text or "No such device" in text
    cls = DeviceUnplugged if gone else TransportError
    hint = " (device unplugged?)" if gone else ""
    return cls(f"{what} failed{hint}: {type(exc).__name__}: {text}")


class FtdiSpi:
    """An SPI port with the un0rick driver's contract over a pyftdi ``SpiPort``.

    Parameters
    ----------
    port : pyftdi.spi.SpiPort
    controller : pyftdi.spi.SpiController
        Closed by :meth:`close` (it owns the USB interface).
    name : str
        For messages (the URL).
    """

    def __init__(self, port, controller, name: str):
        self.port, self.controller, self.name = port, controller, name
        self.exchanges = 0

    def exchange(self, out: bytes = b"", readlen: int = 0) -> bytes:
        """Send ``out``, then read ``readlen`` bytes, /CS held low throughout (pyftdi ``SpiPort.exchange``).

        Raises :class:`DeviceUnplugged` / :class:`TransportError` on a USB failure.
        """
        try:
            data = self.port.exchange(bytes(out), int(readlen))
        except usb_error_types() as exc:
            raise transport_error(exc, f"SPI exchange on {self.name}") from None
        self.exchanges += 1
        return bytes(data)

    def close(self) -> None:
        """Close the controller (idempotent; a device already gone is not an error here)."""
        _quiet_close(self.controller)


class FtdiGpio:
    """A GPIO port (``write(value)``) over a pyftdi GPIO port.

    Parameters
    ----------
    port : pyftdi GPIO port
        ``GpioAsyncController`` (a whole channel in bit-bang mode) or an ``SpiGpioPort``.
    name : str
        For messages.
    owner : bool
        Whether :meth:`close` closes ``port`` (True for a controller this object opened;
        False for the GPIO pins of an SPI controller, closed with the SPI port).
    """

    def __init__(self, port, name: str, *, owner: bool):
        self.port, self.name, self.owner = port, name, owner
        #: the last values written (at most 64), for diagnostics
        self.writes = collections.deque(maxlen=64)

    def write(self, value: int) -> None:
        """Drive the output pins to ``value`` (a bit field of the port's pins)."""
        try:
            self.port.write(int(value))
        except usb_error_types() as exc:
            raise transport_error(exc, f"GPIO write on {self.name}") from None
        self.writes.append(int(value))

    def close(self) -> None:
        if self.owner:
            _quiet_close(self.port)


def _quiet_close(ctrl) -> None:
    try:
        ctrl.close()
    except usb_error_types():        # the device is gone: pyusb already let go of it
        pass


def open_usb_serial(url: str, baudrate: int, *, backend=None, products=(), **kwargs):
    """A byte transport on an FTDI UART: ``SerialTransport(url)`` through pyftdi's pyserial back end.

    Parameters
    ----------
    url : str
        pyftdi URL of the UART port, e.g. ``ftdi://0x0403:0xa8b0/1``.
    baudrate : int
        Line rate, baud (pyftdi refuses one the chip cannot make within 3 %).
    backend : usb.backend.IBackend, optional
        See :func:`usb_backend`.
    products : sequence of (vid, pid, name)
        Products pyftdi does not know (``Ftdi.add_custom_product``), e.g. the EPOS2's
        ``(0x0403, 0xA8B0, "epos2")``, so that URLs may name them.
    **kwargs
        Passed to :class:`~acquisition.transport.SerialTransport` (bytesize, parity, stopbits).

    Returns
    -------
    SerialTransport
        Its read / write raise :class:`DeviceUnplugged` when the USB device goes away.
    """
    if not isinstance(url, str) or not url.startswith("ftdi://"):
        raise TransportError(f"url = {url!r} is not a pyftdi URL (ftdi://vendor:product/interface)")
    import pyftdi.serialext  # noqa: F401  (registers the ftdi:// scheme with pyserial)
    from pyftdi.ftdi import Ftdi

    from ..transport import SerialTransport

    register_products(products)
    with usb_backend(backend):
        return SerialTransport(url, baudrate=baudrate, **kwargs)


def register_products(products) -> None:
    """Teach pyftdi products it does not know: ``(vid, pid, name)`` triples (idempotent).

    Raises :class:`~ultrasound.errors.ParameterError` for an ID outside [0, 0xffff].
    """
    from pyftdi.ftdi import Ftdi

    from ultrasound.errors import ParameterError

    for vid, pid, name in products:
        if not (0 <= int(vid) <= 0xFFFF and 0 <= int(pid) <= 0xFFFF):
            raise ParameterError(f"vid = {vid}, pid = {pid} must be USB IDs in [0, 0xffff]")
        if int(pid) not in Ftdi.PRODUCT_IDS.get(int(vid), {}).values():
            Ftdi.add_custom_product(int(vid), int(pid), str(name))


def list_urls(backend=None, products=()) -> list[tuple[str, str]]:
    """The pyftdi URLs of the FTDI ports on the bus, one per port, as ``pyftdi ftdi_urls`` lists them.

    Parameters
    ----------
    backend : usb.backend.IBackend, optional
        See :func:`usb_backend` (None: the system's libusb).
    products : sequence of (vid, pid, name)
        Extra products to look for (:func:`register_products`), e.g. the EPOS2's.

    Returns
    -------
    list of (url, description)
        e.g. ``("ftdi://ftdi:2232:1/2", "(Dual RS232-HS)")``, sorted by URL.

    Raises
    ------
    TransportError
        No USB backend (libusb missing) or the enumeration failed.
    """
    from pyftdi.ftdi import Ftdi
    from pyftdi.usbtools import UsbTools

    register_products(products)
    try:
        with usb_backend(backend):
            found = Ftdi.list_devices()
            return sorted(UsbTools.build_dev_strings("ftdi", Ftdi.VENDOR_IDS, Ftdi.PRODUCT_IDS, found))
    except (*usb_error_types(), OSError, ValueError) as exc:
        raise TransportError(f"cannot list the USB devices: {type(exc).__name__}: {exc}") from None
