"""What the processing stages of :mod:`fusion.pipeline` take and return: typed records.

Each stage is a function of arrays and records; these dataclasses are its inputs and outputs,
so a campaign of recordings can be mapped stage by stage (over a cluster, say) with nothing
passed as loose dicts or strings:

* :class:`Refusal` - an acquisition that could not be used, and why (a lost pulse, a time
  outside a stream or in a gap, the sensor moving). Refusals are listed, never placed.
* :class:`UVPLine` - one UVP ensemble in the sensor frame (:func:`fusion.pipeline.process_uvp`).
* :class:`TFMImage` - one full-matrix capture imaged in the sensor frame
  (:func:`fusion.pipeline.process_fmc`).
* :class:`fusion.timebase.RigState` - the pose, depth and angle (with variances) of one
  acquisition (:func:`fusion.pipeline.sensor_poses`); :meth:`fusion.frames.FrameChain.place`
  puts sensor-frame points in the world with it.
* :class:`LeakMap` and :class:`DebrisProducts` - the world-frame maps
  (:func:`fusion.pipeline.leak_map`, :func:`fusion.pipeline.debris_products`).
* :class:`Stopwatch` - the stage times of a run, one helper.
"""

from __future__ import annotations

import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["Refusal", "UVPLine", "TFMImage", "LeakMap", "DebrisProducts", "Stopwatch"]


@dataclass(frozen=True)
class Refusal:
    """An acquisition (``acq``; None where the stage does not know it) that was not used, and why."""

    acq: int | None
    reason: str

    def as_dict(self) -> dict:
        """``{"acq", "reason"}`` for ``summary.json``."""
        return {"acq": self.acq, "reason": self.reason}


@dataclass(frozen=True)
class UVPLine:
    """One UVP ensemble processed in the sensor frame.

    ``t_ns``: host time of the ensemble's middle pulse (from the pulser clock); ``line``: the
    :class:`ultrasound.uvp.MeasurementLine`; ``result``: its :class:`ultrasound.uvp.LineResult`;
    ``settings`` and ``n_pulses``: the :class:`ultrasound.uvp.UVPSettings` and ensemble length it
    was processed with (the leak map models what the chain reads with them).
    """

    acq: int
    t_ns: int
    line: Any
    result: Any
    subarray: str
    station: int = -1
    settings: Any = None
    n_pulses: int = 0


@dataclass(frozen=True)
class TFMImage:
    """One full-matrix capture imaged (TFM envelope) in the sensor frame.

    ``image`` (n_depth, n_lateral); ``grid`` (n_depth, n_lateral, 3) its pixel positions (m,
    sensor frame); ``slab`` the elevation thickness the image stands for (m).
    """

    acq: int
    t_ns: int
    subarray: str
    image: np.ndarray
    grid: np.ndarray
    station: int = -1
    slab: float = 1.5e-3


@dataclass(frozen=True)
class LeakMap:
    """The leak map of the placed UVP lines.

    ``data`` (:class:`fusion.leak.LeakData`), ``fit`` (:class:`fusion.leak.SinkFit`: the model
    with as many outlets as the data support, ``fit.outlets``), ``grid``
    (:class:`fusion.leak.FlowGrid`): None when no placed line had a valid gate (no outlet to
    find). ``refused``: the lines that could not be placed; ``no_flow``: the acquisitions placed
    without a single valid gate. ``count``: the :class:`fusion.leak.OutletCount` behind ``fit``
    (the models tried and why the count stopped). ``correction`` (n,) m/s: what the UVP chain
    reads beyond the point model in the fitted field, subtracted from ``data.values`` for the fit
    (zeros with ``measurement="point"``).
    """

    data: Any
    fit: Any
    grid: Any
    refused: list = field(default_factory=list)
    no_flow: list = field(default_factory=list)
    count: Any = None
    correction: Any = None


@dataclass(frozen=True)
class DebrisProducts:
    """The debris map (:class:`fusion.debris.DebrisMap`) of the placed images, the refused ones,
    and how many images were compounded."""

    map: Any
    refused: list = field(default_factory=list)
    n_images: int = 0


class Stopwatch:
    """Wall-clock time of named stages, s: ``with sw("align"): ...``; :attr:`times` in order.

    Examples
    --------
    >>> sw = Stopwatch()
    >>> with sw("read"):
    ...     pass
    >>> list(sw.times), sw.times["read"] >= 0.0
    (['read'], True)
    """

    def __init__(self):
        self.times: dict[str, float] = {}

    @contextmanager
    def __call__(self, name: str):
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.times[name] = self.times.get(name, 0.0) + time.perf_counter() - t0
