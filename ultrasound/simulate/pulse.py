"""The two-way pulse-echo waveform: a Gaussian-windowed tone burst, and its analytic attenuation.

Model
-----
The pulse-echo (transmit x receive) impulse response of an element is taken to have a
Gaussian amplitude spectrum centred at ``f0``::

    P(f) = exp(-(f - f0)**2 / (2 sigma_f**2)),   sigma_f = bw * f0 / (2 sqrt(2 ln 2))

so that ``bw`` is the fractional full width at half maximum (-6 dB) of the amplitude
spectrum. Its inverse Fourier transform is the Gaussian-windowed tone burst::

    p(t) = exp(-t**2 / (2 sigma_t**2)) * cos(2 pi f0 t),   sigma_t = 1 / (2 pi sigma_f)

normalised to a unit envelope peak at ``t = 0`` (the echo's arrival time). The negative-
frequency image of the spectrum is neglected, a relative error of
``exp(-f0**2 / (2 sigma_f**2))`` (4.5e-4 at bw = 0.6, 2e-11 at bw = 0.3).

Attenuation ``alpha(f) = a f**2`` (Np/m; fresh water, Pinkerton 1949) over the path
length ``L`` multiplies the spectrum by ``exp(-a L f**2)``. Completing the square, the
product is again Gaussian (e.g. Kak & Dines 1978, IEEE Trans. Biomed. Eng. 25(4), 321;
Narayana & Ophir 1983, Ultrason. Imaging 5, 17)::

    beta      = 1 + 2 a L sigma_f**2
    f0'       = f0 / beta                       (centre-frequency downshift)
    sigma_f'  = sigma_f / sqrt(beta)            (narrower spectrum, longer pulse)
    P_L(f)    = exp(-a L f0**2 / beta) * exp(-(f - f0')**2 / (2 sigma_f'**2))

and since a Gaussian spectrum of height ``H`` and width ``s`` has a time-domain envelope
peak proportional to ``H s``, the attenuated pulse is::

    p_L(t) = exp(-a L f0**2 / beta) / sqrt(beta) * exp(-t**2 / (2 sigma_t'**2)) cos(2 pi f0' t)

with ``sigma_t' = 1 / (2 pi sigma_f')``. For other power laws we apply the amplitude
factor ``exp(-alpha(f0) L)`` at the centre frequency and keep the pulse shape.

Examples
--------
>>> from ultrasound.simulate import tone_burst
>>> t, p = tone_burst(4e6, 0.6, 40e6)
>>> float(p.max())
1.0
"""

from __future__ import annotations

import math

import numpy as np

from ..validate import finite_array, in_range, positive
from ..errors import ParameterError

__all__ = ["tone_burst", "time_axis", "pulse_sigma_f", "pulse_sigma_t", "attenuated_pulse",
           "pulse_waveform", "check_sampling"]

_FWHM_TO_SIGMA = 1.0 / (2.0 * math.sqrt(2.0 * math.log(2.0)))


def check_sampling(f0: float, fs: float) -> tuple[float, float]:
    """Validate a centre frequency and sampling rate (Hz); ``fs <= 2 f0`` raises ParameterError."""
    f0 = positive("f0", f0, "Hz")
    fs = positive("fs", fs, "Hz")
    if fs <= 2.0 * f0:
        raise ParameterError(f"fs = {fs:g} Hz must be > 2 * f0 = {2.0 * f0:g} Hz (Nyquist) "
                             f"to sample a pulse centred at f0 = {f0:g} Hz")
    return f0, fs


def pulse_sigma_f(f0: float, bandwidth: float) -> float:
    """Spectral standard deviation (Hz) of a pulse with fractional -6 dB bandwidth ``bandwidth``.

    ``sigma_f = bandwidth * f0 / (2 sqrt(2 ln 2))``.

    Examples
    --------
    >>> round(pulse_sigma_f(4e6, 0.6) / 1e6, 4)
    1.0192
    """
    f0 = positive("f0", f0, "Hz")
    bw = in_range("bandwidth", bandwidth, 0.0, 2.0, lo_open=True)
    return bw * f0 * _FWHM_TO_SIGMA


def pulse_sigma_t(f0: float, bandwidth: float) -> float:
    """Standard deviation (s) of the pulse's Gaussian envelope, ``1 / (2 pi sigma_f)``."""
    return 1.0 / (2.0 * math.pi * pulse_sigma_f(f0, bandwidth))


