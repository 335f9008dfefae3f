"""Settings snapshots of a pulser-receiver that has no data stream of its own.

The Ultratek CompactPulser fires and amplifies; its RF goes to a separate digitiser, so
it yields no records (:class:`~acquisition.devices.ultratek.CompactPulser` is not an
:class:`~acquisition.device.Device`). What can be recorded is what it *confirms*: the
settings it reports when queried (``G? V? H? L?``). :class:`PulserSettingsDevice` is the
:class:`~acquisition.device.Device` that does this: each :meth:`~PulserSettingsDevice.read`
queries the four settings, checks them against what the driver sent (a difference raises
:class:`~acquisition.errors.ProtocolError`: the pulser was reset or reconfigured by someone
else) and returns them as one record, at most one every ``period`` s. A run of these
snapshots documents the pulser's state beside the RF recorded from the digitiser.

Example
-------
>>> from acquisition.devices.ultratek import CompactPulser
>>> from acquisition.devices.ultratek_emulator import CompactPulserEmulator
>>> from acquisition.ports import emulated_port, serve_in_thread
>>> p = CompactPulser(emulated_port(serve_in_thread(CompactPulserEmulator())))
>>> p.configure(voltage=200, gain=100)
>>> dev = PulserSettingsDevice(p, period=0.0)
>>> r = dev.read(timeout=1.0); dict(zip(dev.describe()["attrs"]["fields"], r.payload.tolist()))
{'G': 100, 'V': 200, 'H': 0, 'L': 0}
>>> dev.close()
"""

from __future__ import annotations


import numpy as np

from ultrasound.errors import ParameterError

from .devices.ultratek import COMMANDS, QUERYABLE, CompactPulser
from .device import Pacer
from .records import Record, now_ns

__all__ = ["PulserSettingsDevice"]


class PulserSettingsDevice:
    """Snapshots of a CompactPulser's confirmed settings as records of one stream.

    Parameters
    ----------
    pulser : CompactPulser
        The configured driver (what it sent is in ``pulser.settings``).
    period : float
        Shortest time between two snapshots, s (``read`` waits for it); 0 = as fast as
        the queries go.
    stream : str
        Stream name (default ``"pulser"``).

    Notes
    -----
    Payload: int32, one value per queryable letter in the order of ``attrs["fields"]``
    (``G`` receiver gain setting, ``V`` pulse voltage in V, ``H`` high-pass and ``L``
    low-pass filter indices). Record metadata: every setting the driver sent (including the
    ones the device does not answer for: ``W`` pulse width in ns, ``P`` with PRF = 10 P Hz,
    ``D``, ``M``, ``T``) and the PRF in Hz. There is no device clock: ``t_device`` is None.
    """

    def __init__(self, pulser: CompactPulser, *, period: float = 1.0, stream: str = "pulser"):
        if not isinstance(pulser, CompactPulser):
            raise ParameterError(f"pulser {type(pulser).__name__} is not an acquisition.devices.ultratek.CompactPulser")
        self.pulser = pulser
        self._pacer = Pacer(period)
        self.period = self._pacer.period
        self.stream = stream
        self._seq = 0

    def describe(self) -> dict:
        """Stream description (``Recorder.add_stream`` keywords)."""
        fields = list(QUERYABLE)
        return {"dtype": "int32", "shape": (len(fields),), "units": "per field (V: volts; G, H, L: settings)",
                "description": "CompactPulser settings as the device reports them (" +
                               ", ".join(f"{k} {COMMANDS[k][0]}" for k in fields) + ")",
                "attrs": {"device": "CompactPulser", "fields": fields,
                          "sent": dict(self.pulser.settings), "prf_hz": self.pulser.prf}}

    def read(self, timeout: float = 1.0) -> Record:
        """Query every queryable setting; return them as one record (see the class notes).

        Raises
        ------
        ProtocolError
            An answer is malformed, or a setting differs from the one the driver sent.
        TransportTimeout
            The device did not answer within ``timeout`` s.
        """
        self._pacer.wait()
        self.pulser.timeout = float(timeout)
        t = now_ns()
        confirmed = self.pulser.confirm()            # raises on a setting that differs
        values = [confirmed[k] if k in confirmed else self.pulser.query(k) for k in QUERYABLE]
        rec = Record(self.stream, self._seq, t, None, np.array(values, np.int32),
                     {"sent": dict(self.pulser.settings), "prf_hz": self.pulser.prf})
        self._seq += 1
        return rec

    def close(self) -> None:
        """Stop pulsing (``P0``) and close the port (:meth:`CompactPulser.close`)."""
        self.pulser.close()
