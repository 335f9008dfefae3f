"""Signal conditioning for RF data, along the last (time) axis of arrays of any shape.

Band-pass filtering (zero-phase Butterworth), the analytic signal, IQ demodulation to
complex baseband with decimation, envelope detection, time-gain compensation and log
compression. Times in s, frequencies in Hz, ranges in m.

Examples
--------
>>> import numpy as np
>>> from ultrasound.signal import iq_demodulate, envelope
>>> fs, f0 = 40e6, 5e6
>>> t = np.arange(2000) / fs
>>> rf = np.exp(-((t - 25e-6) * 2e6) ** 2) * np.cos(2 * np.pi * f0 * (t - 25e-6))
>>> iq, fs_iq = iq_demodulate(rf, fs, f0, decimation=4)
>>> fs_iq, iq.shape
(10000000.0, (500,))
>>> round(float(np.abs(iq).max()), 2), round(float(envelope(rf).max()), 2)
(1.0, 1.0)
"""

from __future__ import annotations

import numpy as np
import scipy.fft as sp_fft
import scipy.signal as sps

from .validate import finite_array, in_range, positive
from .errors import ParameterError, ShapeError

__all__ = ["bandpass", "lowpass", "analytic", "iq_demodulate", "envelope", "tgc", "tgc_profile",
           "log_compress"]


def _real(name: str, x) -> np.ndarray:
    a = finite_array(name, x)
    if a.dtype.kind == "c":
        raise ParameterError(f"{name} must be real RF samples, got complex dtype {a.dtype}")
    if a.ndim == 0 or a.shape[-1] < 1:
        raise ShapeError(f"{name} must have a time axis last with >= 1 sample, got shape {a.shape}")
    return a if a.dtype.kind == "f" else a.astype(np.float64)


def _filtfilt(sos, x):
    # sosfiltfilt needs the signal to be longer than its padding; shorten the pad for short records.
    n = x.shape[-1]
    pad = min(3 * (2 * len(sos) + 1), n - 1)
    return sps.sosfiltfilt(sos, x, axis=-1, padlen=max(pad, 0))


def bandpass(x, fs, f_low, f_high, *, order=4):
    """Zero-phase Butterworth band-pass filter along the last axis.

    Parameters
    ----------
    x : array_like
        Real RF samples, time last.
    fs : float
        Sampling rate in Hz.
    f_low, f_high : float
        Pass-band edges (-3 dB) in Hz, ``0 < f_low < f_high < fs / 2``.
    order : int
        Butterworth order (the forward-backward pass doubles it).

    Returns
    -------
    y : ndarray
        Filtered samples, same shape and float dtype as ``x``.

    Examples
    --------
    >>> import numpy as np
    >>> fs = 40e6; t = np.arange(4000) / fs
    >>> x = np.sin(2 * np.pi * 5e6 * t) + np.sin(2 * np.pi * 15e6 * t)
    >>> y = bandpass(x, fs, 3e6, 7e6)
    >>> round(float(np.std(y[500:-500]) * np.sqrt(2)), 2)
    1.0
    """
    a = _real("x", x)
    fs = positive("fs", fs, "Hz")
    f_low = in_range("f_low", f_low, 0.0, fs / 2, "Hz", lo_open=True, hi_open=True)
    f_high = in_range("f_high", f_high, f_low, fs / 2, "Hz", lo_open=True, hi_open=True)
    order = int(in_range("order", order, 1, 12))
    sos = sps.butter(order, [f_low, f_high], btype="bandpass", fs=fs, output="sos")
    return _filtfilt(sos, a).astype(a.dtype, copy=False)


def lowpass(x, fs, f_cut, *, order=4):
    """Zero-phase Butterworth low-pass along the last axis (real or complex samples).

    ``f_cut`` in Hz, ``0 < f_cut < fs / 2``.
    """
    a = finite_array("x", x)
    fs = positive("fs", fs, "Hz")
    f_cut = in_range("f_cut", f_cut, 0.0, fs / 2, "Hz", lo_open=True, hi_open=True)
    sos = sps.butter(int(in_range("order", order, 1, 12)), f_cut, btype="lowpass", fs=fs, output="sos")
    return _filtfilt(sos, a)