def attenuated_pulse(f0: float, bandwidth: float, alpha_coeff: float, path_length,
                     alpha_power: float = 2.0):
    """Parameters of the pulse after attenuation ``alpha(f) = alpha_coeff * f**alpha_power``.

    Parameters
    ----------
    f0 : float
        Centre frequency of the unattenuated two-way pulse, Hz.
    bandwidth : float
        Fractional -6 dB bandwidth.
    alpha_coeff : float
        Attenuation coefficient, Np/m/Hz**alpha_power.
    path_length : float or array_like
        Total acoustic path length L (transmit + receive), m.
    alpha_power : float
        Frequency exponent. 2 gives the exact Gaussian result; other values apply
        ``exp(-alpha(f0) L)`` as an amplitude factor and keep the pulse shape.

    Returns
    -------
    amplitude, f_centre, sigma_t : float or ndarray
        Envelope peak factor (dimensionless), downshifted centre frequency (Hz) and
        envelope standard deviation (s).

    Examples
    --------
    >>> amp, fc, st = attenuated_pulse(8e6, 0.6, 25.3e-15, 0.2)
    >>> round(float(fc) / 1e6, 4), round(float(amp), 4)
    (7.6772, 0.7179)
    """
    sf = pulse_sigma_f(f0, bandwidth)
    a = in_range("alpha_coeff", alpha_coeff, 0.0, np.inf, "Np/m/Hz**power")
    pw = in_range("alpha_power", alpha_power, 0.0, 4.0)
    L = finite_array("path_length", path_length, dtype=np.float64)
    if np.any(L < 0):
        raise ParameterError(f"path_length must be >= 0 m, got min {float(L.min()):g} m")
    if pw == 2.0:
        beta = 1.0 + 2.0 * a * L * sf * sf
        amp = np.exp(-a * L * f0 * f0 / beta) / np.sqrt(beta)
        fc = f0 / beta
        st = np.sqrt(beta) / (2.0 * math.pi * sf)
    else:
        amp = np.exp(-a * f0**pw * L)
        fc = np.full_like(L, f0)
        st = np.full_like(L, 1.0 / (2.0 * math.pi * sf))
    if L.ndim == 0:
        return float(amp), float(fc), float(st)
    return amp, fc, st


def pulse_waveform(t, f0: float, bandwidth: float):
    """Evaluate the unit-peak two-way pulse ``exp(-t^2/(2 sigma_t^2)) cos(2 pi f0 t)`` at times ``t`` (s)."""
    t = finite_array("t", t, dtype=np.float64)
    st = pulse_sigma_t(f0, bandwidth)
    return np.exp(-0.5 * (t / st) ** 2) * np.cos(2.0 * math.pi * f0 * t)


def time_axis(n_samples: int, fs: float, t0: float = 0.0) -> np.ndarray:
    """Sample times ``t0 + n / fs`` (s) of an A-scan with ``n_samples`` samples.

    Parameters
    ----------
    n_samples : int
        Number of samples, >= 1.
    fs : float
        Sampling rate, Hz.
    t0 : float
        Time of sample 0, s (t = 0 is the firing of an element with zero delay).

    Returns
    -------
    t : (n_samples,) ndarray of float64, s

    Examples
    --------
    >>> time_axis(3, 40e6, 1e-6) * 1e6
    array([1.   , 1.025, 1.05 ])
    """
    n = _n_samples(n_samples)
    fs = positive("fs", fs, "Hz")
    t0 = float(t0)
    if not math.isfinite(t0):
        raise ParameterError(f"t0 = {t0!r} s must be finite")
    return t0 + np.arange(n, dtype=np.float64) / fs


def _n_samples(n_samples) -> int:
    if isinstance(n_samples, bool) or not isinstance(n_samples, (int, np.integer)) \
            or not 1 <= int(n_samples) <= 2**31 - 1:
        raise ParameterError(f"n_samples = {n_samples!r} must be an integer in [1, 2**31 - 1]")
    return int(n_samples)


def tone_burst(f0: float, bandwidth: float, fs: float, *, n_sigma: float = 4.0):
    """The sampled two-way pulse-echo waveform (Gaussian-windowed tone burst).

    Parameters
    ----------
    f0 : float
        Centre frequency, Hz.
    bandwidth : float
        Fractional -6 dB bandwidth of the amplitude spectrum (0 < bw <= 2).
    fs : float
        Sampling rate, Hz; must be > 2 f0.
    n_sigma : float
        Half-length of the window in envelope standard deviations (1 to 20).

    Returns
    -------
    t : (n,) ndarray
        Sample times, s, symmetric about 0 (``t = k / fs``, ``|t| <= n_sigma sigma_t``).
    p : (n,) ndarray
        ``exp(-t**2 / (2 sigma_t**2)) cos(2 pi f0 t)``, peak 1 at t = 0. Use it for plots
        and as a matched filter; the simulator evaluates the same formula analytically at
        every sample time instead of interpolating this array.

    Examples
    --------
    >>> t, p = tone_burst(8e6, 0.6, 80e6)
    >>> t.shape == p.shape, float(t[len(t) // 2])
    (True, 0.0)
    """
    f0, fs = check_sampling(f0, fs)
    ns = in_range("n_sigma", n_sigma, 1.0, 20.0)
    st = pulse_sigma_t(f0, bandwidth)
    k = int(math.floor(ns * st * fs))
    t = np.arange(-k, k + 1, dtype=np.float64) / fs
    return t, pulse_waveform(t, f0, bandwidth)
