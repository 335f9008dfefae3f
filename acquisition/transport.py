"""Byte transports: a small python-can-like interface shared by every serial-style driver.

A :class:`Transport` has ``read(n, timeout)``, ``write(data)``, ``close()`` and
``read_until(terminator, timeout)``; it is a context manager. Back ends:

* :class:`SerialTransport`: pyserial, for real ports (``/dev/ttyACM0``), pyserial URLs
  (``loop://``) and the slave side of a pseudo-terminal;
* :class:`FdTransport`: a raw file descriptor, e.g. the master side of :func:`pty_pair`;
* :func:`virtual_pair`: two connected in-memory ends (:class:`VirtualTransport`) for
  emulators; :meth:`VirtualTransport.unplug` simulates pulling the cable.

Errors: :class:`~acquisition.errors.TransportTimeout` when nothing arrives in time,
:class:`~acquisition.errors.DeviceUnplugged` when the other side went away,
:class:`~acquisition.errors.TransportError` for other I/O failures.
"""

from __future__ import annotations

import abc

import os
import select
import threading
import time

from ultrasound.validate import positive

from .errors import DeviceUnplugged, ProtocolError, TransportError, TransportTimeout

__all__ = ["Transport", "SerialTransport", "FdTransport", "VirtualTransport", "virtual_pair",
           "pty_pair", "open_transport", "wire_bytes"]


def wire_bytes(data, what: str) -> bytes:
    """``data`` as :class:`bytes` for a protocol parser, refusing anything that is not bytes.

    Parameters
    ----------
    data : bytes, bytearray or memoryview
        Bytes from the wire.
    what : str
        What they are, for the message ("SCIP reply", "SERIAL V2 chunk", ...).

    Returns
    -------
    bytes

    Raises
    ------
    ProtocolError
        ``data`` is a str, None, an int (which ``bytes()`` would turn into that many zero
        bytes) or anything else that is not a bytes-like object.

    Examples
    --------
    >>> wire_bytes(bytearray(b"ok"), "reply")
    b'ok'
    >>> wire_bytes("ok", "SCIP reply")
    Traceback (most recent call last):
    ...
    acquisition.errors.ProtocolError: SCIP reply must be bytes (bytes, bytearray or memoryview), not str 'ok'
    """
    if isinstance(data, (bytes, bytearray, memoryview)):
        return bytes(data)
    shown = repr(data)
    shown = shown if len(shown) <= 40 else shown[:37] + "..."
    raise ProtocolError(f"{what} must be bytes (bytes, bytearray or memoryview), not {type(data).__name__} {shown}")