def analytic(x):
    """Analytic signal ``x + j H{x}`` along the last axis (complex64 for float32 input).

    Examples
    --------
    >>> import numpy as np
    >>> t = np.arange(256) / 256
    >>> z = analytic(np.cos(2 * np.pi * 16 * t))
    >>> bool(np.allclose(np.abs(z), 1.0))
    True
    """
    a = _real("x", x)
    n = a.shape[-1]
    # zero-pad to a fast FFT length (record lengths like 1500 or 2400 are slow primes-wise)
    z = sps.hilbert(a, N=sp_fft.next_fast_len(n, real=True), axis=-1)[..., :n]
    return z.astype(np.complex64 if a.dtype == np.float32 else np.complex128, copy=False)


def iq_demodulate(x, fs, f0, *, bandwidth=None, decimation=1, t0=0.0, order=4):
    """Demodulate RF to complex baseband (IQ) at ``f0``, low-pass filter and decimate.

    The mixing phase uses absolute time ``t = t0 + n / fs``, so IQ samples of records
    with different ``t0`` share one phase reference (what pulsed Doppler needs). The
    output is scaled by 2 so that ``|iq|`` equals the RF envelope.

    Parameters
    ----------
    x : array_like
        Real RF samples, time last.
    fs : float
        Sampling rate in Hz.
    f0 : float
        Demodulation frequency in Hz, ``0 < f0 < fs / 2``.
    bandwidth : float, optional
        Two-sided bandwidth to keep, Hz; the low-pass cut-off is ``bandwidth / 2``.
        Default ``f0`` (i.e. cut-off ``f0 / 2``).
    decimation : int
        Keep every ``decimation``-th sample; the output rate ``fs / decimation`` must be
        >= ``bandwidth``.
    t0 : float
        Time of sample 0 in s.
    order : int
        Butterworth order of the low-pass.

    Returns
    -------
    iq : ndarray
        Complex baseband samples, time last (complex64 for float32 input).
    fs_out : float
        Sampling rate of ``iq`` in Hz.
    """
    a = _real("x", x)
    fs = positive("fs", fs, "Hz")
    f0 = in_range("f0", f0, 0.0, fs / 2, "Hz", lo_open=True, hi_open=True)
    bw = f0 if bandwidth is None else in_range("bandwidth", bandwidth, 0.0, fs, "Hz", lo_open=True, hi_open=True)
    dec = int(decimation)
    if dec != decimation or dec < 1:
        raise ParameterError(f"decimation = {decimation!r} must be an integer >= 1")
    if fs / dec < bw:
        raise ParameterError(f"decimation {dec} gives fs_out = {fs / dec:g} Hz < bandwidth = {bw:g} Hz; "
                             f"use decimation <= {int(fs // bw)}")
    n = a.shape[-1]
    t = float(t0) + np.arange(n) / fs
    mixer = np.exp(-2j * np.pi * f0 * t)
    bb = a * mixer
    cut = min(bw / 2.0, 0.999 * fs / 2.0)
    sos = sps.butter(int(in_range("order", order, 1, 12)), cut, btype="lowpass", fs=fs, output="sos")
    iq = 2.0 * _filtfilt(sos, bb)
    iq = iq[..., ::dec]
    return iq.astype(np.complex64 if a.dtype == np.float32 else np.complex128, copy=False), fs / dec


def envelope(x):
    """Envelope along the last axis: ``|analytic(x)|`` for real RF, ``|x|`` for complex data."""
    a = finite_array("x", x)
    if a.dtype.kind == "c":
        return np.abs(a)
    return np.abs(analytic(a))


def _ranges(n, fs, c, t0):
    t = float(t0) + np.arange(n) / fs
    return c * t / 2.0


