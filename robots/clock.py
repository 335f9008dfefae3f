"""Clocks for control loops: the wall clock, and a simulated clock that drives emulators.

Every blocking call in ``robots`` takes its time from a clock object with ``now()`` (s)
and ``sleep(dt)``. With :class:`SimClock`, ``sleep`` advances simulated time in steps of
at most ``max_step`` and calls each registered plant's ``advance_to(t)``, so emulated
motors, rollers and robot bodies evolve deterministically and tests never wait.
"""

from __future__ import annotations

import math
import threading
import time

from ultrasound.validate import positive
from ultrasound.errors import ParameterError

__all__ = ["WallClock", "SimClock"]


class WallClock:
    """The host's monotonic clock (:func:`time.monotonic`, :func:`time.sleep`)."""

    simulated = False

    def now(self) -> float:
        return time.monotonic()

    def sleep(self, dt: float) -> None:
        if dt > 0:
            time.sleep(dt)


class SimClock:
    """Simulated time in s, advanced only by :meth:`sleep` / :meth:`advance`.

    Parameters
    ----------
    t0 : float
        Start time, s.
    max_step : float
        Largest step handed to the plants per call, s.

    Example
    -------
    >>> c = SimClock(max_step=0.01)
    >>> seen = []
    >>> class P:
    ...     def advance_to(self, t): seen.append(round(t, 3))
    >>> c.register(P()); c.sleep(0.025); seen
    [0.01, 0.02, 0.025]
    """

    simulated = True

    def __init__(self, t0: float = 0.0, max_step: float = 0.002):
        self._t = float(t0)
        self.max_step = positive("max_step", max_step, "s")
        self._plants = []
        self._lock = threading.RLock()

    def register(self, plant) -> None:
        """Add an object with ``advance_to(t)``, called at every simulated step."""
        if not callable(getattr(plant, "advance_to", None)):
            raise ParameterError(f"plant {plant!r} has no advance_to(t) method")
        self._plants.append(plant)

    def now(self) -> float:
        return self._t

    def sleep(self, dt: float) -> None:
        dt = float(dt)
        if not math.isfinite(dt) or dt < 0:
            raise ParameterError(f"sleep dt = {dt!r} s must be finite and >= 0")
        with self._lock:
            end = self._t + dt
            while self._t < end - 1e-12:
                self._t = min(end, self._t + self.max_step)
                for p in self._plants:
                    p.advance_to(self._t)

    advance = sleep