class Transport(abc.ABC):
    """Base class: a bidirectional byte stream with timeouts.

    A back end implements :meth:`_read` (the raw read), :meth:`write` and :meth:`close`;
    :meth:`read` first returns bytes that :meth:`read_until` read past its terminator.
    """

    name = "transport"

    def read(self, n: int, timeout: float) -> bytes:
        """Return 1..n bytes, waiting at most ``timeout`` s; raise TransportTimeout if none came."""
        pb = self._take_pushback(n)
        return pb if pb else self._read(n, timeout)

    @abc.abstractmethod
    def _read(self, n: int, timeout: float) -> bytes:
        """Read 1..n bytes from the device itself (no pushback), waiting at most ``timeout`` s."""

    @abc.abstractmethod
    def write(self, data: bytes) -> None:
        """Write all of ``data``."""

    @abc.abstractmethod
    def close(self) -> None:
        """Release the transport (idempotent)."""

    def read_exactly(self, n: int, timeout: float) -> bytes:
        """Read exactly ``n`` bytes within ``timeout`` s in total."""
        deadline = time.monotonic() + positive("timeout", timeout, "s")
        out = bytearray()
        while len(out) < n:
            left = deadline - time.monotonic()
            if left <= 0:
                raise TransportTimeout(f"{self.name}: got {len(out)} of {n} bytes within {timeout} s")
            out += self.read(n - len(out), left)
        return bytes(out)

    def read_until(self, terminator: bytes, timeout: float, max_bytes: int = 1 << 20) -> bytes:
        """Read up to and including ``terminator`` within ``timeout`` s in total.

        Raises TransportTimeout (with the byte count received) or TransportError when
        ``max_bytes`` arrive without the terminator.
        """
        deadline = time.monotonic() + positive("timeout", timeout, "s")
        buf = self._pushback if getattr(self, "_pushback", None) else bytearray()
        self._pushback = bytearray()
        while True:
            k = buf.find(terminator)
            if k >= 0:
                end = k + len(terminator)
                self._pushback = bytearray(buf[end:])
                return bytes(buf[:end])
            if len(buf) > max_bytes:
                raise TransportError(f"{self.name}: {len(buf)} bytes without terminator {terminator!r}")
            left = deadline - time.monotonic()
            if left <= 0:
                self._pushback = buf
                raise TransportTimeout(f"{self.name}: no {terminator!r} within {timeout} s "
                                       f"({len(buf)} bytes pending)")
            try:
                buf += self.read(4096, left)
            except TransportTimeout:
                continue

    def _take_pushback(self, n: int) -> bytes:
        pb = getattr(self, "_pushback", None)
        if pb:
            out = bytes(pb[:n])
            del pb[:n]
            return out
        return b""

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class SerialTransport(Transport):
    """pyserial back end: a port name or any pyserial URL (``loop://``, ``/dev/pts/3``).

    Parameters
    ----------
    port : str
        Device path or pyserial URL.
    baudrate : int
        Line rate (ignored by USB CDC devices such as the Hokuyo UTM-30LX).
    **kwargs
        Passed to :func:`serial.serial_for_url` (bytesize, parity, stopbits, ...).

    Example
    -------
    >>> with SerialTransport("loop://") as t:
    ...     t.write(b"QT\\n"); t.read_until(b"\\n", timeout=1.0)
    b'QT\\n'
    """

    def __init__(self, port: str, baudrate: int = 115200, **kwargs):
        import serial

        self.name = f"serial {port}"
        self.port = port
        self._serial_mod = serial
        try:
            self._s = serial.serial_for_url(port, baudrate=baudrate, timeout=0, **kwargs)
        except (serial.SerialException, ValueError, OSError) as exc:
            raise TransportError(f"cannot open serial port {port!r}: {exc}") from None

    def _read(self, n: int, timeout: float) -> bytes:
        s = self._s
        try:
            s.timeout = positive("timeout", timeout, "s")
            data = s.read(1)
            if not data:
                raise TransportTimeout(f"{self.name}: no data within {timeout} s")
            waiting = s.in_waiting
            if waiting and n > 1:
                s.timeout = 0
                data += s.read(min(n - 1, waiting))
            return data
        except TransportError:
            raise
        except self._serial_mod.SerialException as exc:
            raise DeviceUnplugged(f"{self.name} failed (device unplugged?): {exc}") from None
        except (OSError, TypeError, AttributeError) as exc:
            if not s.is_open:
                raise TransportError(f"{self.name} is closed") from None
            raise DeviceUnplugged(f"{self.name} failed (device unplugged?): {exc}") from None

    def write(self, data: bytes) -> None:
        try:
            self._s.write(bytes(data))
        except (self._serial_mod.SerialException, OSError) as exc:
            raise DeviceUnplugged(f"write to {self.name} failed (device unplugged?): {exc}") from None

    def close(self) -> None:
        self._s.close()


