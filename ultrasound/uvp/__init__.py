"""UVP: measurement lines, range gates and the chain from RF ensembles to velocity vectors.

Chain (per measurement line, one transmit per pulse, all elements of the sub-array
receive, or with ``MeasurementLine(..., receivers=dual_plane_array)`` all 14 elements of
both sub-arrays, which makes the vector fit 3-D)::

    RF (n_pulses, n_rx, n_samples)
      -> gated quadrature demodulation: for gate g and receiver i, ``n_sub`` IQ samples
         ``round(fs / f0)`` RF samples (one carrier period) apart, each the RF mixed with
         exp(-2j pi f0 t) and summed with a two-period Hann window (it nulls the 2 f0
         image), centred within half a period on the two-way time of the gate for that
         receiver (transmit path + gate -> element i); the windows start on the grid
         ``round(fs / f0) * k``, which all gates share
      -> slow-time wall filter (regression or IIR, cut-off in Hz)
      -> Kasai / Loupas / staggered-PRT / extended autocorrelation per (gate, receiver),
         R averaged over the gate's sub-samples
      -> validity (coherence |R(k)| / R(0) >= min_coherence) per channel
      -> weighted least-squares vector per gate (:func:`ultrasound.vector.reconstruct`), its
         covariance recalibrated against the scatter of half-gate fits and of neighbouring
         gates (:func:`calibrated_covariance`, :mod:`ultrasound.uvp._covariance`)

Velocities: sensor frame, m/s; ``axial`` is the along-beam component, positive away
from the probe.

Physical limits: :func:`nyquist_velocity` ``c PRF / (4 f0)``, :func:`max_depth`
``c / (2 PRF)``, their product ``c**2 / (8 f0)``. :func:`check_configuration` raises
:class:`~ultrasound.errors.ConfigError` for a PRF too high for the deepest gate, a gate
shorter than the pulse, an ensemble too short for the wall-filter cut-off, or gates
outside the recorded samples.

Examples
--------
>>> from ultrasound.uvp import nyquist_velocity, max_depth
>>> round(nyquist_velocity(4e3, 4e6, 1480.0), 4), round(max_depth(4e3, 1480.0), 4)
(0.37, 0.185)
>>> round(nyquist_velocity(4e3, 4e6, 1480.0) * max_depth(4e3, 1480.0), 6)   # c**2 / (8 f0)
0.06845
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from .. import clutter as _clutter
from .. import doppler as _doppler
from .._validate import finite_array, in_range, positive
from ..array import DualPlaneArray, LinearArray, receive_subarrays
from ..errors import BackendError, ConfigError, DataError, ParameterError, ShapeError
from ..vector import design_matrix, solve, unit_vectors

__all__ = ["nyquist_velocity", "max_depth", "max_prf", "depth_velocity_product", "pulse_length",
           "MeasurementLine", "check_configuration", "gate_iq", "LineResult", "process_line",
           "FlowMap", "flow_map", "effective_rows", "LineProcessor", "calibrated_covariance"]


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


# -- gated quadrature demodulation ------------------------------------------------------

def _gate_starts(line, *, c, fs, t0, n_sub):
    """First RF sample index of each sub-window, (n_gates, n_rx, n_sub), and the window length.

    Windows start on the grid ``step * k`` (``step = round(fs / f0)``, k integer), the
    gate's ``n_sub`` consecutive grid points centred on its two-way time.

    Each IQ sub-sample is a Hann-weighted sum over two carrier periods: the window's
    zeros at 2 f0 +- f0/2 keep the image of the mixing out (a one-period boxcar leaks it
    at -15 dB for a 60 % band pulse, which biases slow velocities low by several %).
    """
    f0 = float(line.array.f0)
    step = int(round(fs / f0))                                # sub-sample spacing, samples
    length = 2 * step
    tg = line.gate_times(c)                                   # (G, I)
    centre = (tg - float(t0)) * fs                            # fractional sample
    # every window starts on the grid step * k (k integer), so that all gates of a receiver share
    # one sub-sample grid (the real-time kernel demodulates each grid point once, see
    # ultrasound.uvp._fused); the gate's sub-samples are the n_sub grid points centred on it
    # (within half a carrier period of the exact centre)
    k0 = np.round((centre - length / 2.0) / step - (n_sub - 1) / 2.0).astype(np.int64)
    start = step * (k0[..., None] + np.arange(n_sub))
    return start, length


def _mixer(n_samples, fs, f0, t0):
    t = float(t0) + np.arange(int(n_samples)) / fs
    ph = 2.0 * np.pi * f0 * t
    return np.cos(ph).astype(np.float32), (-np.sin(ph)).astype(np.float32)


def _window(length):
    w = np.sin(np.pi * (np.arange(length) + 0.5) / length) ** 2       # periodic Hann
    return (w * (2.0 / w.sum())).astype(np.float32)                   # |iq| = envelope


def _gate_iq_numpy(rf, start, length, cos_t, sin_t):
    idx = start[..., None] + np.arange(length)               # (G, I, M, L)
    g, i_, m, _ = idx.shape
    ch = np.arange(i_)[None, :, None, None]
    seg = rf[:, ch, idx] * _window(length)                    # (N, G, I, M, L)
    re = np.einsum("ngiml,giml->gimn", seg, cos_t[idx], optimize=True)
    im = np.einsum("ngiml,giml->gimn", seg, sin_t[idx], optimize=True)
    return (re + 1j * im).astype(np.complex64)


_NUMBA = {}


def _numba_kernels():
    if _NUMBA:
        return _NUMBA
    try:
        import numba as nb
    except ImportError as exc:  # pragma: no cover - numba is a dependency
        raise BackendError(f"backend 'numba' needs numba: {exc}") from None
    from .._jit import njit

    @njit(parallel=True, cache=True, fastmath=True)
    def gate_iq_k(rf, start, length, cos_t, sin_t, win, out):
        # one task per RF row (pulse, receiver): the row stays in L1 while all its gates are
        # summed, and the results go out contiguously as (receiver, pulse, gate, sub-sample)
        n_p = rf.shape[0]
        g_n, i_n, m_n = start.shape
        for ni in nb.prange(n_p * i_n):
            n = ni // i_n
            i = ni % i_n
            for g in range(g_n):
                for m in range(m_n):
                    s0 = start[g, i, m]
                    re = 0.0
                    im = 0.0
                    for s in range(length):
                        x = rf[n, i, s0 + s] * win[s]
                        re += x * cos_t[s0 + s]
                        im += x * sin_t[s0 + s]
                    out[i, n, g, m] = complex(re, im)

    @njit(parallel=True, cache=True, fastmath=True)
    def regress_corr_k(iq, q, lag, r0, rk, r10, rkm, r0m):
        # iq: (G, I, M, N) complex64; q: (N, P) orthonormal basis (P may be 0)
        g_n, i_n, m_n, n_p = iq.shape
        p_n = q.shape[1]
        for gi in nb.prange(g_n * i_n):
            g = gi // i_n
            i = gi % i_n
            buf = np.empty((m_n, n_p), dtype=np.complex128)
            for m in range(m_n):
                for n in range(n_p):
                    buf[m, n] = iq[g, i, m, n]
                for p in range(p_n):
                    acc = 0.0 + 0.0j
                    for n in range(n_p):
                        acc += q[n, p] * buf[m, n]
                    for n in range(n_p):
                        buf[m, n] -= acc * q[n, p]
            s0 = 0.0
            sk = 0.0 + 0.0j
            s10 = 0.0 + 0.0j
            for m in range(m_n):
                p0 = 0.0
                pk = 0.0 + 0.0j
                for n in range(n_p):
                    v = buf[m, n]
                    p0 += v.real * v.real + v.imag * v.imag
                    if n + lag < n_p:
                        pk += v.conjugate() * buf[m, n + lag]
                    if m + 1 < m_n:
                        s10 += v.conjugate() * buf[m + 1, n]
                s0 += p0
                sk += pk
                rkm[g, i, m] = pk / (n_p - lag)
                r0m[g, i, m] = p0 / n_p
            r0[g, i] = s0 / (m_n * n_p)
            rk[g, i] = sk / (m_n * (n_p - lag))
            r10[g, i] = s10 / (max(m_n - 1, 1) * n_p)

    _NUMBA.update(gate_iq=gate_iq_k, regress_corr=regress_corr_k)
    return _NUMBA


def gate_iq(rf, line: MeasurementLine, *, c, fs, t0=0.0, margin=0, backend="numba"):
    """Gated quadrature demodulation of an RF ensemble along ``line``.

    Parameters
    ----------
    rf : (n_pulses, n_rx, n_samples) array_like
        RF per pulse and receiver (``n_rx`` = ``line.n_rx``: the sub-array's elements, or
        all the receivers' in their channel order).
    line : MeasurementLine
    c, fs, t0 : float
        Speed of sound (m/s), sampling rate (Hz), time of sample 0 (s).
    margin : int
        Extra sub-samples on each side of each gate (for the EAM search).
    backend : {"numba", "numpy"}

    Returns
    -------
    iq : (n_gates, n_rx, n_sub + 2 margin, n_pulses) complex64
        Sub-samples spaced ``round(fs / f0)`` RF samples (one carrier period ``1 / f0``
        when ``fs / f0`` is an integer), each ``sum w rf exp(-2j pi f0 t)`` over two periods
        (``L = 2 round(fs / f0)`` samples) with a Hann window ``w`` scaled so that ``|iq|`` is
        the echo envelope. Windows start on RF samples ``round(fs / f0) * k``: the gate's
        sub-samples are the grid points centred on its two-way time (within half a period).
    fs_sub : float
        Sub-sample rate (Hz), ``fs / (fs / f0) = f0``.
    """
    x = finite_array("rf", rf)
    if x.ndim != 3 or x.shape[1] != line.n_rx:
        raise ShapeError(f"rf must have shape (n_pulses, {line.n_rx}, n_samples), got {x.shape}")
    x = np.ascontiguousarray(x, dtype=np.float32)
    fs = positive("fs", fs, "Hz")
    c = positive("c", c, "m/s")
    f0 = float(line.array.f0)
    n_sub = _n_sub(line, f0, c) + 2 * int(margin)
    start, length = _gate_starts(line, c=c, fs=fs, t0=t0, n_sub=n_sub)
    if start.min() < 0 or start.max() + length > x.shape[-1]:
        raise ConfigError(f"the gates need RF samples {int(start.min())}..{int(start.max() + length)}, the record "
                          f"has 0..{x.shape[-1]}; move the gates, change t0 or record longer")
    cos_t, sin_t = _mixer(x.shape[-1], fs, f0, t0)
    if backend == "numpy":
        iq = _gate_iq_numpy(x, start, length, cos_t, sin_t)
    elif backend == "numba":
        k = _numba_kernels()
        tmp = np.empty((start.shape[1], x.shape[0], start.shape[0], start.shape[2]), dtype=np.complex64)
        k["gate_iq"](x, np.ascontiguousarray(start), int(length), cos_t, sin_t, _window(length), tmp)
        iq = np.ascontiguousarray(tmp.transpose(2, 0, 3, 1))          # (gate, receiver, sub, pulse)
    else:
        raise BackendError(f"backend = {backend!r}; choose 'numba' or 'numpy'")
    return iq, f0


def effective_rows(line: MeasurementLine, c, *, n_angles=1201, max_angle=math.radians(80.0),
                   spreading=True, return_centroids=False):
    """Doppler sensitivities ``d f_Di / d V`` of each gate and receiver over its measurement volume.

    A gate of receiver ``i`` is not a point: it is the shell of points whose transmit +
    receive travel time falls in the gate, weighted by the transmitted field and the
    element's directivity. With a wide (unfocused, sparse, grating-lobed) transmit beam
    the receive directivity of an off-centre element pulls its volume toward its own
    axis, which flattens the across-array Doppler slope that carries the lateral
    velocity. For uniformly seeded tracers the Kasai estimate is the power-weighted mean
    Doppler over the shell, so the sensitivity row is (linearised, Re of the cross terms
    of the transmit paths ``e, e'``)::

        a_i = (f0 / c) sum_psi D_i**2 sum_{e,e'} C_ee' (u_e' + u_i)  /  sum_psi D_i**2 sum_{e,e'} C_ee'
        C_ee' = A_e A_e' cos(2 pi f0 (t_e - t_e')) exp(-(t_e - t_e')**2 / (4 sigma_t**2))

    with the shell sampled at the gate range over angles ``psi`` about the transmit
    origin, ``A_e`` the apodised, directive (and, with ``spreading``, 1/r) amplitude of
    transmit element ``e``, ``t_e`` its firing delay plus travel time, ``u`` unit vectors
    from the point toward the elements and ``sigma_t`` the Gaussian pulse envelope width.
    A point gate (:func:`ultrasound.vector.design_matrix`) is the narrow-beam limit.

    The shell is sampled in the transmitting array's plane (the model, like the
    simulator, has no elevation aperture; a thin seeding slab stands for the elevation
    beam). With ``line.receivers`` a :class:`~ultrasound.array.DualPlaneArray`, the
    other sub-array's elements look at that plane from outside it: their ``u_i`` has a
    component across the plane (what makes the fit 3-D) and their ``D_i`` is their own
    sub-array's directivity (its normal, axis and element width). Their gate is not the
    circle of the gate range: for receiver ``r_i`` (17 mm from the transmitting array
    on the seed sensor) the shell is the curve of equal transmit range plus receive path,
    ``rho + |o + rho d(psi) - r_i| = R + |g - r_i|``, sampled at the same angles. (The
    circle, kept for the transmitting array's own elements, misplaces it: measured on
    the seed sensor, the upper receivers' Doppler sensitivity to the velocity across a
    lower-array transmit came out 13 % low.)

    Returns
    -------
    rows : (n_gates, n_rx, 3) ndarray
        Hz per (m/s), for :func:`ultrasound.vector.solve`.
    centroids : (n_gates, 3) ndarray
        Only with ``return_centroids``: the power-weighted centre of each gate's
        measurement volume (all receivers), m. For the sparse seed probe a steered line's
        volume stays near the array axis: this, not the nominal gate, is where it measures.
    """
    a = line.array
    c = positive("c", c, "m/s")
    f0 = float(a.f0)
    sig_f = float(a.bandwidth) * f0 / (2.0 * math.sqrt(2.0 * math.log(2.0)))
    sig_t = 1.0 / (2.0 * math.pi * sig_f)
    delays, ap = line.transmit_law(c)
    tx = np.nonzero(ap)[0]
    psi = np.linspace(-float(max_angle), float(max_angle), int(n_angles))
    u = line.direction
    v = math.cos(line.theta) * np.asarray(a.axis) - math.sin(line.theta) * np.asarray(a.normal)
    dirs = np.cos(psi)[:, None] * u[None, :] + np.sin(psi)[:, None] * v[None, :]        # (P, 3)
    out = np.empty((line.n_gates, line.n_rx, 3))
    cen = np.empty((line.n_gates, 3))
    el = a.positions
    tch = line.transmit_channels
    # the other sub-array's elements (bistatic, out of the transmitting plane): channel, sub-array, element
    cross, off = [], 0
    for sub in line.rx_subarrays:
        if off != int(tch[0]):
            cross.extend((off + k, sub, k) for k in range(sub.n_elements))
        off += sub.n_elements

    def tx_terms(pts):
        d_el = el[None, :, :] - pts[:, None, :]                                           # (P, E, 3)
        r_el = np.linalg.norm(d_el, axis=-1)                                              # (P, E)
        u_el = d_el / r_el[..., None]
        dirv = a.directivity(pts, c)                                                      # (E, P)
        D = dirv.T                                                                        # (P, E)
        amp = ap[None, tx] * D[:, tx] / (r_el[:, tx] if spreading else 1.0)              # (P, T)
        t_e = delays[None, tx] + r_el[:, tx] / c                                          # (P, T)
        dt = t_e[:, :, None] - t_e[:, None, :]                                            # (P, T, T)
        cmat = amp[:, :, None] * amp[:, None, :] * np.cos(2 * np.pi * f0 * dt) * np.exp(-dt**2 / (4 * sig_t**2))
        w_tx = cmat.sum(axis=(1, 2))                                                      # (P,)
        dir_tx = np.einsum("pab,pbk->pk", cmat, u_el[:, tx, :])                          # (P, 3): sum C u_e'
        return D, r_el, u_el, w_tx, dir_tx

    for g, rng_ in enumerate(line.ranges):
        pts = line.origin[None, :] + rng_ * dirs                                          # (P, 3)
        D, r_el, u_el, w_tx, dir_tx = tx_terms(pts)
        rx_w = (D / (r_el if spreading else 1.0)) ** 2                                    # (P, I)
        num = (np.einsum("pi,pk->ik", rx_w, dir_tx)
               + np.einsum("pi,p,pik->ik", rx_w, w_tx, u_el))                           # (I, 3)
        den = np.einsum("pi,p->i", rx_w, w_tx)
        wp = rx_w.sum(axis=1) * w_tx
        if not cross:
            out[g] = (f0 / c) * num / den[:, None]
            cen[g] = (wp @ pts) / wp.sum()
            continue
        out[g, tch] = (f0 / c) * num / den[:, None]
        c_num, c_den = wp @ pts, wp.sum()
        gate = line.positions[g]
        for ch, sub, k in cross:
            # this receiver's shell: transmit range + path to the element = that of the gate centre,
            # rho + |o + rho d - r| = L, i.e. rho = (L**2 - |b|**2) / (2 (L + d.b)), b = o - r
            r_i = line.rx_positions[ch]
            b = line.origin - r_i
            L = rng_ + float(np.linalg.norm(gate - r_i))
            rho = (L * L - float(b @ b)) / (2.0 * (L + dirs @ b))                          # (P,)
            if np.all(np.abs(rho - rng_) <= 1e-12 * rng_):
                # b normal to the transmitting plane (a receiver straight across from the transmit
                # origin, e.g. the lower elements for an upper-array line): the shell is the circle
                p_i, w_i, dir_i = pts, w_tx, dir_tx
            else:
                p_i = line.origin[None, :] + rho[:, None] * dirs                           # (P, 3)
                _, _, _, w_i, dir_i = tx_terms(p_i)
            d_i = r_i[None, :] - p_i
            r_ri = np.linalg.norm(d_i, axis=-1)
            u_i = d_i / r_ri[:, None]
            D_i = sub.directivity(p_i, c)[k]                                              # own normal, axis, width
            w_r = (D_i / (r_ri if spreading else 1.0)) ** 2                               # (P,)
            out[g, ch] = (f0 / c) * (w_r @ dir_i + (w_r * w_i) @ u_i) / float(w_r @ w_i)
            c_num = c_num + (w_r * w_i) @ p_i
            c_den = c_den + float(w_r @ w_i)
        cen[g] = c_num / c_den
    return (out, cen) if return_centroids else out


class LineResult(NamedTuple):
    """Everything the chain measured on one measurement line (G gates, I receivers).

    positions (G, 3) m; f_doppler, var_doppler (G, I) Hz, Hz**2 (variance of the mean
    estimate); power (G, I); coherence (G, I); channel_valid (G, I) bool; velocity (G, 3)
    m/s; covariance (G, 3, 3) (m/s)**2; condition (G,); flagged (G,) bool; valid (G,) bool
    (at least two coherent channels, one for a single-element probe); axial (G,) along-beam velocity m/s (+ away); axial_std (G,)
    its standard deviation from the covariance; direction (3,) the beam direction; f_mean
    (G, I) mean RF frequency (Loupas; f0 otherwise); principal_direction (G, 3) the unit
    direction the channels determine best (the largest eigenvector of ``sum rows rows^T``,
    close to the beam for a narrow beam, close to the array normal for the sparse seed
    probe whatever the steering); principal (G,) the velocity component along it, m/s;
    principal_std (G,) its standard deviation; centroids (G, 3) m, the centre of each
    gate's measurement volume (the nominal ``positions`` with ``geometry="point"``).
    """

    positions: np.ndarray
    f_doppler: np.ndarray
    var_doppler: np.ndarray
    power: np.ndarray
    coherence: np.ndarray
    channel_valid: np.ndarray
    velocity: np.ndarray
    covariance: np.ndarray
    condition: np.ndarray
    flagged: np.ndarray
    valid: np.ndarray
    axial: np.ndarray
    axial_std: np.ndarray
    direction: np.ndarray
    f_mean: np.ndarray
    principal_direction: np.ndarray
    principal: np.ndarray
    principal_std: np.ndarray
    centroids: np.ndarray


def _independent_subsamples(line, c, n_sub):
    """Sub-samples of a gate that see different scatterers: gate duration / pulse duration."""
    a = line.array
    t_pulse = 4.0 * math.log(2.0) / (math.pi * float(a.bandwidth) * float(a.f0))
    return float(np.clip(n_sub / (float(a.f0) * t_pulse), 1.0, n_sub))


def _spread_var(rkm, r0m, rk, m_eff, prf, lag):
    """Variance (Hz**2) of the gate's Doppler estimate from the scatter of its sub-sample phases.

    Sub-samples a pulse length apart see different scatterers; the power-weighted spread of
    their lag phases about the gate's phase, divided by the number of independent ones,
    measures the speckle (geometric broadening) error that slow-time coherence does not show.
    """
    dev = np.angle(rkm * np.conj(rk)[..., None])
    w = r0m
    wsum = np.maximum(w.sum(axis=-1), 1e-300)
    var_phi = np.sum(w * dev**2, axis=-1) / wsum / max(m_eff, 1.0)
    var_phi = np.minimum(var_phi, math.pi**2 / 3.0)
    return var_phi * (prf / (2.0 * math.pi * lag)) ** 2


def _estimate_var(rho, n_pairs, prf, lag):
    """Variance (Hz**2) of the mean Doppler estimate from the lag coherence and the pair count."""
    r = np.clip(rho, 1e-3, 1.0 - 1e-9)
    var_phi = (1.0 - r**2) / (2.0 * r**2 * np.maximum(n_pairs, 1.0))
    var_phi = np.minimum(var_phi, math.pi**2 / 3.0)          # uniform phase at worst
    return var_phi * (prf / (2.0 * math.pi * lag)) ** 2


def calibrated_covariance(velocity, covariance, valid, rows, var, channel_valid, split=None, *, half=2):
    """Recalibrate the stated covariances of one line's vectors (the numpy reference of the fused kernel).

    See :mod:`ultrasound.uvp._covariance`: per gate, the covariance of the fits of the two halves
    of its sub-samples (``split``) and the second differences of neighbouring gates' vectors,
    each pooled over ``+-half`` gates relative to the stated covariance.

    Parameters
    ----------
    velocity : (G, 3) array_like
        Fitted velocities, m/s.
    covariance : (G, 3, 3) array_like
        Their stated covariances ``(A^T W A)^+``, (m/s)**2.
    valid : (G,) bool array_like
        Gates with a vector; the others keep their covariance.
    rows : (G, I, 3) array_like
        Doppler sensitivities of the fit, Hz per (m/s).
    var : (G, I) array_like
        Channel variances the fit weighted with, Hz**2.
    channel_valid : (G, I) bool array_like
        Channels the fit used.
    split : tuple, optional
        ``(rkm (G, I, M), rk (G, I), f_mean (G, I) Hz, kf = PRF / (2 pi lag) Hz/rad, f0 Hz, loupas)``
        for the split-gate estimate; without it only neighbouring gates are used.
    half : int
        Pooling half-width, gates.

    Returns
    -------
    (G, 3, 3) ndarray
        Calibrated covariances, (m/s)**2.
    """
    from . import _covariance as _cv
    vel = np.ascontiguousarray(velocity, dtype=np.float64)
    cov = np.ascontiguousarray(covariance, dtype=np.float64)
    G = vel.shape[0]
    if vel.shape != (G, 3) or cov.shape != (G, 3, 3):
        raise ShapeError(f"velocity (G, 3) and covariance (G, 3, 3) expected, got {vel.shape} and {cov.shape}")
    usable = np.ascontiguousarray(np.broadcast_to(np.asarray(valid, dtype=bool), (G,)))
    if isinstance(half, bool) or int(half) != half or int(half) < 0:
        raise ParameterError(f"half = {half!r} must be an integer >= 0 (gates)")
    sp = np.zeros((G, 3, 3))
    have = np.zeros(G, dtype=np.bool_)
    if split is not None:
        rkm, rk, f_mean, kf, f0, loupas = split
        rkm = np.ascontiguousarray(rkm, dtype=np.complex128)
        rk = np.ascontiguousarray(rk, dtype=np.complex128)
        fm = np.ascontiguousarray(np.broadcast_to(f_mean, rk.shape), dtype=np.float64)
        rw = np.ascontiguousarray(np.broadcast_to(rows, rk.shape + (3,)), dtype=np.float64)
        vr = np.ascontiguousarray(np.broadcast_to(var, rk.shape), dtype=np.float64)
        cv = np.ascontiguousarray(np.broadcast_to(channel_valid, rk.shape), dtype=np.bool_)
        if rkm.ndim != 3 or rkm.shape[:2] != (G, rk.shape[1]) or rk.shape[0] != G:
            raise ShapeError(f"rkm (G, I, M) and rk (G, I) expected for G = {G}, got {rkm.shape} and {rk.shape}")
        for g in range(G):
            if usable[g]:
                have[g] = _cv.split_gate_covariance(rkm[g], rk[g], fm[g], vr[g], cv[g], rw[g], cov[g], float(kf),
                                                    float(f0), bool(loupas), sp[g])
    out = np.empty_like(cov)
    _cv.calibrate_line(vel, cov, sp, have, usable, int(half), out, *_cv.line_work(G))
    return out


def process_line(rf, line: MeasurementLine, *, prf=None, c, fs, t0=0.0, pulse_times=None,
                 clutter="regression", cutoff=None, clutter_order=None, estimator="loupas", lag=1,
                 dealias=None, max_fold=2, min_coherence=0.5, max_condition=100.0, backend="numba",
                 geometry="volume", rows=None, covariance="calibrated", check=True) -> LineResult:
    """Run the UVP chain on one RF ensemble of a measurement line.

    Parameters
    ----------
    rf : (n_pulses, n_rx, n_samples) array_like
        RF ensemble (time last), e.g. :func:`ultrasound.simulate.ensemble` ``.rf``.
    line : MeasurementLine
    prf : float
        PRF in Hz (uniform ensembles).
    c, fs, t0 : float
        Speed of sound (m/s), RF sampling rate (Hz), time of sample 0 (s).
    pulse_times : (n_pulses,) array_like, optional
        Pulse times (s) of a staggered ensemble (intervals T1, T2, T1, ...); needs
        ``dealias="staggered"``.
    clutter : {"regression", "iir", "none"}
        Wall filter; ``cutoff`` in Hz (default: mean removal / 0.44 / T for regression).
    clutter_order : int, optional
        Force the regression order.
    estimator : {"loupas", "kasai"}
        Loupas (default) scales by the local mean RF frequency of the echoes, Kasai by
        ``f0`` (biased by the attenuation downshift and the pulse spectrum, ~1-4 %).
    lag : int
        Slow-time lag (larger lags for very slow flow: phase per lag grows).
    dealias : {None, "staggered", "eam"}
        Staggered-PRT pair or extended autocorrelation (``max_fold`` folds).
    min_coherence : float
        Channels with ``|R(lag)| / R(0)`` below this are invalid (noise).
    max_condition : float
        Vector gates above this conditioning figure are flagged.
    backend : {"numba", "numpy"}
        Kernels for demodulation and (regression) filter + correlations.
    geometry : {"volume", "point"}
        Doppler sensitivities of the vector fit: measurement-volume averages
        (:func:`effective_rows`, default) or the gate-centre directions ``e_tx + e_rx``.
    rows : (n_gates, n_rx, 3) array_like or (rows, centroids), optional
        Precomputed sensitivities (e.g. ``effective_rows(line, c, return_centroids=True)``
        reused over ensembles).
    covariance : {"calibrated", "model"}
        ``"model"``: the weighted least-squares ``(A^T W A)^+`` with independent channel errors
        of the stated variances (2-3 x optimistic in std on simulated speckle, docs/uvp.md).
        ``"calibrated"`` (default): that covariance recalibrated per gate against the scatter
        of the fits of the two halves of each gate and of the second differences of the
        vectors of neighbouring gates, pooled over +-2 gates
        (:mod:`ultrasound.uvp._covariance`); ``axial_std`` and ``principal_std`` follow it. The
        velocities are the same either way.
    check : bool
        Run :func:`check_configuration` first.

    Returns
    -------
    LineResult
    """
    x = finite_array("rf", rf)
    if x.ndim != 3 or x.shape[1] != line.n_rx:
        raise ShapeError(f"rf must have shape (n_pulses, {line.n_rx}, n_samples), got {x.shape}")
    n_p = x.shape[0]
    c = positive("c", c, "m/s")
    f0 = float(line.array.f0)
    if clutter not in ("regression", "iir", "none"):
        raise ParameterError(f"clutter = {clutter!r}; choose 'regression', 'iir' or 'none'")
    if estimator not in ("kasai", "loupas"):
        raise ParameterError(f"estimator = {estimator!r}; choose 'kasai' or 'loupas'")
    if dealias not in (None, "staggered", "eam"):
        raise ParameterError(f"dealias = {dealias!r}; choose None, 'staggered' or 'eam'")
    if covariance not in ("calibrated", "model"):
        raise ParameterError(f"covariance = {covariance!r}; choose 'calibrated' or 'model'")
    times = None
    if dealias == "staggered":
        if pulse_times is None:
            raise ParameterError("dealias='staggered' needs pulse_times (s) with alternating intervals T1, T2")
        times = finite_array("pulse_times", pulse_times, dtype=np.float64).reshape(-1)
        if times.shape != (n_p,):
            raise ShapeError(f"pulse_times must have shape ({n_p},), got {times.shape}")
        d = np.diff(times)
        t1, t2 = float(np.mean(d[0::2])), float(np.mean(d[1::2]))
        if np.any(np.abs(d[0::2] - t1) > 1e-9 + 1e-6 * t1) or np.any(np.abs(d[1::2] - t2) > 1e-9 + 1e-6 * t2):
            raise ParameterError("pulse_times must alternate two intervals T1, T2 for staggered dealiasing")
        prf_eff = 1.0 / t1                                   # gates must fit in the shorter interval
        prf_check = 1.0 / min(t1, t2)
    else:
        if pulse_times is not None:
            raise ParameterError("pulse_times is only used with dealias='staggered'; give prf")
        prf_eff = positive("prf", prf, "Hz")
        prf_check = prf_eff
    margin = (int(max_fold) + 1) if dealias == "eam" else 0
    if check:
        check_configuration(line, prf=prf_check, c=c, fs=fs, n_samples=x.shape[-1], n_pulses=n_p, t0=t0,
                            cutoff=cutoff, clutter=clutter, margin=margin)
    iq, _ = gate_iq(x, line, c=c, fs=fs, t0=t0, margin=margin, backend=backend)
    G, I, M, N = iq.shape
    k = _doppler._lag(lag)
    # wall filter + correlations
    if clutter == "regression":
        if times is not None:
            prf_eq = (n_p - 1) / (times[-1] - times[0])
        else:
            prf_eq = prf_eff
        if clutter_order is not None:
            order = int(clutter_order)
        elif cutoff is not None:
            order = _clutter.regression_order(cutoff, n_p, prf=prf_eq)
        else:
            order = 0
        q = _clutter.regression_basis(n_p, order, prf=prf_eq, times=times)
    else:
        q = np.zeros((n_p, 0))
    fast = (backend == "numba" and dealias is None and clutter != "iir")
    if clutter == "iir":
        if cutoff is None:
            raise ParameterError("clutter='iir' needs cutoff (Hz)")
        iq = _clutter.iir_highpass(iq, prf=prf_eff, cutoff=cutoff, axis=-1).astype(np.complex64)
    elif not fast and clutter == "regression":
        iq = (iq - (iq @ q.astype(np.float32)) @ q.T.astype(np.float32)).astype(np.complex64)
    core = iq[:, :, margin:M - margin, :] if margin else iq
    f_mean = np.full((G, I), f0)
    if fast:
        kern = _numba_kernels()
        r0 = np.empty((G, I))
        rk = np.empty((G, I), dtype=np.complex128)
        r10 = np.empty((G, I), dtype=np.complex128)
        rkm = np.empty(core.shape[:3], dtype=np.complex128)
        r0m = np.empty(core.shape[:3])
        kern["regress_corr"](np.ascontiguousarray(core), np.ascontiguousarray(q, dtype=np.float64), k, r0, rk, r10,
                             rkm, r0m)
        phi = np.angle(rk)
    elif dealias is None:
        r0m, rkm = _doppler.lag_correlation(core, k, axis=-1)
        r0, rk = r0m.mean(axis=-1), rkm.mean(axis=-1)
        r10 = np.mean(np.conj(core[:, :, :-1, :]) * core[:, :, 1:, :], axis=(-2, -1))
        phi = np.angle(rk)
    if dealias is None:
        fd = prf_eff * phi / (2.0 * math.pi * k)
        if estimator == "loupas":
            f_mean = f0 + f0 * np.angle(r10) / (2.0 * math.pi)
            f_mean = np.where(f_mean > 0, f_mean, f0)
            fd = fd * f0 / f_mean            # f0/c (e_tx+e_rx).V at the echoes' mean frequency
        rho = _doppler.coherence(r0, rk)
        m_eff = _independent_subsamples(line, c, M)
        n_pairs = (N - k) * m_eff
        var_fd = np.maximum(_estimate_var(rho, n_pairs, prf_eff, k),
                            _spread_var(rkm, r0m, rk, m_eff, prf_eff, k))
        if estimator == "loupas":
            var_fd = var_fd * (f0 / f_mean) ** 2
    elif dealias == "staggered":
        rkm = None
        est = _doppler.staggered_autocorrelation(core, t1=t1, t2=t2, f0=f0, c=c, axis=-1, average=-2)
        fd = -2.0 * f0 * est.velocity / c
        r0 = est.power
        i_a = np.arange(0, N - 1, 2)
        ra = np.mean(np.conj(core[..., i_a]) * core[..., i_a + 1], axis=(-2, -1))
        rho = _doppler.coherence(r0, ra)
        var_fd = _estimate_var(rho, i_a.size * M / 2.0, 1.0 / t1, 1)
    else:  # eam
        rkm = None
        est = _doppler.extended_autocorrelation(iq, prf=prf_eff, f0=f0, c=c, fs=f0, lag=k, max_fold=max_fold,
                                                axis=-1, fast_axis=-2, margin=margin)
        fd = -2.0 * f0 * est.velocity / c
        r0, rk = _doppler.lag_correlation(core, k, axis=-1, average=-2)
        rho = _doppler.coherence(r0, rk)
        var_fd = _estimate_var(rho, (N - k) * M / 2.0, prf_eff, k)
    in_range("min_coherence", min_coherence, 0.0, 1.0, lo_open=True, hi_open=True)
    ch_valid = (rho >= min_coherence) & (r0 > 0)
    centroids = None
    if rows is None:
        if geometry == "volume":
            rows, centroids = effective_rows(line, c, return_centroids=True)
        elif geometry == "point":
            rows = design_matrix(line.e_tx(), line.e_rx(), f0=f0, c=c)
        else:
            raise ParameterError(f"geometry = {geometry!r}; choose 'volume' or 'point'")
    elif isinstance(rows, tuple):
        rows, centroids = rows
    if centroids is None:
        centroids = line.positions
    fit = solve(fd, var_fd, rows, max_condition=max_condition, valid=ch_valid)
    u = line.direction
    axial = fit.velocity @ u
    valid = ch_valid.sum(axis=1) >= min(2, I)
    rows_b = np.broadcast_to(np.asarray(rows, dtype=np.float64), (G, I, 3))
    cov = fit.covariance
    if covariance == "calibrated":
        split = None if rkm is None else (rkm, rk, f_mean, prf_eff / (2.0 * math.pi * k), f0, estimator == "loupas")
        cov = calibrated_covariance(fit.velocity, cov, valid, rows_b, var_fd, ch_valid, split)
    axial_std = np.sqrt(np.maximum(np.einsum("i,gij,j->g", u, cov, u), 0.0))
    ng = np.einsum("gi,gik,gil->gkl", ch_valid.astype(np.float64), rows_b, rows_b)
    _, evec = np.linalg.eigh(ng)
    pdir = evec[..., :, -1]
    pdir = pdir * np.where(pdir @ u < 0, -1.0, 1.0)[:, None]
    princ = np.einsum("gk,gk->g", fit.velocity, pdir)
    princ_std = np.sqrt(np.maximum(np.einsum("gi,gij,gj->g", pdir, cov, pdir), 0.0))
    return LineResult(line.positions, fd, var_fd, r0, rho, ch_valid, fit.velocity, cov,
                      fit.condition, fit.flagged, valid, axial, axial_std, u, f_mean, pdir, princ, princ_std,
                      np.asarray(centroids, dtype=np.float64))


class FlowMap(NamedTuple):
    """A steering sweep: velocity vectors with covariances at gate positions (sensor frame).

    positions (n, 3) m; velocity (n, 3) m/s; covariance (n, 3, 3) (m/s)**2; axial (n,) m/s
    along each gate's beam (+ away); axial_std (n,); valid (n,) bool; flagged (n,) bool;
    condition (n,); line_index (n,) int; theta (n,) rad of the gate's line;
    principal_direction (n, 3), principal (n,), principal_std (n,): the best-measured
    component (see :class:`LineResult`); centroids (n, 3) m, measurement-volume centres.
    """

    positions: np.ndarray
    velocity: np.ndarray
    covariance: np.ndarray
    axial: np.ndarray
    axial_std: np.ndarray
    valid: np.ndarray
    flagged: np.ndarray
    condition: np.ndarray
    line_index: np.ndarray
    theta: np.ndarray
    principal_direction: np.ndarray
    principal: np.ndarray
    principal_std: np.ndarray
    centroids: np.ndarray


def flow_map(ensembles, lines, **kwargs) -> FlowMap:
    """Process one RF ensemble per measurement line and stack the gates into a :class:`FlowMap`.

    ``ensembles`` is a sequence of RF arrays (n_pulses, n_rx, n_samples), one per line
    in ``lines``; ``kwargs`` go to :func:`process_line` (``prf``, ``c``, ``fs``, ...).
    """
    ens = list(ensembles)
    lns = list(lines)
    if len(ens) != len(lns) or not lns:
        raise ShapeError(f"need one ensemble per line, got {len(ens)} ensembles for {len(lns)} lines")
    res = [process_line(e, ln, **kwargs) for e, ln in zip(ens, lns)]
    idx = np.concatenate([np.full(ln.n_gates, i) for i, ln in enumerate(lns)])
    th = np.concatenate([np.full(ln.n_gates, ln.theta) for ln in lns])
    cat = lambda name: np.concatenate([getattr(r, name) for r in res])  # noqa: E731
    return FlowMap(cat("positions"), cat("velocity"), cat("covariance"), cat("axial"), cat("axial_std"),
                   cat("valid"), cat("flagged"), cat("condition"), idx, th, cat("principal_direction"),
                   cat("principal"), cat("principal_std"), cat("centroids"))


class LineProcessor:
    """The UVP chain of one measurement line, set up once and run on every ensemble (real time).

    Precomputes, for a fixed line, PRF, record length and ensemble length, everything
    that does not depend on the echoes: the gate windows of every receiver (in blocks of
    up to 64 gates), the demodulation table ``w[s] exp(-2j pi f0 s / fs)`` (two-period Hann
    window times the carrier, as :func:`gate_iq`, with the carrier phase of each window's
    start factored out), the regression wall-filter basis and the vector-fit sensitivities
    (:func:`effective_rows`). Calling it on an RF ensemble runs one fused, parallel numba
    kernel (see :mod:`ultrasound.uvp._fused`), one task per gate block: gated demodulation
    straight from the acquisition dtype (int16 or float32) over the samples the block's
    gates cover only, wall filter and correlations, then estimator, validity and the
    weighted least-squares vector of each of the block's gates. The result equals
    :func:`process_line` with the same arguments (``backend="numpy"`` runs exactly that,
    the reference).

    Parameters
    ----------
    line : MeasurementLine
    prf, c, fs : float
        PRF (Hz), speed of sound (m/s), RF sampling rate (Hz).
    n_samples, n_pulses : int
        RF samples per pulse and pulses per ensemble the processor will be called with.
    t0 : float
        Time of sample 0 (s).
    cutoff : float, optional
        Regression wall-filter cut-off (Hz); or ``clutter_order`` (default 0: mean removal).
    clutter : {"regression", "none"}
    estimator : {"loupas", "kasai"}
    lag, min_coherence, max_condition, geometry, rows, covariance
        As in :func:`process_line` (``covariance="calibrated"``, the default, recalibrates
        each gate's covariance against the scatter of its half-gate fits and of its
        neighbours, :mod:`ultrasound.uvp._covariance`; ``"model"`` reports ``(A^T W A)^+``).
    backend : {"numba", "numpy"}

    Examples
    --------
    >>> import numpy as np
    >>> from ultrasound.array import load_probe
    >>> line = MeasurementLine(load_probe("rhinous-dual-4mhz").upper, first_gate=0.03, n_gates=4,
    ...                        gate_length=1.5e-3, gate_spacing=2e-3)
    >>> proc = LineProcessor(line, prf=2e3, c=1480.0, fs=16e6, n_samples=1200, n_pulses=16, geometry="point")
    >>> rf = np.random.default_rng(0).integers(-2000, 2000, (16, 7, 1200)).astype(np.int16)
    >>> res = proc(rf)
    >>> res.velocity.shape, bool(res.valid.any())      # white noise: never reported as flow
    ((4, 3), False)
    """

    def __init__(self, line: MeasurementLine, *, prf, c, fs, n_samples, n_pulses, t0=0.0, cutoff=None,
                 clutter="regression", clutter_order=None, estimator="loupas", lag=1, min_coherence=0.5,
                 max_condition=100.0, geometry="volume", rows=None, covariance="calibrated", backend="numba"):
        if not isinstance(line, MeasurementLine):
            raise ParameterError(f"line must be a MeasurementLine, got {type(line).__name__}")
        if covariance not in ("calibrated", "model"):
            raise ParameterError(f"covariance = {covariance!r}; choose 'calibrated' or 'model'")
        self.covariance = covariance
        if clutter not in ("regression", "none"):
            raise ParameterError(f"clutter = {clutter!r}; LineProcessor runs 'regression' or 'none' "
                                 f"(use process_line for 'iir')")
        if estimator not in ("kasai", "loupas"):
            raise ParameterError(f"estimator = {estimator!r}; choose 'kasai' or 'loupas'")
        if backend not in ("numba", "numpy"):
            raise BackendError(f"backend = {backend!r}; choose 'numba' or 'numpy'")
        self.line = line
        self.prf = positive("prf", prf, "Hz")
        self.c = positive("c", c, "m/s")
        self.fs = positive("fs", fs, "Hz")
        self.t0 = float(t0)
        for name, v in (("n_samples", n_samples), ("n_pulses", n_pulses)):
            if isinstance(v, bool) or int(v) != v or int(v) < 1:
                raise ParameterError(f"{name} = {v!r} must be a positive integer")
        self.n_samples, self.n_pulses = int(n_samples), int(n_pulses)
        self.lag = _doppler._lag(lag)
        if self.lag >= self.n_pulses:
            raise ConfigError(f"lag = {self.lag} needs more than {self.lag} pulses, got n_pulses = {self.n_pulses}")
        in_range("min_coherence", min_coherence, 0.0, 1.0, lo_open=True, hi_open=True)
        self.min_coherence = float(min_coherence)
        self.max_condition = positive("max_condition", max_condition)
        self.estimator, self.clutter, self.backend = estimator, clutter, backend
        check_configuration(line, prf=self.prf, c=self.c, fs=self.fs, n_samples=self.n_samples,
                            n_pulses=self.n_pulses, t0=self.t0, cutoff=cutoff, clutter=clutter)
        f0 = float(line.array.f0)
        self.f0 = f0
        if clutter == "regression":
            if clutter_order is not None:
                order = int(clutter_order)
            elif cutoff is not None:
                order = _clutter.regression_order(cutoff, self.n_pulses, prf=self.prf)
            else:
                order = 0
            self.clutter_order = order
            self._q = np.ascontiguousarray(_clutter.regression_basis(self.n_pulses, order, prf=self.prf),
                                           dtype=np.float64)
        else:
            self.clutter_order = None
            self._q = np.zeros((self.n_pulses, 0))
        self._kw = dict(prf=self.prf, c=self.c, fs=self.fs, t0=self.t0, cutoff=cutoff, clutter=clutter,
                        clutter_order=self.clutter_order if clutter == "regression" else None,
                        estimator=estimator, lag=self.lag, min_coherence=self.min_coherence,
                        max_condition=self.max_condition, covariance=covariance)
        n_sub = _n_sub(line, f0, self.c)
        start, length = _gate_starts(line, c=self.c, fs=self.fs, t0=self.t0, n_sub=n_sub)
        if start.min() < 0 or start.max() + length > self.n_samples:
            raise ConfigError(f"the gates need RF samples {int(start.min())}..{int(start.max() + length)}, the "
                              f"record has 0..{self.n_samples}; move the gates, change t0 or record longer")
        win = _window(length)
        st = np.ascontiguousarray(start.transpose(1, 0, 2))                       # (I, G, M)
        self._start = st
        self._length = length
        G_, I_, M_ = start.shape
        step = length // 2                                # _gate_starts' grid: windows start at step * k
        self._step = step
        # demodulation table W[s] = w[s] exp(-2j pi f0 s / fs) (see ultrasound.uvp._fused); taps zero to
        # rounding (half of them for fs = 4 f0) are dropped
        w_c = win.astype(np.float64) * np.exp(-2j * np.pi * f0 * np.arange(length) / self.fs)
        tol = 1e-6 * float(np.abs(w_c).max())
        ri = np.flatnonzero(np.abs(w_c.real) > tol)
        ii = np.flatnonzero(np.abs(w_c.imag) > tol)
        self._taps = (ri.astype(np.int64), w_c.real[ri].astype(np.float32),
                      ii.astype(np.int64), w_c.imag[ii].astype(np.float32))
        # gate blocks (one thread task each) and the grid points each block's gates of each receiver use
        n_bl = max(1, -(-G_ // 64))
        bounds = (np.arange(n_bl + 1) * G_) // n_bl
        k0 = np.ascontiguousarray(st[:, :, 0] // step)                            # (I, G)
        k_lo = np.empty((I_, n_bl), dtype=np.int64)
        k_hi = np.empty((I_, n_bl), dtype=np.int64)
        for b in range(n_bl):
            k_lo[:, b] = k0[:, bounds[b]:bounds[b + 1]].min(axis=1)
            k_hi[:, b] = k0[:, bounds[b]:bounds[b + 1]].max(axis=1) + M_
        self._bounds, self._k_lo, self._k_hi, self._k0 = bounds.astype(np.int64), k_lo, k_hi, k0
        ph = np.exp(-2j * np.pi * f0 * step / self.fs)    # carrier phase step between grid neighbours
        self._ph = (float(ph.real), float(ph.imag))
        self.samples_used = (int(start.min()), int(start.max() + length))
        centroids = None
        if rows is None:
            if geometry == "volume":
                rows, centroids = effective_rows(line, self.c, return_centroids=True)
            elif geometry == "point":
                rows = design_matrix(line.e_tx(), line.e_rx(), f0=f0, c=self.c)
            else:
                raise ParameterError(f"geometry = {geometry!r}; choose 'volume' or 'point'")
        elif isinstance(rows, tuple):
            rows, centroids = rows
        G, I = line.n_gates, line.n_rx
        r = finite_array("rows", rows, dtype=np.float64)
        try:
            r = np.broadcast_to(r, (G, I, 3))
        except ValueError:
            raise ShapeError(f"rows must broadcast to ({G}, {I}, 3), got {r.shape}") from None
        self._rows = np.ascontiguousarray(r)
        # eigen-decomposition of sum_i rows rows^T with every channel valid (the common case), once per line
        lam, vec = np.linalg.eigh(np.einsum("gik,gil->gkl", self._rows, self._rows))
        self._eig = (np.ascontiguousarray(lam), np.ascontiguousarray(vec))
        self._centroids = np.asarray(line.positions if centroids is None else centroids, dtype=np.float64)
        m_eff = _independent_subsamples(line, self.c, n_sub)
        self._m_eff = m_eff
        self._n_pairs = (self.n_pulses - self.lag) * m_eff
        self._n_sub = n_sub
        self._u = np.ascontiguousarray(line.direction, dtype=np.float64)
        self._qt = np.ascontiguousarray(self._q.T, dtype=np.float32)            # (P, N)
        self._positions = line.positions
        self._scratch = None

    def __call__(self, rf) -> LineResult:
        """Process one RF ensemble ``(n_pulses, n_rx, n_samples)`` (int16, or floats) into a :class:`LineResult`.

        Raises
        ------
        ShapeError
            If ``rf`` does not have the configured shape.
        DataError
            If a sample inside a gate window is NaN or infinite (samples outside the
            gates are not read).
        """
        line = self.line
        G, I, M = line.n_gates, line.n_rx, self._n_sub
        shape = (self.n_pulses, I, self.n_samples)
        x = np.asarray(rf)
        if x.shape != shape:
            raise ShapeError(f"rf must have shape {shape} (n_pulses, n_rx, n_samples) as configured, got {x.shape}")
        if self.backend == "numpy":
            return process_line(np.asarray(x, dtype=np.float32), line, rows=(self._rows, self._centroids),
                                backend="numpy", check=False, **self._kw)
        if x.dtype != np.int16 and x.dtype != np.float32:
            if not (np.issubdtype(x.dtype, np.number) and not np.iscomplexobj(x)):
                raise DataError(f"rf must hold real numbers (int16 or float32 preferred), got dtype {x.dtype}")
            x = x.astype(np.float32)
        if not x.flags.c_contiguous:
            x = np.ascontiguousarray(x)
        r0 = np.empty((G, I))
        if self._scratch is None:                  # correlations and calibration work, not returned: kept
            from ._covariance import line_work
            root, inv_root, k_split = line_work(G)[:3]
            self._scratch = (np.empty((G, I), dtype=np.complex128), np.empty((G, I), dtype=np.complex128),
                             np.empty((G, I, M), dtype=np.complex128), np.empty((G, I, M)),
                             np.empty((G, 3, 3)), np.empty(G, dtype=np.bool_), root, inv_root, k_split)
        rk, r10, rkm, r0m = self._scratch[:4]
        calib = self.covariance == "calibrated"
        cov_cal = np.empty((G, 3, 3)) if calib else np.empty((1, 3, 3))
        fd = np.empty((G, I))
        var_fd = np.empty((G, I))
        rho = np.empty((G, I))
        f_mean = np.empty((G, I))
        ch_valid = np.empty((G, I), dtype=np.bool_)
        vel = np.empty((G, 3))
        cov = np.empty((G, 3, 3))
        cond = np.empty(G)
        flagged = np.empty(G, dtype=np.bool_)
        valid = np.empty(G, dtype=np.bool_)
        axial = np.empty(G)
        axial_std = np.empty(G)
        pdir = np.empty((G, 3))
        princ = np.empty(G)
        princ_std = np.empty(G)
        u = self._u
        ri, rv, ii, iv = self._taps
        _fused_kernels()["line"](
            x, self._bounds, self._k_lo, self._k_hi, self._k0, M, self._step, self._length, ri, rv, ii, iv,
            self._qt, self.lag, self._ph[0], self._ph[1], r0, rk, r10, rkm, r0m, self._rows, self._eig[0],
            self._eig[1], u, self.prf, self.f0,
            self.estimator == "loupas", self._m_eff, self._n_pairs, self.min_coherence, self.max_condition, fd,
            var_fd, rho, f_mean, ch_valid, vel, cov, cond, flagged, valid, axial, axial_std, pdir, princ, princ_std,
            calib, 2, *self._scratch[4:], cov_cal)
        if calib:
            cov = cov_cal
        if not np.isfinite(r0).all():
            g, i = np.argwhere(~np.isfinite(r0))[0]
            raise DataError(f"rf holds NaN or inf inside gate {g} of receiver {i} (samples "
                            f"{int(self._start[i, g].min())}..{int(self._start[i, g].max()) + self._length})")
        return LineResult(self._positions.copy(), fd, var_fd, r0, rho, ch_valid, vel, cov, cond, flagged, valid,
                          axial, axial_std, u, f_mean, pdir, princ, princ_std, self._centroids)


def _fused_kernels():
    from ._fused import kernels
    return kernels()
