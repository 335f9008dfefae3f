"""The device contract: what :func:`acquisition.pump`, the recorder and the CLI need of a device.

A device yields :class:`~acquisition.records.Record` objects of one stream. It states what
the stream holds before the first record (:meth:`Device.describe`, the keywords of
:meth:`acquisition.Recorder.add_stream`), hands over the next record (:meth:`Device.read`,
raising :class:`~acquisition.errors.TransportError` or a subclass when it cannot: unplug,
timeout, I/O error, which :func:`~acquisition.pump` journals as a gap and re-raises or
reconnects on), and releases what it holds (:meth:`Device.close`).

Implemented by the real drivers (:class:`acquisition.Un0rick`, :class:`acquisition.UTM30LX`,
run over their emulators in the tests), the simulated array device
(:class:`acquisition.SimulatedArrayDevice`) and the simulated encoder
(:class:`acquisition.SimulatedEncoder`). ``isinstance(dev, Device)`` checks that the
attribute and methods exist (a runtime-checkable :class:`typing.Protocol`), not their
behaviour; ``tests/acquisition/test_devices.py`` checks that.

Example
-------
>>> from acquisition import SimulatedEncoder
>>> enc = SimulatedEncoder(speed=0.01, metres_per_count=1e-4, rate=100.0)
>>> isinstance(enc, Device), enc.describe()["units"], enc.read(timeout=0.1).stream
(True, 'counts', 'winch')
"""

from __future__ import annotations

import math
import time
from typing import Protocol, runtime_checkable

from ultrasound.errors import ParameterError

from .records import Record

__all__ = ["Device", "Pacer"]


class Pacer:
    """Paces a polled device's reads at most one every ``period`` s (monotonic clock).

    :meth:`wait` returns at once the first time, then sleeps until ``period`` s after the
    previous read's slot (0: never sleeps). Raises ParameterError for a period that is not
    finite and >= 0.
    """

    def __init__(self, period: float):
        if not math.isfinite(period) or period < 0:
            raise ParameterError(f"period = {period!r} s must be finite and >= 0")
        self.period = float(period)
        self._next = None

    def wait(self) -> None:
        """Sleep until the next read's slot, and book the one after it."""
        now = time.monotonic()
        if self._next is not None and now < self._next:
            time.sleep(self._next - now)
        self._next = max(now, self._next or now) + self.period


@runtime_checkable
class Device(Protocol):
    """A source of records of one stream (see the module notes)."""

    #: Stream name of the records :meth:`read` returns.
    stream: str

    def describe(self) -> dict:
        """The stream declaration: ``{"dtype", "shape", "units", "description", "attrs"}``.

        The keywords of :meth:`acquisition.Recorder.add_stream`; every record :meth:`read`
        returns has this payload dtype and shape. RF devices put the RF stream schema
        (:meth:`acquisition.rfstream.RFStreamInfo.to_attrs`) in ``attrs``.
        """
        ...

    def read(self, timeout: float) -> Record:
        """The next record, waiting at most ``timeout`` s (else :class:`~acquisition.errors.TransportTimeout`)."""
        ...

    def close(self) -> None:
        """Release the device (idempotent)."""
        ...