class FdTransport(Transport):
    """A raw file descriptor (the master side of a pseudo-terminal, a pipe, a socket).

    The transport owns the descriptor and closes it on :meth:`close`.
    """

    def __init__(self, fd: int, name: str = "fd"):
        self.fd = fd
        self.name = name
        self._closed = False

    def _read(self, n: int, timeout: float) -> bytes:
        if self._closed:
            raise TransportError(f"{self.name} is closed")
        try:
            r, _, _ = select.select([self.fd], [], [], positive("timeout", timeout, "s"))
            data = os.read(self.fd, n) if r else None
        except OSError as exc:
            raise DeviceUnplugged(f"{self.name}: peer gone ({exc})") from None
        if data is None:
            raise TransportTimeout(f"{self.name}: no data within {timeout} s")
        if not data:
            raise DeviceUnplugged(f"{self.name}: peer closed the connection")
        return data

    def write(self, data: bytes) -> None:
        if self._closed:
            raise TransportError(f"{self.name} is closed")
        view = memoryview(bytes(data))
        try:
            while view:
                k = os.write(self.fd, view)
                view = view[k:]
        except OSError as exc:
            raise DeviceUnplugged(f"{self.name}: write failed, peer gone ({exc})") from None

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            os.close(self.fd)


def pty_pair(name: str = "pty") -> tuple[FdTransport, str]:
    """Create a pseudo-terminal in raw mode; return (master transport, slave device path).

    An emulator serves on the master; a driver opens the slave path with
    :class:`SerialTransport`, exactly as it would open a USB serial port.
    """
    import tty

    master, slave = os.openpty()
    tty.setraw(slave)
    path = os.ttyname(slave)
    t = FdTransport(master, f"{name} master ({path})")
    t._slave_fd = slave            # kept open so the pair survives driver reconnects
    orig_close = t.close

    def close():
        orig_close()
        try:
            os.close(slave)
        except OSError:
            pass
    t.close = close
    return t, path


class _Pipe:
    def __init__(self):
        self.buf = bytearray()
        self.cond = threading.Condition()
        self.closed = False


class VirtualTransport(Transport):
    """One end of an in-memory byte link (see :func:`virtual_pair`)."""

    def __init__(self, rx: _Pipe, tx: _Pipe, name: str):
        self._rx, self._tx = rx, tx
        self.name = name
        self._closed = False

    def _read(self, n: int, timeout: float) -> bytes:
        deadline = time.monotonic() + positive("timeout", timeout, "s")
        with self._rx.cond:
            while not self._rx.buf:
                if self._closed:
                    raise TransportError(f"{self.name} is closed")
                if self._rx.closed:
                    raise DeviceUnplugged(f"{self.name}: link unplugged")
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TransportTimeout(f"{self.name}: no data within {timeout} s")
                self._rx.cond.wait(left)
            out = bytes(self._rx.buf[:n])
            del self._rx.buf[:n]
            return out

    def write(self, data: bytes) -> None:
        if self._closed:
            raise TransportError(f"{self.name} is closed")
        with self._tx.cond:
            if self._tx.closed:
                raise DeviceUnplugged(f"{self.name}: link unplugged")
            self._tx.buf += data
            self._tx.cond.notify_all()

    def unplug(self) -> None:
        """Simulate a cable pull: bytes in flight are lost, both directions fail with DeviceUnplugged."""
        for p in (self._rx, self._tx):
            with p.cond:
                p.closed = True
                p.buf.clear()
                p.cond.notify_all()

    def close(self) -> None:
        """Close this end; bytes already written still reach the peer, then it sees the unplug."""
        self._closed = True
        for p in (self._rx, self._tx):
            with p.cond:
                p.closed = True
                p.cond.notify_all()


def virtual_pair(name: str = "virtual") -> tuple[VirtualTransport, VirtualTransport]:
    """Two connected in-memory transports (host end, device end).

    Example
    -------
    >>> host, dev = virtual_pair()
    >>> host.write(b"V300\\r"); dev.read(16, timeout=0.1)
    b'V300\\r'
    """
    a, b = _Pipe(), _Pipe()
    return VirtualTransport(a, b, f"{name} host"), VirtualTransport(b, a, f"{name} device")


def open_transport(url: str, **kwargs) -> Transport:
    """Open a transport from a URL or port name via pyserial (``loop://``, ``/dev/ttyUSB0``)."""
    return SerialTransport(url, **kwargs)
