"""Pulsed-Doppler estimators on slow-time IQ ensembles: Kasai, Loupas, validity, dealiasing.

Conventions
-----------
* IQ data are complex baseband samples demodulated with ``exp(-2j pi f0 t)`` (as
  :func:`ultrasound.signal.iq_demodulate` does). A scatterer whose round-trip path
  shortens between pulses (it approaches the probe) advances the slow-time phase, i.e.
  gives a **positive Doppler frequency** ``f_D``.
* Velocities returned by :func:`autocorrelation`, :func:`loupas` and the dealiasing
  functions are monostatic **along-beam velocities, positive away from the probe**
  (increasing range): ``v = -c f_D / (2 f0)``.
* Slow time (the pulse index) is on ``axis`` (default the last one). Extra axes given in
  ``average`` (e.g. the fast-time samples inside a range gate) are averaged into the
  correlation estimates before the phase is taken (Loupas et al. 1995: averaging R is
  better than averaging the phases).

Estimators
----------
Kasai (1985) lag-``k`` autocorrelation::

    R(k)  = mean_n conj(x[n]) x[n + k]
    f_D   = PRF arg R(k) / (2 pi k)
    v     = -(c PRF / (4 pi f0 k)) arg R(k)
    sigma_v**2 ~ 2 (v_Ny / pi)**2 (1 - |R(k)| / R(0)),   v_Ny = c PRF / (4 f0 k)

(the variance proxy of the Doppler spectrum, Jensen 1996 Eq. 7.48). Loupas et al. (1995)
2D autocorrelation additionally uses the fast-time lag-1 correlation to replace ``f0``
by the local mean RF frequency of the echoes (attenuation shifts it down).

Dealiasing
----------
* :func:`dealias_dual_prf` / :func:`staggered_autocorrelation`: two inter-pulse
  intervals ``T1 != T2`` measure the phases ``2 pi f_D T1`` and ``2 pi f_D T2``; their
  difference is unambiguous for ``|f_D| < 1 / (2 |T1 - T2|)``, and it selects the fold
  of the precise ``T1`` phase. With ``T2 / T1 = 4 / 3`` the range is 3x the Nyquist
  velocity of ``T1``.
* :func:`extended_autocorrelation` (EAM, Ofuchi et al. 2016): the lag-1 phase gives the
  velocity modulo ``2 v_Ny``; for each candidate fold ``k`` the echo envelope must have
  moved by ``delta_k = -(phi + 2 pi k) / (2 pi f0)`` between pulses, and a fast-time
  cross-correlation search picks the fold whose shift matches the echoes.

Examples
--------
>>> import numpy as np
>>> from ultrasound.doppler import autocorrelation
>>> prf, f0, c = 4e3, 4e6, 1480.0
>>> n = np.arange(64)
>>> v_true = 0.05                                   # m/s away from the probe
>>> fd = -2 * f0 * v_true / c
>>> iq = np.exp(2j * np.pi * fd * n / prf)
>>> v, power, var = autocorrelation(iq, prf=prf, f0=f0, c=c)
>>> round(float(v), 6), round(float(power), 6)
(0.05, 1.0)
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from .validate import finite_array, in_range, positive
from .errors import ParameterError, ShapeError

__all__ = ["DopplerEstimate", "LoupasEstimate", "nyquist_velocity", "lag_correlation",
           "doppler_frequency", "autocorrelation", "loupas", "coherence", "validity_mask",
           "dealias_dual_prf", "staggered_autocorrelation", "extended_autocorrelation"]


class DopplerEstimate(NamedTuple):
    """Kasai estimates: ``velocity`` (m/s, + away from the probe), ``power`` (R(0), IQ
    units squared) and ``variance`` (the spectral variance proxy, (m/s)**2)."""

    velocity: np.ndarray
    power: np.ndarray
    variance: np.ndarray


class LoupasEstimate(NamedTuple):
    """Loupas 2D estimates: as :class:`DopplerEstimate` plus the mean RF frequency (Hz)."""

    velocity: np.ndarray
    power: np.ndarray
    variance: np.ndarray
    f_mean: np.ndarray


def nyquist_velocity(prf, f0, c, lag=1):
    """Aliasing limit of the lag-``lag`` autocorrelation, ``c PRF / (4 f0 lag)`` in m/s.

    Examples
    --------
    >>> round(nyquist_velocity(4e3, 4e6, 1480.0), 4)
    0.37
    """
    return positive("c", c, "m/s") * positive("prf", prf, "Hz") / (4.0 * positive("f0", f0, "Hz") * _lag(lag))


def _lag(lag) -> int:
    if isinstance(lag, bool) or int(lag) != lag or int(lag) < 1:
        raise ParameterError(f"lag = {lag!r} must be an integer >= 1 (pulses)")
    return int(lag)


def _norm_axis(a, ndim: int) -> int:
    i = int(a)
    if not -ndim <= i < ndim:
        raise ValueError
    return i % ndim


def _axes(ndim: int, axis, average) -> tuple[int, tuple[int, ...]]:
    try:
        ax = _norm_axis(axis, ndim)
    except Exception:
        raise ShapeError(f"axis = {axis!r} is out of range for an array with {ndim} dimension(s)") from None
    if average is None:
        avg = ()
    else:
        avg_in = (average,) if np.isscalar(average) else tuple(average)
        avg = []
        for a in avg_in:
            try:
                avg.append(_norm_axis(a, ndim))
            except Exception:
                raise ShapeError(f"average axis {a!r} is out of range for {ndim} dimension(s)") from None
        if ax in avg:
            raise ShapeError(f"average axes {average!r} must not include the slow-time axis {axis!r}")
        avg = tuple(sorted(set(avg)))
    return ax, avg


def _iq(name, iq) -> np.ndarray:
    a = finite_array(name, iq)
    if a.dtype.kind not in "fc":
        a = a.astype(np.float64)
    if a.ndim < 1:
        raise ShapeError(f"{name} must have a slow-time axis, got a scalar")
    return a


def lag_correlation(iq, lag=1, *, axis=-1, average=None):
    """Slow-time autocorrelation ``R(0)`` and ``R(lag)`` (means over pulses and ``average``).

    Parameters
    ----------
    iq : array_like, complex
        IQ ensemble, slow time on ``axis``.
    lag : int
        Pulse lag ``k >= 1``; the ensemble must hold more than ``k`` pulses.
    axis : int
        Slow-time axis.
    average : int or tuple of int, optional
        Further axes to average over (e.g. fast-time samples in a gate).

    Returns
    -------
    r0 : ndarray (real)
        Mean power.
    rk : ndarray (complex)
        ``mean conj(x[n]) x[n + k]``.

    Examples
    --------
    >>> import numpy as np
    >>> r0, r1 = lag_correlation(np.exp(0.1j * np.arange(10)))
    >>> round(float(r0), 6), round(float(np.angle(r1)), 6)
    (1.0, 0.1)
    """
    a = _iq("iq", iq)
    k = _lag(lag)
    ax, avg = _axes(a.ndim, axis, average)
    n = a.shape[ax]
    if n <= k:
        raise ShapeError(f"the ensemble has {n} pulse(s) on axis {ax}; lag {k} needs at least {k + 1}")
    x0 = np.take(a, np.arange(0, n - k), axis=ax)
    x1 = np.take(a, np.arange(k, n), axis=ax)
    red = (ax,) + avg
    rk = np.mean(np.conj(x0) * x1, axis=red)
    r0 = np.mean((a * np.conj(a)).real, axis=red)
    return r0, rk


def coherence(r0, rk):
    """Normalised lag correlation ``|R(k)| / R(0)`` in [0, 1] (0 where ``R(0) = 0``)."""
    r0 = np.asarray(r0, dtype=np.float64)
    mag = np.abs(rk)
    with np.errstate(divide="ignore", invalid="ignore"):
        rho = np.where(r0 > 0, mag / np.where(r0 > 0, r0, 1.0), 0.0)
    return np.clip(rho, 0.0, 1.0)


def doppler_frequency(iq, *, prf, lag=1, axis=-1, average=None):
    """Kasai mean Doppler frequency (Hz), power and frequency-variance proxy (Hz**2).

    ``f_D = PRF arg R(k) / (2 pi k)``, positive when the echo path shortens; the variance
    proxy is ``2 (f_Ny / pi)**2 (1 - |R(k)| / R(0))`` with ``f_Ny = PRF / (2 k)``.

    Examples
    --------
    >>> import numpy as np
    >>> fd, p, var = doppler_frequency(np.exp(2j * np.pi * 100.0 * np.arange(32) / 4e3), prf=4e3)
    >>> round(float(fd), 6)
    100.0
    """
    prf = positive("prf", prf, "Hz")
    k = _lag(lag)
    r0, rk = lag_correlation(iq, k, axis=axis, average=average)
    fd = prf * np.angle(rk) / (2.0 * math.pi * k)
    f_ny = prf / (2.0 * k)
    var = 2.0 * (f_ny / math.pi) ** 2 * (1.0 - coherence(r0, rk))
    return fd, r0, var


def autocorrelation(iq, *, prf, f0, c, lag=1, axis=-1, average=None) -> DopplerEstimate:
    """Kasai lag-``lag`` autocorrelation estimate of the along-beam velocity.

    Parameters
    ----------
    iq : array_like, complex
        IQ ensemble (one or many gates), slow time on ``axis``.
    prf : float
        Pulse repetition frequency in Hz.
    f0 : float
        Demodulation (centre) frequency in Hz.
    c : float
        Speed of sound in m/s.
    lag : int
        Pulse lag ``k``; the Nyquist velocity is ``c PRF / (4 f0 k)``.
    axis : int
        Slow-time axis.
    average : int or tuple of int, optional
        Further axes averaged into R (gate samples, neighbouring gates).

    Returns
    -------
    DopplerEstimate
        ``(velocity, power, variance)``: along-beam velocity in m/s (positive away from
        the probe, aliased into ``[-v_Ny, v_Ny)``), power ``R(0)`` and the variance
        proxy ``2 (v_Ny / pi)**2 (1 - |R(k)| / R(0))`` in (m/s)**2.

    Examples
    --------
    >>> import numpy as np
    >>> iq = np.exp(-2j * np.pi * 2 * 4e6 * 0.1 / 1480.0 * np.arange(64) / 4e3)
    >>> round(float(autocorrelation(iq, prf=4e3, f0=4e6, c=1480.0).velocity), 6)
    0.1
    """
    f0 = positive("f0", f0, "Hz")
    c = positive("c", c, "m/s")
    fd, r0, var_f = doppler_frequency(iq, prf=prf, lag=lag, axis=axis, average=average)
    scale = c / (2.0 * f0)
    return DopplerEstimate(-scale * fd, r0, scale**2 * var_f)


def loupas(iq, *, prf, fs, f_demod, c, lag=1, axis=-1, fast_axis=-2, average=None) -> LoupasEstimate:
    """Loupas et al. (1995) 2D autocorrelation velocity estimate.

    The fast-time lag-1 correlation ``R(1, 0)`` gives the mean RF frequency of the echoes
    ``f_mean = f_demod + fs arg R(1, 0) / (2 pi)``, which replaces ``f0`` in the Kasai
    formula: ``v = -c PRF arg R(0, k) / (4 pi k f_mean)``. Both correlations are averaged
    over the fast-time samples (``fast_axis``), the pulses and ``average``.

    Parameters
    ----------
    iq : array_like, complex
        IQ with fast time (samples inside the gate, spacing ``1 / fs``) on ``fast_axis``
        and slow time on ``axis``.
    prf, fs : float
        Pulse repetition frequency and fast-time sampling rate of ``iq``, Hz.
    f_demod : float
        Demodulation frequency, Hz.
    c : float
        Speed of sound, m/s.
    lag : int
        Slow-time lag.

    Returns
    -------
    LoupasEstimate
        ``(velocity, power, variance, f_mean)``; velocity in m/s (+ away from the probe),
        variance proxy in (m/s)**2 using ``f_mean``, mean RF frequency in Hz.

    Examples
    --------
    >>> import numpy as np
    >>> f0, f_rf, prf, fs, c, v = 4e6, 3.6e6, 4e3, 20e6, 1480.0, 0.1
    >>> m, n = np.meshgrid(np.arange(8), np.arange(32), indexing="ij")
    >>> iq = np.exp(2j * np.pi * ((f_rf - f0) * m / fs - 2 * f_rf * v / c * n / prf))
    >>> est = loupas(iq, prf=prf, fs=fs, f_demod=f0, c=c)
    >>> round(float(est.velocity), 6), round(float(est.f_mean) / 1e6, 6)
    (0.1, 3.6)
    """
    prf = positive("prf", prf, "Hz")
    fs = positive("fs", fs, "Hz")
    f_demod = positive("f_demod", f_demod, "Hz")
    c = positive("c", c, "m/s")
    k = _lag(lag)
    a = _iq("iq", iq)
    ax, avg = _axes(a.ndim, axis, average)
    fax, _ = _axes(a.ndim, fast_axis, None)
    if fax == ax or fax in avg:
        raise ShapeError(f"fast_axis {fast_axis!r} must differ from the slow-time axis and the average axes")
    nf = a.shape[fax]
    if nf < 2:
        raise ShapeError(f"Loupas needs >= 2 fast-time samples on axis {fax}, got {nf}")
    red = tuple(sorted((ax, fax) + avg))
    r0, r01 = lag_correlation(a, k, axis=ax, average=(fax,) + avg)
    f0_ = np.take(a, np.arange(0, nf - 1), axis=fax)
    f1_ = np.take(a, np.arange(1, nf), axis=fax)
    r10 = np.mean(np.conj(f0_) * f1_, axis=red)
    f_mean = f_demod + fs * np.angle(r10) / (2.0 * math.pi)
    f_mean = np.where(f_mean > 0, f_mean, f_demod)
    v = -c * prf * np.angle(r01) / (4.0 * math.pi * k * f_mean)
    v_ny = c * prf / (4.0 * f_mean * k)
    var = 2.0 * (v_ny / math.pi) ** 2 * (1.0 - coherence(r0, r01))
    return LoupasEstimate(v, r0, var, f_mean)


def validity_mask(power, variance, *, v_nyquist, noise_power=None, min_snr_db=3.0,
                  min_coherence=0.5):
    """Gates whose estimate is flow, not noise: coherent enough and (optionally) above noise.

    White noise has ``|R(k)| / R(0) ~ 1 / sqrt(number of averaged samples)``, a coherent
    echo ensemble close to 1. The coherence is recovered from the variance proxy,
    ``rho = 1 - variance / (2 (v_Ny / pi)**2)``.

    Parameters
    ----------
    power : array_like
        ``R(0)`` per gate.
    variance : array_like
        Variance proxy in (m/s)**2 (as returned by :func:`autocorrelation`).
    v_nyquist : float or array_like
        The Nyquist velocity used for ``variance`` (m/s).
    noise_power : float, optional
        Noise power in the same units as ``power``; if given, gates also need
        ``(power - noise) / noise >= 10**(min_snr_db / 10)``.
    min_snr_db : float
        Minimum signal-to-noise ratio (dB), used with ``noise_power``.
    min_coherence : float
        Minimum ``|R(k)| / R(0)``, in (0, 1).

    Returns
    -------
    valid : ndarray of bool

    Examples
    --------
    >>> validity_mask([1.0, 1.0], [0.0, 0.02], v_nyquist=0.37).tolist()
    [True, False]
    """
    p = finite_array("power", power, dtype=np.float64)
    var = finite_array("variance", variance, dtype=np.float64)
    vny = np.asarray(v_nyquist, dtype=np.float64)
    if np.any(~np.isfinite(vny)) or np.any(vny <= 0):
        raise ParameterError(f"v_nyquist = {v_nyquist!r} m/s must be finite and > 0")
    in_range("min_coherence", min_coherence, 0.0, 1.0, lo_open=True, hi_open=True)
    rho = 1.0 - var / (2.0 * (vny / math.pi) ** 2)
    valid = (rho >= min_coherence) & (p > 0)
    if noise_power is not None:
        nz = positive("noise_power", noise_power)
        valid &= (p - nz) >= nz * 10.0 ** (float(min_snr_db) / 10.0)
    return valid


# -- dealiasing ------------------------------------------------------------------------

def _wrap(phi):
    return (np.asarray(phi) + math.pi) % (2.0 * math.pi) - math.pi


def _unfold(phi1, phi2, t1: float, t2: float):
    """Doppler frequency from the phases ``2 pi f t1`` and ``2 pi f t2`` (both wrapped)."""
    coarse = _wrap(phi2 - phi1) / (2.0 * math.pi * (t2 - t1))
    k = np.round(coarse * t1 - phi1 / (2.0 * math.pi))
    return (phi1 + 2.0 * math.pi * k) / (2.0 * math.pi * t1)


def _check_pair(t1, t2):
    t1 = positive("T1", t1, "s")
    t2 = positive("T2", t2, "s")
    r = max(t1, t2) / min(t1, t2)
    if r < 1.05:
        raise ParameterError(f"T1 = {t1:g} s and T2 = {t2:g} s differ by {100 * (r - 1):.2g} %; "
                             "staggered/dual-PRF dealiasing needs them >= 5 % apart (typ. 3:4 or 2:3)")
    return t1, t2


def extended_nyquist(t1, t2, f0, c):
    """Unambiguous velocity (m/s) of a dual/staggered pair of intervals, ``c / (4 f0 |T1 - T2|)``."""
    t1, t2 = _check_pair(t1, t2)
    return positive("c", c, "m/s") / (4.0 * positive("f0", f0, "Hz") * abs(t1 - t2))


def dealias_dual_prf(v1, v2, *, prf1, prf2, f0, c):
    """Combine two aliased velocity estimates measured at ``prf1`` and ``prf2``.

    Parameters
    ----------
    v1, v2 : array_like
        Kasai lag-1 velocities (m/s, + away) of the same gates at the two PRFs.
    prf1, prf2 : float
        The two PRFs, Hz (>= 5 % apart). The unambiguous range becomes
        ``+-c / (4 f0 |1/prf1 - 1/prf2|)``; the result has the precision of ``v1``.
    f0, c : float
        Centre frequency (Hz) and speed of sound (m/s).

    Returns
    -------
    v : ndarray
        Dealiased velocity, m/s.

    Examples
    --------
    >>> import numpy as np
    >>> f0, c, p1, p2 = 4e6, 1480.0, 4e3, 3e3
    >>> wrap = lambda v, p: (v + c * p / (4 * f0)) % (c * p / (2 * f0)) - c * p / (4 * f0)
    >>> v = 0.6                      # 1.6 x the Nyquist velocity at 4 kHz
    >>> round(float(dealias_dual_prf(wrap(v, p1), wrap(v, p2), prf1=p1, prf2=p2, f0=f0, c=c)), 6)
    0.6
    """
    f0 = positive("f0", f0, "Hz")
    c = positive("c", c, "m/s")
    t1, t2 = _check_pair(1.0 / positive("prf1", prf1, "Hz"), 1.0 / positive("prf2", prf2, "Hz"))
    a1 = finite_array("v1", v1, dtype=np.float64)
    a2 = finite_array("v2", v2, dtype=np.float64)
    # phase per interval: 2 pi f_D T with f_D = -2 f0 v / c
    phi1 = -4.0 * math.pi * f0 * a1 * t1 / c
    phi2 = -4.0 * math.pi * f0 * a2 * t2 / c
    fd = _unfold(phi1, phi2, t1, t2)
    return -c * fd / (2.0 * f0)


def staggered_autocorrelation(iq, *, t1, t2, f0, c, axis=-1, average=None) -> DopplerEstimate:
    """Kasai estimate of a staggered-PRT ensemble, dealiased by the two intervals.

    The pulses are fired with alternating intervals ``t1, t2, t1, t2, ...`` (pulse 1 is
    ``t1`` after pulse 0). Pairs with interval ``t1`` and pairs with ``t2`` give two
    lag correlations; their phase difference resolves the aliasing of the ``t1`` phase
    (see :func:`dealias_dual_prf`).

    Returns
    -------
    DopplerEstimate
        Velocity (m/s, + away, unambiguous within ``+-c / (4 f0 |t1 - t2|)``), power and
        the variance proxy of the ``t1`` pairs ((m/s)**2).

    Examples
    --------
    >>> import numpy as np
    >>> f0, c, t1, t2 = 4e6, 1480.0, 250e-6, 1e-3 / 3
    >>> times = np.concatenate([[0.0], np.cumsum(np.tile([t1, t2], 32))])[:64]
    >>> v = 0.6                    # 1.6 x the Nyquist velocity of t1
    >>> iq = np.exp(-2j * np.pi * 2 * f0 * v / c * times)
    >>> round(float(staggered_autocorrelation(iq, t1=t1, t2=t2, f0=f0, c=c).velocity), 6)
    0.6
    """
    f0 = positive("f0", f0, "Hz")
    c = positive("c", c, "m/s")
    t1, t2 = _check_pair(t1, t2)
    a = _iq("iq", iq)
    ax, avg = _axes(a.ndim, axis, average)
    n = a.shape[ax]
    if n < 4:
        raise ShapeError(f"a staggered ensemble needs >= 4 pulses on axis {ax}, got {n}")
    red = (ax,) + avg
    i_a = np.arange(0, n - 1, 2)          # pulse i -> i+1 after t1
    i_b = np.arange(1, n - 1, 2)          # pulse i -> i+1 after t2
    ra = np.mean(np.conj(np.take(a, i_a, axis=ax)) * np.take(a, i_a + 1, axis=ax), axis=red)
    rb = np.mean(np.conj(np.take(a, i_b, axis=ax)) * np.take(a, i_b + 1, axis=ax), axis=red)
    r0 = np.mean((a * np.conj(a)).real, axis=red)
    fd = _unfold(np.angle(ra), np.angle(rb), t1, t2)
    scale = c / (2.0 * f0)
    f_ny = 1.0 / (2.0 * t1)
    var = scale**2 * 2.0 * (f_ny / math.pi) ** 2 * (1.0 - coherence(r0, ra))
    return DopplerEstimate(-scale * fd, r0, var)


def extended_autocorrelation(iq, *, prf, f0, c, fs, lag=1, max_fold=2, axis=-1, fast_axis=-2,
                             margin=None) -> DopplerEstimate:
    """Extended autocorrelation method (EAM): lag phase plus a coarse cross-correlation search.

    The lag-``k`` phase ``phi`` fixes the velocity modulo ``2 v_Ny``. A rigid shift of the
    echoes by ``delta`` between pulses ``n`` and ``n + k`` turns the baseband signal into
    ``iq[n+k](t + delta) exp(2j pi f0 delta) = iq[n](t)``; for each fold
    ``j = -max_fold..max_fold`` the candidate shift is ``delta_j = -(phi + 2 pi j) / (2 pi f0)``
    and the fold maximising ``Re(exp(-1j phi) sum conj(iq[n](t)) iq[n+k](t + delta_j))``
    (fast time interpolated linearly) is chosen.

    Parameters
    ----------
    iq : array_like, complex
        IQ with fast time (spacing ``1 / fs``) on ``fast_axis`` and pulses on ``axis``;
        the fast-time window should extend ``margin`` samples beyond the gate on both
        sides so that shifted samples stay inside it.
    prf, f0, c, fs : float
        PRF (Hz), demodulation frequency (Hz), speed of sound (m/s), fast-time rate (Hz).
    lag : int
        Slow-time lag.
    max_fold : int
        Largest fold searched; velocities up to ``(2 max_fold + 1) v_Ny`` are reachable.
    margin : int, optional
        Fast-time samples excluded at each end of the window from the correlation sum;
        default ``ceil((max_fold + 1) fs / f0)``.

    Returns
    -------
    DopplerEstimate
        Dealiased velocity (m/s, + away), power and the variance proxy.

    Examples
    --------
    >>> import numpy as np
    >>> f0, fs, prf, c, v = 4e6, 16e6, 4e3, 1480.0, 0.6   # v = 1.6 v_Ny
    >>> t = np.arange(64) / fs
    >>> n = np.arange(8)
    >>> tau = 1.2e-6 + 2 * v * n / prf / c                   # echo delay per pulse
    >>> env = np.exp(-((t[:, None] - tau[None, :]) / 0.15e-6) ** 2 / 2)
    >>> iq = env * np.exp(-2j * np.pi * f0 * tau[None, :])
    >>> est = extended_autocorrelation(iq, prf=prf, f0=f0, c=c, fs=fs)
    >>> round(float(est.velocity), 4)
    0.6
    """
    prf = positive("prf", prf, "Hz")
    f0 = positive("f0", f0, "Hz")
    c = positive("c", c, "m/s")
    fs = positive("fs", fs, "Hz")
    k = _lag(lag)
    if isinstance(max_fold, bool) or int(max_fold) != max_fold or not 0 <= int(max_fold) <= 16:
        raise ParameterError(f"max_fold = {max_fold!r} must be an integer in [0, 16]")
    max_fold = int(max_fold)
    a = _iq("iq", iq).astype(np.complex128)
    ax, _ = _axes(a.ndim, axis, None)
    fax, _ = _axes(a.ndim, fast_axis, None)
    if fax == ax:
        raise ShapeError("fast_axis must differ from the slow-time axis")
    a = np.moveaxis(a, (fax, ax), (-2, -1))          # (..., n_fast, n_pulses)
    nf, n = a.shape[-2], a.shape[-1]
    if n <= k:
        raise ShapeError(f"the ensemble has {n} pulse(s); lag {k} needs at least {k + 1}")
    m = int(math.ceil((max_fold + 1) * fs / f0)) if margin is None else int(margin)
    if m < 0 or nf - 2 * m < 1:
        raise ShapeError(f"the fast-time window has {nf} samples; margins of {m} each side "
                         f"leave none (need > {2 * m} samples, i.e. fs / f0 = {fs / f0:g} per fold)")
    r0, rk = lag_correlation(a, k, axis=-1, average=-2)
    phi = np.angle(rk)                                # (...)
    x0 = a[..., m:nf - m, :n - k]                     # (..., nc, n-k)
    x1 = a[..., :, k:]                                # (..., nf, n-k)
    tc = np.arange(m, nf - m, dtype=np.float64)
    best = np.full(phi.shape, -np.inf)
    fold = np.zeros(phi.shape)
    for j in range(-max_fold, max_fold + 1):
        delta = -(phi + 2.0 * math.pi * j) / (2.0 * math.pi * f0)     # s, (...)
        pos = tc[(None,) * phi.ndim] + (delta * fs)[..., None]        # (..., nc) sample index
        pos = np.clip(pos, 0.0, nf - 1.000001)
        i0 = np.floor(pos).astype(np.intp)
        w = (pos - i0)[..., None]
        g0 = np.take_along_axis(x1, i0[..., None], axis=-2)
        g1 = np.take_along_axis(x1, (i0 + 1)[..., None], axis=-2)
        shifted = (1.0 - w) * g0 + w * g1
        score = np.real(np.exp(-1j * phi) * np.sum(np.conj(x0) * shifted, axis=(-2, -1)))
        better = score > best
        best = np.where(better, score, best)
        fold = np.where(better, j, fold)
    fd = prf * (phi + 2.0 * math.pi * fold) / (2.0 * math.pi * k)
    scale = c / (2.0 * f0)
    f_ny = prf / (2.0 * k)
    var = scale**2 * 2.0 * (f_ny / math.pi) ** 2 * (1.0 - coherence(r0, rk))
    return DopplerEstimate(-scale * fd, r0, var)
