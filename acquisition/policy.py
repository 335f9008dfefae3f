"""Unplug / timeout policy: pump a device into the recorder, raising or reconnecting.

:func:`pump` reads records from a device and journals them; when the device raises
a :class:`~acquisition.errors.TransportError` (unplug, timeout, I/O error) it either
re-raises (``ReconnectPolicy("error")``) or re-opens the device with exponential
back-off (``ReconnectPolicy("reconnect")``). Either way the interval without data is
journalled as a gap (host ns, the sequence numbers around it, the reason), so it ends
up in the run file's ``gaps`` table. Records are re-sequenced by the recorder, so a
device whose counter restarts after a reconnect still gives increasing ``seq``.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

from ultrasound.errors import ParameterError

from .errors import TransportError
from .records import now_ns

__all__ = ["ReconnectPolicy", "pump", "PumpStats"]


@dataclass(frozen=True)
class ReconnectPolicy:
    """What to do when a device read fails.

    Parameters
    ----------
    mode : {"error", "reconnect"}
        Raise at once, or re-open the device.
    max_attempts : int
        Re-open attempts per failure before giving up (then the error is raised).
    backoff : float
        First wait between attempts, s; doubled each time up to ``backoff_max``.
    backoff_max : float
        Longest wait, s.
    """

    mode: str = "error"
    max_attempts: int = 5
    backoff: float = 0.05
    backoff_max: float = 2.0

    def __post_init__(self):
        if self.mode not in ("error", "reconnect"):
            raise ParameterError(f"policy mode {self.mode!r} must be 'error' or 'reconnect'")
        if self.max_attempts < 1 or self.backoff <= 0 or self.backoff_max < self.backoff:
            raise ParameterError(f"max_attempts = {self.max_attempts} must be >= 1 and 0 < backoff = "
                                 f"{self.backoff} <= backoff_max = {self.backoff_max} s")


@dataclass
class PumpStats:
    records: int = 0
    gaps: int = 0
    reconnects: int = 0


def pump(open_device, recorder, stream: str, *, n_records: int | None = None,
         duration: float | None = None, policy: ReconnectPolicy = ReconnectPolicy(),
         read_timeout: float = 1.0, stop: threading.Event | None = None, on_record=None) -> PumpStats:
    """Read records from a device into ``recorder`` until a count, a duration or ``stop``.

    Parameters
    ----------
    open_device : callable
        ``open_device() -> device``, an :class:`acquisition.device.Device` (``pump`` uses its
        ``read(timeout)`` and ``close()``); called again for each reconnect.
    recorder : Recorder
        Where records and gaps go; ``stream`` must be declared.
    n_records, duration : optional
        Stop after this many records / seconds (at least one must be given, or ``stop``).
    policy : ReconnectPolicy
        ``"error"`` re-raises the device error (after journalling the gap),
        ``"reconnect"`` re-opens the device.
    on_record : callable, optional
        ``on_record(record)`` after each journalled record (progress display).

    Example
    -------
    >>> pump(lambda: SimulatedEncoder(speed=0.01, metres_per_count=1e-4, rate=100.0),
    ...      rec, "winch", n_records=10)        # doctest: +SKIP
    """
    if n_records is None and duration is None and stop is None:
        raise ParameterError("pump needs n_records, duration or a stop event")
    stats = PumpStats()
    deadline = None if duration is None else time.monotonic() + duration
    dev = open_device()
    last_t = now_ns()
    try:
        while (n_records is None or stats.records < n_records) and \
                (deadline is None or time.monotonic() < deadline) and not (stop and stop.is_set()):
            try:
                r = dev.read(read_timeout)
            except TransportError as exc:
                t_fail = now_ns()
                seq_before = recorder.last_seq(stream)
                try:
                    dev.close()
                except Exception:       # the device is already gone; nothing to release
                    pass
                dev = None
                if policy.mode == "error":
                    recorder.add_gap(stream, last_t, t_fail, f"{type(exc).__name__}: {exc}",
                                     seq_before=seq_before)
                    stats.gaps += 1
                    raise
                wait = policy.backoff
                for attempt in range(1, policy.max_attempts + 1):
                    time.sleep(wait)
                    try:
                        dev = open_device()
                        break
                    except TransportError as exc2:
                        exc = exc2
                        wait = min(2 * wait, policy.backoff_max)
                if dev is None:
                    recorder.add_gap(stream, last_t, now_ns(), f"gave up after {policy.max_attempts} "
                                     f"reconnect attempts: {type(exc).__name__}: {exc}", seq_before=seq_before)
                    stats.gaps += 1
                    raise exc
                recorder.add_gap(stream, last_t, now_ns(), f"reconnected after {type(exc).__name__}: {exc}",
                                 seq_before=seq_before, seq_after=seq_before + 1)
                stats.gaps += 1
                stats.reconnects += 1
                continue
            rec = recorder.record(stream, r.payload, t_device=r.t_device, metadata=r.metadata,
                                  t_host_ns=r.t_host_ns)
            last_t = r.t_host_ns
            stats.records += 1
            if on_record is not None:
                on_record(rec)
    finally:
        if dev is not None:
            dev.close()
    return stats