def tgc(x, fs, *, c, alpha=0.0, spreading=1.0, t0=0.0, r_ref=None):
    """Time-gain compensation for attenuation and spreading, along the last axis.

    Sample ``n`` (time ``t = t0 + n / fs``, range ``r = c t / 2``) is multiplied by
    ``(r / r_ref) ** spreading * exp(2 alpha r)``.

    Parameters
    ----------
    x : array_like
        Samples (real or complex), time last.
    fs : float
        Sampling rate in Hz.
    c : float
        Speed of sound in m/s.
    alpha : float
        One-way amplitude attenuation in Np/m at the pulse frequency (see
        :func:`ultrasound.medium.attenuation_water`).
    spreading : float
        Spreading exponent: 1 for a planar reflector, 2 for a point scatterer.
    t0 : float
        Time of sample 0 in s (must be >= 0).
    r_ref : float, optional
        Range in m where the spreading gain is 1; default the range of the last sample.

    Returns
    -------
    y : ndarray
        Compensated samples.
    """
    a = finite_array("x", x)
    if a.ndim == 0:
        raise ShapeError("x must have a time axis last")
    fs = positive("fs", fs, "Hz")
    c = positive("c", c, "m/s")
    alpha = in_range("alpha", alpha, 0.0, 1e4, "Np/m")
    spreading = in_range("spreading", spreading, 0.0, 4.0)
    t0 = in_range("t0", t0, 0.0, np.inf, "s")
    r = _ranges(a.shape[-1], fs, c, t0)
    ref = r[-1] if r_ref is None else positive("r_ref", r_ref, "m")
    if ref <= 0:
        raise ParameterError("r_ref must be > 0 m; the record has a single sample at t0 = 0")
    gain = (np.maximum(r, 0.0) / ref) ** spreading * np.exp(2.0 * alpha * r)
    out = a * gain.astype(a.real.dtype if a.dtype.kind in "fc" else np.float64)
    return out


def tgc_profile(x, fs, gains_db, step):
    """Apply a piecewise-linear gain table (dB) along the last axis.

    ``gains_db[k]`` is the gain at time ``k * step`` s after the first sample; between steps the
    dB value is interpolated linearly and held after the last one. This is the form
    of hardware TGC tables (e.g. 32 steps of 8 us).
    """
    a = finite_array("x", x)
    g = finite_array("gains_db", gains_db, dtype=np.float64)
    if g.ndim != 1 or g.size < 1:
        raise ShapeError(f"gains_db must be 1-D with >= 1 value, got shape {g.shape}")
    step = positive("step", step, "s")
    fs = positive("fs", fs, "Hz")
    t = np.arange(a.shape[-1]) / fs
    db = np.interp(t, np.arange(g.size) * step, g)
    return a * (10.0 ** (db / 20.0)).astype(a.real.dtype if a.dtype.kind in "fc" else np.float64)


def log_compress(env, dynamic_range=60.0, reference=None):
    """Log-compress an envelope to dB relative to ``reference``, clipped at ``-dynamic_range``.

    Parameters
    ----------
    env : array_like
        Non-negative envelope (or any magnitude); complex input uses ``abs``.
    dynamic_range : float
        Displayed range in dB (> 0).
    reference : float, optional
        The 0 dB level; default the maximum of ``env``.

    Returns
    -------
    db : ndarray
        Values in ``[-dynamic_range, 0]`` (above-reference values give > 0 if a
        reference is passed).

    Examples
    --------
    >>> log_compress([1.0, 0.1, 0.0], 40.0).tolist()
    [0.0, -20.0, -40.0]
    """
    e = np.abs(finite_array("env", env, dtype=None)).astype(np.float64)
    dr = positive("dynamic_range", dynamic_range, "dB")
    ref = float(e.max()) if reference is None and e.size else float(reference or 0.0)
    if ref <= 0.0:
        return np.full(e.shape, -dr)
    with np.errstate(divide="ignore"):
        db = 20.0 * np.log10(e / ref)
    return np.maximum(db, -dr)
