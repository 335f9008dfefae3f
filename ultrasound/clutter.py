"""Slow-time clutter (wall) filters: polynomial regression and IIR high-pass, cut-offs in Hz.

Stationary and slowly moving echoes (tank walls, debris, the sensor housing) are far
stronger than the echoes of tracer particles. A wall filter removes them along slow
time (the pulse index, ``axis``, default last) before the Doppler estimators run.

* :func:`regression_filter` projects out the polynomials of degree ``<= order``
  (orthonormalised on the actual pulse times, so staggered ensembles work too).
  :func:`regression_order` picks the largest order whose -3 dB cut-off is at or below
  a requested frequency; mean removal alone (order 0) already cuts at about
  ``0.44 / T`` for an ensemble of duration ``T``, so a cut-off near 1 Hz needs an
  ensemble of about half a second or more.
* :func:`iir_highpass` is a Butterworth high-pass run forwards and backwards
  (zero phase, odd-extension padding against start-up transients); ``cutoff`` is the
  -3 dB frequency of each pass (-6 dB overall). It needs an ensemble of at least
  ``1 / cutoff`` s to settle.

A cut-off the ensemble cannot realise raises :class:`~ultrasound.errors.ConfigError`
naming the ensemble duration and the cut-off.

Examples
--------
>>> import numpy as np
>>> from ultrasound.clutter import wall_filter
>>> prf, n = 1e3, 512
>>> t = np.arange(n) / prf
>>> clutter = 100.0 * (1 + 0.2 * t)                    # strong, slowly varying wall echo
>>> flow = np.exp(2j * np.pi * 40.0 * t)             # 40 Hz Doppler
>>> y = wall_filter(clutter + flow, prf=prf, cutoff=5.0)
>>> bool(np.abs(np.mean(y * np.conj(flow))) > 0.9), bool(np.abs(y.mean()) < 0.05)
(True, True)
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
import scipy.signal as sps

from .validate import finite_array, in_range, positive
from .errors import ConfigError, ParameterError, ShapeError

__all__ = ["regression_basis", "regression_filter", "regression_response", "regression_cutoff",
           "regression_order", "iir_highpass", "wall_filter", "min_ensemble_duration"]


def _move(x, axis):
    a = finite_array("x", x)
    if a.ndim < 1:
        raise ShapeError("x must have a slow-time axis, got a scalar")
    try:
        return np.moveaxis(a, axis, -1)
    except Exception:
        raise ShapeError(f"axis = {axis!r} is out of range for an array of shape {a.shape}") from None


def _order(order) -> int:
    if isinstance(order, bool) or int(order) != order or not 0 <= int(order) <= 32:
        raise ParameterError(f"order = {order!r} must be an integer in [0, 32]")
    return int(order)


def _times(n: int, prf, times):
    if times is None:
        return np.arange(n) / positive("prf", prf, "Hz")
    t = finite_array("times", times, dtype=np.float64).reshape(-1)
    if t.shape != (n,):
        raise ShapeError(f"times must have one entry per pulse, shape ({n},), got {t.shape}")
    if np.any(np.diff(t) <= 0):
        raise ParameterError("times must increase strictly (pulse emission times in s)")
    return t


@lru_cache(maxsize=64)
def _basis_cached(key: bytes, n: int, order: int) -> np.ndarray:
    t = np.frombuffer(key, dtype=np.float64)
    u = 2.0 * (t - t[0]) / (t[-1] - t[0]) - 1.0 if n > 1 else np.zeros(1)
    v = np.polynomial.legendre.legvander(u, order)
    q, _ = np.linalg.qr(v)
    q.setflags(write=False)
    return q


def regression_basis(n, order, *, prf=None, times=None) -> np.ndarray:
    """Orthonormal ``(n, order + 1)`` basis of the polynomials of degree <= ``order``.

    Built on the pulse times (``times`` in s, or ``n / prf`` spacing); Legendre
    polynomials orthonormalised by QR.

    Examples
    --------
    >>> q = regression_basis(16, 2, prf=1e3)
    >>> q.shape, bool(np.allclose(q.T @ q, np.eye(3)))
    ((16, 3), True)
    """
    n = int(n)
    p = _order(order)
    if n < p + 2:
        raise ShapeError(f"an ensemble of {n} pulse(s) is too short for a regression filter of "
                         f"order {p}; it needs at least {p + 2} pulses")
    t = _times(n, 1.0 if prf is None and times is None else prf, times)
    return _basis_cached(np.ascontiguousarray(t).tobytes(), n, p)


def regression_filter(x, order, *, axis=-1, prf=None, times=None):
    """Remove the least-squares polynomial of degree ``order`` along slow time.

    Parameters
    ----------
    x : array_like (real or complex)
        Ensembles, slow time on ``axis``.
    order : int
        Polynomial degree, 0 (mean removal) to 32.
    axis : int
        Slow-time axis.
    prf : float, optional
        PRF in Hz (only the spacing matters for uniform ensembles).
    times : (n,) array_like, optional
        Pulse emission times in s for non-uniform (staggered) ensembles.

    Returns
    -------
    y : ndarray
        Same shape and dtype kind as ``x``.

    Examples
    --------
    >>> import numpy as np
    >>> y = regression_filter(3.0 + 2.0 * np.arange(8.0), 1)
    >>> bool(np.allclose(y, 0.0))
    True
    """
    a = _move(x, axis)
    q = regression_basis(a.shape[-1], order, prf=prf, times=times)
    dt = np.result_type(a.dtype, np.float32)
    qq = q.astype(np.float32 if dt in (np.float32, np.complex64) else np.float64)
    y = a - (a @ qq) @ qq.T
    return np.moveaxis(y.astype(dt, copy=False), -1, axis)


def regression_response(frequency, n, order, *, prf):
    """Power response ``|H(f)|**2`` of the regression filter (fraction of a tone's power kept).

    ``1 - ||Q^H e_f||**2 / n`` for the tone ``e_f = exp(2j pi f t)`` sampled at the pulses.

    Examples
    --------
    >>> round(float(regression_response(0.0, 64, 1, prf=1e3)), 12)
    0.0
    """
    q = regression_basis(n, order, prf=prf)
    t = np.arange(int(n)) / float(prf)
    f = np.atleast_1d(np.asarray(frequency, dtype=np.float64))
    e = np.exp(2j * np.pi * f[:, None] * t[None, :])
    kept = 1.0 - np.sum(np.abs(e @ q) ** 2, axis=1) / int(n)
    kept = np.clip(kept, 0.0, 1.0)
    return kept[0] if np.ndim(frequency) == 0 else kept


def regression_cutoff(n, order, *, prf) -> float:
    """-3 dB cut-off frequency (Hz) of the regression filter of ``order`` on ``n`` pulses.

    Examples
    --------
    >>> round(regression_cutoff(64, 0, prf=64.0), 2)    # mean removal over 1 s
    0.44
    """
    prf = positive("prf", prf, "Hz")
    f = np.linspace(0.0, prf / 2.0, 4097)
    h = regression_response(f, n, order, prf=prf)
    above = np.nonzero(h >= 0.5)[0]
    if above.size == 0:
        return prf / 2.0
    i = int(above[0])
    if i == 0:
        return 0.0
    # linear interpolation between the bracketing frequencies
    f0_, f1_, h0, h1 = f[i - 1], f[i], h[i - 1], h[i]
    return float(f0_ + (0.5 - h0) * (f1_ - f0_) / (h1 - h0))


def min_ensemble_duration(cutoff, method="regression") -> float:
    """Shortest ensemble (s) that can realise a wall-filter ``cutoff`` (Hz).

    ``0.44 / cutoff`` for regression (mean removal), ``1 / cutoff`` for the IIR filter.

    Examples
    --------
    >>> min_ensemble_duration(1.0, "iir")
    1.0
    """
    f = positive("cutoff", cutoff, "Hz")
    if method == "regression":
        return 0.443 / f
    if method == "iir":
        return 1.0 / f
    raise ParameterError(f"method = {method!r}; choose 'regression' or 'iir'")


def regression_order(cutoff, n, *, prf) -> int:
    """Largest polynomial order whose -3 dB cut-off is <= ``cutoff`` (Hz) for ``n`` pulses.

    Raises
    ------
    ConfigError
        If even mean removal (order 0) cuts above ``cutoff``: the ensemble is too short.

    Examples
    --------
    >>> regression_order(10.0, 256, prf=1e3)
    5
    """
    prf = positive("prf", prf, "Hz")
    f = positive("cutoff", cutoff, "Hz")
    if f >= prf / 2:
        raise ParameterError(f"cutoff = {f:g} Hz must be below PRF / 2 = {prf / 2:g} Hz")
    n = int(n)
    dur = n / prf
    if regression_cutoff(n, 0, prf=prf) > f * 1.001:
        raise ConfigError(f"an ensemble of {n} pulses at PRF {prf:g} Hz lasts {dur:.4g} s, too short for a "
                          f"wall-filter cut-off of {f:g} Hz: regression needs >= {min_ensemble_duration(f):.3g} s "
                          f"({math.ceil(min_ensemble_duration(f) * prf)} pulses)")
    best = 0
    for p in range(1, min(32, n - 2) + 1):
        if regression_cutoff(n, p, prf=prf) <= f:
            best = p
        else:
            break
    return best


def iir_highpass(x, *, prf, cutoff, order=4, axis=-1):
    """Zero-phase Butterworth high-pass along slow time.

    Parameters
    ----------
    x : array_like
        Ensembles, slow time on ``axis`` (uniform PRF).
    prf : float
        Pulse repetition frequency, Hz.
    cutoff : float
        -3 dB frequency of one pass, Hz (the forward-backward response is -6 dB there).
    order : int
        Butterworth order (1 to 8).
    axis : int
        Slow-time axis.

    Raises
    ------
    ConfigError
        If the ensemble is shorter than ``1 / cutoff`` (the filter cannot settle).

    Examples
    --------
    >>> import numpy as np
    >>> t = np.arange(2000) / 1e3
    >>> y = iir_highpass(5.0 + np.sin(2 * np.pi * 50 * t), prf=1e3, cutoff=1.0)
    >>> bool(abs(y[200:-200].mean()) < 1e-2), bool(abs(y[200:-200].std() - 2 ** -0.5) < 1e-2)
    (True, True)
    """
    prf = positive("prf", prf, "Hz")
    f = positive("cutoff", cutoff, "Hz")
    if f >= prf / 2:
        raise ParameterError(f"cutoff = {f:g} Hz must be below PRF / 2 = {prf / 2:g} Hz")
    o = int(in_range("order", order, 1, 8))
    a = _move(x, axis)
    n = a.shape[-1]
    if n / prf < min_ensemble_duration(f, "iir"):
        raise ConfigError(f"an ensemble of {n} pulses at PRF {prf:g} Hz lasts {n / prf:.4g} s, shorter than "
                          f"1 / cutoff = {1 / f:.4g} s needed by an IIR wall filter at {f:g} Hz "
                          f"(use >= {math.ceil(prf / f)} pulses, a higher cut-off or the regression filter)")
    sos = sps.butter(o, f, btype="highpass", fs=prf, output="sos")
    pad = min(n - 1, max(3 * o, int(prf / f)))
    y = sps.sosfiltfilt(sos, a, axis=-1, padtype="odd", padlen=pad)
    return np.moveaxis(y.astype(np.result_type(a.dtype, np.float32), copy=False), -1, axis)


def wall_filter(x, *, prf, cutoff, method="regression", axis=-1, times=None, order=None):
    """Clutter filter with a cut-off in Hz: ``"regression"`` (default), ``"iir"`` or ``"none"``.

    For ``"regression"`` the polynomial order is :func:`regression_order` of the cut-off
    (or ``order`` if given); for ``"iir"`` ``order`` is the Butterworth order (default 4).
    ``times`` (pulse times in s) allows staggered ensembles with the regression filter.

    Examples
    --------
    >>> import numpy as np
    >>> y = wall_filter(np.ones(128), prf=1e3, cutoff=20.0)
    >>> bool(np.allclose(y, 0))
    True
    """
    if method == "none":
        return np.asarray(x)
    if method == "regression":
        a = finite_array("x", x)
        n = a.shape[axis] if a.ndim else 0
        if times is not None:
            t = _times(n, None, times)
            prf_eq = (n - 1) / (t[-1] - t[0])
        else:
            prf_eq = positive("prf", prf, "Hz")
        p = regression_order(cutoff, n, prf=prf_eq) if order is None else _order(order)
        return regression_filter(a, p, axis=axis, prf=prf_eq, times=times)
    if method == "iir":
        if times is not None:
            raise ParameterError("the IIR wall filter needs a uniform PRF; use method='regression' for "
                                 "staggered pulse times")
        return iir_highpass(x, prf=prf, cutoff=cutoff, order=4 if order is None else order, axis=axis)
    raise ParameterError(f"method = {method!r}; choose 'regression', 'iir' or 'none'")
