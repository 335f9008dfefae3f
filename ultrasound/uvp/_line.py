"""Measurement lines, their range gates and the physical limits of pulsed Doppler (UVP)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .. import clutter as _clutter
from .. import doppler as _doppler
from ..validate import finite_array, in_range, positive
from ..array import DualPlaneArray, LinearArray, receive_subarrays
from ..errors import ConfigError, ParameterError, ShapeError
from ..vector import unit_vectors

__all__ = ["nyquist_velocity", "max_depth", "max_prf", "depth_velocity_product", "pulse_length",
           "MeasurementLine", "check_configuration"]


def nyquist_velocity(prf, f0, c) -> float:
    """Largest unambiguous along-beam speed of lag-1 pulsed Doppler, ``c PRF / (4 f0)`` (m/s).

    Examples
    --------
    >>> round(nyquist_velocity(1480.0, 4e6, 1480.0), 4)
    0.1369
    """
    return _doppler.nyquist_velocity(prf, f0, c)


def max_depth(prf, c) -> float:
    """Deepest range (m) whose echo returns before the next pulse, ``c / (2 PRF)``.

    Examples
    --------
    >>> max_depth(1480.0, 1480.0)
    0.5
    """
    return positive("c", c, "m/s") / (2.0 * positive("prf", prf, "Hz"))


def max_prf(depth, c) -> float:
    """Highest PRF (Hz) that reaches ``depth`` (m): ``c / (2 depth)``."""
    return positive("c", c, "m/s") / (2.0 * positive("depth", depth, "m"))


def depth_velocity_product(f0, c) -> float:
    """The UVP trade-off ``v_Ny * P_max = c**2 / (8 f0)`` in m**2/s."""
    return positive("c", c, "m/s") ** 2 / (8.0 * positive("f0", f0, "Hz"))


def pulse_length(f0, bandwidth, c) -> float:
    """Spatial (range) length of the two-way pulse, m: ``c T / 2`` with T its envelope FWHM.

    For a Gaussian pulse of fractional -6 dB bandwidth ``bw``: ``T = 4 ln 2 / (pi bw f0)``.

    Examples
    --------
    >>> round(pulse_length(4e6, 0.6, 1480.0) * 1e3, 3)
    0.272
    """
    f0 = positive("f0", f0, "Hz")
    bw = positive("bandwidth", bandwidth)
    t = 4.0 * math.log(2.0) / (math.pi * bw * f0)
    return positive("c", c, "m/s") * t / 2.0


@dataclass(frozen=True, eq=False)
class MeasurementLine:
    """A measurement line of one linear (sub-)array and its range gates.

    Parameters
    ----------
    array : LinearArray
        Transmitting sub-array (and, by default, the receiving one).
    theta : float
        Steering angle (rad, in the array plane, from the normal toward ``axis``).
    transmit_element : int, optional
        Fire this single element (the line starts at it) instead of a steered plane
        wave from the array centre.
    first_gate : float
        Range of the first gate centre along the line, m.
    gate_spacing : float
        Centre-to-centre gate distance, m.
    gate_length : float
        Gate length along range, m (sets the number of IQ sub-samples per gate).
    n_gates : int
        Number of gates.
    focus_range : float, optional
        Focus the steered transmit at this range (m) along the line; a narrow transmit
        beam is what makes the lateral velocity observable (see :func:`effective_rows`).
    apodization : (n_el,) array_like, optional
        Transmit weights of the steered law (default all 1). A taper (e.g. Hann) removes
        the edge waves of the aperture that otherwise give every receiver a differently
        placed measurement volume (docs/uvp.md, vector velocity).
    receivers : LinearArray or DualPlaneArray, optional
        What receives the echoes (default: ``array``, its own elements). A
        :class:`~ultrasound.array.DualPlaneArray` that has ``array`` as one of its
        sub-arrays receives on all its elements, in its channel order (upper elements
        ``0..n_upper-1``, then lower, as the acquisition device numbers them): the gates
        of the other sub-array are bistatic and see the velocity across the
        transmitting plane, so the vector fit becomes 3-D. Each receiving element keeps
        its own sub-array's normal, axis and element width (directivity). Anything else
        raises :class:`~ultrasound.errors.ParameterError`.

    Examples
    --------
    >>> from ultrasound.array import load_probe
    >>> sensor = load_probe("rhinous-dual-4mhz")
    >>> line = MeasurementLine(sensor.upper, first_gate=0.08, n_gates=3, receivers=sensor)
    >>> line.n_rx, line.e_rx().shape, line.transmit_channels.tolist()
    (14, (3, 14, 3), [0, 1, 2, 3, 4, 5, 6])
    """

    array: LinearArray
    theta: float = 0.0
    transmit_element: int | None = None
    first_gate: float = 0.02
    gate_spacing: float = 1e-3
    gate_length: float = 1e-3
    n_gates: int = 64
    focus_range: float | None = None
    apodization: tuple | None = None
    receivers: LinearArray | DualPlaneArray | None = None
    origin: np.ndarray = field(init=False, repr=False)
    direction: np.ndarray = field(init=False, repr=False)
    rx_subarrays: tuple = field(init=False, repr=False)
    rx_positions: np.ndarray = field(init=False, repr=False)
    transmit_channels: np.ndarray = field(init=False, repr=False)

    def __post_init__(self):
        if not isinstance(self.array, LinearArray):
            raise ParameterError(f"array must be a LinearArray (one sub-array), got {type(self.array).__name__}")
        subs, offset = receive_subarrays(self.array, self.receivers)
        rxp = self.array.positions if len(subs) == 1 else np.concatenate([s.positions for s in subs])
        object.__setattr__(self, "rx_subarrays", subs)
        object.__setattr__(self, "rx_positions", rxp)
        tch = np.arange(offset, offset + self.array.n_elements)
        tch.setflags(write=False)
        object.__setattr__(self, "transmit_channels", tch)
        in_range("theta", self.theta, -math.pi / 2, math.pi / 2, "rad", lo_open=True, hi_open=True)
        positive("first_gate", self.first_gate, "m")
        positive("gate_spacing", self.gate_spacing, "m")
        positive("gate_length", self.gate_length, "m")
        if isinstance(self.n_gates, bool) or int(self.n_gates) != self.n_gates or not 1 <= int(self.n_gates) <= 8192:
            raise ParameterError(f"n_gates = {self.n_gates!r} must be an integer in [1, 8192]")
        object.__setattr__(self, "n_gates", int(self.n_gates))
        if self.focus_range is not None:
            positive("focus_range", self.focus_range, "m")
            if self.transmit_element is not None:
                raise ParameterError("focus_range needs the steered (all-element) transmit; "
                                     "drop transmit_element")
        a = self.array
        if self.apodization is not None:
            if self.transmit_element is not None:
                raise ParameterError("apodization applies to the steered (all-element) transmit; "
                                     "drop transmit_element")
            ap = finite_array("apodization", self.apodization, dtype=np.float64).reshape(-1)
            if ap.shape != (a.n_elements,) or np.any(ap < 0) or not np.any(ap > 0):
                raise ShapeError(f"apodization must be {a.n_elements} weights >= 0, not all zero; got shape "
                                 f"{np.shape(self.apodization)}")
            object.__setattr__(self, "apodization", tuple(float(w) for w in ap))
        u = math.cos(self.theta) * np.asarray(a.normal) + math.sin(self.theta) * np.asarray(a.axis)
        if self.transmit_element is None:
            o = np.asarray(a.origin, dtype=np.float64)
        else:
            e = self.transmit_element
            if isinstance(e, bool) or int(e) != e or not 0 <= int(e) < a.n_elements:
                raise ParameterError(f"transmit_element = {e!r} must be an integer in [0, {a.n_elements - 1}]")
            object.__setattr__(self, "transmit_element", int(e))
            o = a.positions[int(e)].copy()
        object.__setattr__(self, "origin", o)
        object.__setattr__(self, "direction", u)

    @property
    def n_rx(self) -> int:
        """Number of receive channels (the transmitting array's elements, or all the receivers')."""
        return int(self.rx_positions.shape[0])

    @property
    def ranges(self) -> np.ndarray:
        """Gate-centre ranges along the line, m, (n_gates,)."""
        return self.first_gate + self.gate_spacing * np.arange(self.n_gates)

    @property
    def positions(self) -> np.ndarray:
        """Gate centres in the sensor frame, (n_gates, 3) m."""
        return self.origin[None, :] + self.ranges[:, None] * self.direction[None, :]

    def transmit_law(self, c):
        """``(delays (n_el,) s, apodization (n_el,))`` of the transmit."""
        from ..steering import delay_law
        n = self.array.n_elements
        if self.transmit_element is None:
            ap = np.ones(n) if self.apodization is None else np.asarray(self.apodization, dtype=np.float64)
            return delay_law(self.array, c=c, theta=self.theta, focus_range=self.focus_range,
                             allow_grating_lobes=True), ap
        ap = np.zeros(n)
        ap[self.transmit_element] = 1.0
        return np.zeros(n), ap

    def transmit_times(self, c) -> np.ndarray:
        """Time (s) at which the transmitted wave reaches each gate, (n_gates,)."""
        c = positive("c", c, "m/s")
        if self.transmit_element is None:
            d, ap = self.transmit_law(c)
            if self.focus_range is None:
                return float(np.average(d, weights=ap)) + self.ranges / c  # plane wave through the centre
            r = np.linalg.norm(self.positions[:, None, :] - self.array.positions[None, :, :], axis=-1)
            return np.average(d[None, :] + r / c, axis=1, weights=ap)   # centre of the element pulse train
        return self.ranges / c

    def e_tx(self) -> np.ndarray:
        """Unit vectors from each gate toward the transmit aperture, (n_gates, 3)."""
        if self.transmit_element is None and self.focus_range is None:
            return np.broadcast_to(-self.direction, (self.n_gates, 3)).copy()
        return unit_vectors(self.positions, self.origin[None, :])

    def e_rx(self) -> np.ndarray:
        """Unit vectors from each gate toward each receiving element, (n_gates, n_rx, 3)."""
        return unit_vectors(self.positions[:, None, :], self.rx_positions[None, :, :])

    def gate_times(self, c) -> np.ndarray:
        """Two-way arrival time (s) of each gate at each receiver, (n_gates, n_rx)."""
        c = positive("c", c, "m/s")
        back = np.linalg.norm(self.positions[:, None, :] - self.rx_positions[None, :, :], axis=-1) / c
        return self.transmit_times(c)[:, None] + back


def _n_sub(line: MeasurementLine, f0: float, c: float) -> int:
    return max(2, int(round(2.0 * line.gate_length / c * f0)))


def check_configuration(line: MeasurementLine, *, prf, c, fs, n_samples, n_pulses, t0=0.0,
                        cutoff=None, clutter="regression", margin=0) -> None:
    """Raise :class:`ConfigError` if the line, PRF, record and wall filter cannot work.

    Checks, with the numbers in the message: the deepest gate's echo returns before the
    next pulse (``PRF <= c / (2 depth)``), ``fs > 2.5 f0``, the gate is at least one
    pulse length long, every gate lies inside the recorded samples, the ensemble is long
    enough for the wall-filter ``cutoff`` and for lag-1 estimation.

    Examples
    --------
    >>> from ultrasound.array import load_probe
    >>> line = MeasurementLine(load_probe("rhinous-dual-4mhz").upper, first_gate=0.05, n_gates=100,
    ...                        gate_spacing=1e-3)
    >>> check_configuration(line, prf=8e3, c=1480.0, fs=16e6, n_samples=4000, n_pulses=64)
    Traceback (most recent call last):
    ...
    ultrasound.errors.ConfigError: PRF = 8000 Hz is too high for the deepest gate at 0.149 m: ... use PRF <= 4946 Hz
    """
    a = line.array
    f0 = float(a.f0)
    prf = positive("prf", prf, "Hz")
    c = positive("c", c, "m/s")
    fs = positive("fs", fs, "Hz")
    if fs <= 2.5 * f0:
        raise ConfigError(f"fs = {fs:g} Hz must exceed 2.5 f0 = {2.5 * f0:g} Hz for gated demodulation")
    t_gate = line.gate_times(c)
    t_last = float(t_gate.max()) + line.gate_length / c
    if t_last > 1.0 / prf:
        deepest = float(line.ranges[-1])
        prf_ok = 1.0 / t_last
        raise ConfigError(f"PRF = {prf:g} Hz is too high for the deepest gate at {deepest:.3g} m: its echo "
                          f"returns after {t_last:.3g} s > 1/PRF = {1.0 / prf:.3g} s; max_depth({prf:g} Hz) = "
                          f"{max_depth(prf, c):.4g} m, use PRF <= {math.floor(prf_ok)} Hz")
    lp = pulse_length(f0, a.bandwidth, c)
    if line.gate_length < lp:
        raise ConfigError(f"gate_length = {line.gate_length * 1e3:.3g} mm is shorter than the pulse "
                          f"({lp * 1e3:.3g} mm at f0 = {f0 / 1e6:g} MHz, bandwidth {a.bandwidth:g}); "
                          f"use gate_length >= {lp * 1e3:.3g} mm")
    per = fs / f0
    n_sub = _n_sub(line, f0, c) + 2 * int(margin)
    s_lo = (float(t_gate.min()) - float(t0)) * fs - n_sub * per / 2.0 - per
    s_hi = (float(t_gate.max()) - float(t0)) * fs + n_sub * per / 2.0 + 2 * per
    if s_lo < 0 or s_hi > int(n_samples):
        raise ConfigError(f"the gates need samples {math.floor(s_lo)}..{math.ceil(s_hi)} of the record, which has "
                          f"0..{int(n_samples)} (t0 = {float(t0):g} s, fs = {fs:g} Hz); move the gates or "
                          f"record longer")
    n = int(n_pulses)
    if n < 3:
        raise ConfigError(f"n_pulses = {n} is too short: lag-1 estimation with a wall filter needs >= 3 pulses")
    if cutoff is not None and clutter != "none":
        need = _clutter.min_ensemble_duration(cutoff, "iir" if clutter == "iir" else "regression")
        if n / prf < need:
            raise ConfigError(f"an ensemble of {n} pulses at PRF {prf:g} Hz lasts {n / prf:.4g} s, too short for "
                              f"a wall-filter cut-off of {float(cutoff):g} Hz ({clutter}: needs >= {need:.3g} s, "
                              f"{math.ceil(need * prf)} pulses)")


def _independent_subsamples(line, c, n_sub):
    """Sub-samples of a gate that see different scatterers: gate duration / pulse duration."""
    a = line.array
    t_pulse = 4.0 * math.log(2.0) / (math.pi * float(a.bandwidth) * float(a.f0))
    return float(np.clip(n_sub / (float(a.f0) * t_pulse), 1.0, n_sub))
