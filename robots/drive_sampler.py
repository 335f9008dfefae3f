"""EPOS2 drive samples as an acquisition device: position, velocity and statusword, polled.

:class:`DriveSampler` is an :class:`acquisition.device.Device` over an
:class:`robots.epos2.driver.Epos2`: each :meth:`~DriveSampler.read` reads the statusword
(0x6041), the position actual value (0x6064, qc) and the velocity actual value (0x606C,
rpm) through the drive's link (serial or CANopen) and returns them as one record, at most
one every ``period`` s. It only reads: it never enables, moves or stops the drive. A link
that does not answer raises :class:`~acquisition.errors.TransportTimeout`, which
:func:`acquisition.pump` journals as a gap; a refusal (:class:`~robots.errors.SdoAbort`)
ends the recording.

Example
-------
>>> from acquisition.transport import virtual_pair
>>> from robots import Epos2, Epos2Emulator, SerialGateway, SerialV2Link, SimClock
>>> clk = SimClock(); host, dev = virtual_pair()
>>> gw = SerialGateway(dev, [Epos2Emulator(clk)]).start()
>>> s = DriveSampler(Epos2(SerialV2Link(host), 0, clock=clk), period=0.0)
>>> r = s.read(timeout=1.0); r.stream, r.payload.tolist()
('epos2', [0, 0, 320])
>>> gw.stop(); s.close()
"""

from __future__ import annotations


import numpy as np

from acquisition.device import Pacer
from acquisition.records import Record, now_ns
from ultrasound.errors import ParameterError

from .epos2.driver import Epos2

__all__ = ["DriveSampler", "FIELDS"]

#: payload fields, in order, with their units
FIELDS = (("position", "qc"), ("velocity", "rpm"), ("statusword", "bits"))


class DriveSampler:
    """Polled samples of one EPOS2 node as records of one stream.

    Parameters
    ----------
    drive : Epos2
        The driver of the node (over any link).
    period : float
        Shortest time between two samples, s (``read`` waits for it); 0 = as fast as the
        link answers (three object reads per sample).
    stream : str
        Stream name (default ``"epos2"``).

    Notes
    -----
    Payload: int64 ``[position qc, velocity rpm, statusword]``. Metadata: the CiA 402
    state decoded from the statusword. Polled objects carry no device time, so
    ``t_device`` is None; the host time is taken before the first read of the sample.
    """

    def __init__(self, drive: Epos2, *, period: float = 0.01, stream: str = "epos2"):
        if not isinstance(drive, Epos2):
            raise ParameterError(f"drive {type(drive).__name__} is not a robots.epos2.driver.Epos2")
        self.drive = drive
        self._pacer = Pacer(period)
        self.period = self._pacer.period
        self.stream = stream
        self._seq = 0

    def describe(self) -> dict:
        """Stream description (``Recorder.add_stream`` keywords)."""
        return {"dtype": "int64", "shape": (len(FIELDS),), "units": ", ".join(u for _, u in FIELDS),
                "description": "EPOS2 " + ", ".join(f"{n} [{u}]" for n, u in FIELDS) + " (polled)",
                "attrs": {"device": "EPOS2", "node_id": self.drive.node_id,
                          "fields": [n for n, _ in FIELDS], "field_units": [u for _, u in FIELDS],
                          "period_s": self.period}}

    def read(self, timeout: float = 1.0) -> Record:
        """One sample (see the class notes); waits for the period first.

        ``timeout`` is the contract's argument; each of the three object reads is bounded by
        the link's own exchange timeout (``SerialV2Link(timeout=0.5)`` by default), which
        raises :class:`~acquisition.errors.TransportTimeout` when the drive does not answer.
        """
        from .epos2 import objects as od

        self._pacer.wait()
        t = now_ns()
        sw = self.drive.statusword()
        values = [self.drive.position(), self.drive.velocity(), sw]
        rec = Record(self.stream, self._seq, t, None, np.array(values, np.int64),
                     {"state": od.state_from_statusword(sw).value})
        self._seq += 1
        return rec

    def close(self) -> None:
        """Close the drive's link."""
        self.drive.link.close()
