"""Acoustic properties of the medium: speed of sound and attenuation of fresh water.

Speed of sound
    Marczak (1997), "Water as a standard in the measurements of speed of sound in
    liquids", J. Acoust. Soc. Am. 102(5), 2776-2779: a fifth-order polynomial in
    temperature fitted to the Del Grosso & Mader and Kroebel & Mahrt data, valid
    0-95 degC at atmospheric pressure (about 0.02 m/s from the data).

Attenuation
    Classical absorption of fresh water grows as f**2. The coefficient alpha/f**2
    depends strongly on temperature; we interpolate the values of Pinkerton (1949),
    Nature 160, 128 (as tabulated in Kaye & Laby), 25.3e-15 Np s**2/m at 20 degC,
    i.e. 0.22 dB/(m MHz**2). Suspended particles in turbid water add scattering
    loss; pass ``excess`` (Np/m/Hz**power) to model it.

The vessel water measured in the thesis was 17.8-21.1 degC, hence c = 1475-1486 m/s.

Examples
--------
>>> from ultrasound.medium import sound_speed_water, attenuation_water
>>> round(sound_speed_water(20.0), 1)
1482.4
>>> round(attenuation_water(4e6, 20.0), 3)   # Np/m at 4 MHz
0.405
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .validate import in_range, positive

__all__ = ["sound_speed_water", "attenuation_water", "Medium", "NP_TO_DB"]

#: Multiply an attenuation in Np by this to get dB.
NP_TO_DB = 20.0 / np.log(10.0)

_MARCZAK = (1.402385e3, 5.038813, -5.799136e-2, 3.287156e-4, -1.398845e-6, 2.787860e-9)

# Pinkerton (1949): temperature in degC -> alpha / f**2 in 1e-15 Np s**2 / m.
_PINKERTON_T = np.array([0.0, 5.0, 10.0, 15.0, 20.0, 30.0, 40.0, 50.0, 60.0, 70.0, 80.0])
_PINKERTON_A = np.array([56.9, 44.1, 36.1, 29.6, 25.3, 19.1, 14.61, 11.99, 10.15, 8.71, 7.89])


def sound_speed_water(temperature):
    """Speed of sound in pure water at atmospheric pressure (Marczak 1997).

    Parameters
    ----------
    temperature : float or array_like
        Water temperature in degC, 0 to 95.

    Returns
    -------
    c : float or ndarray
        Speed of sound in m/s.

    Raises
    ------
    ParameterError
        If a temperature lies outside 0-95 degC, the formula's validity range.

    Examples
    --------
    >>> round(sound_speed_water(17.8), 1), round(sound_speed_water(21.1), 1)
    (1475.4, 1485.7)
    """
    t = np.asarray(temperature, dtype=np.float64)
    for v in np.atleast_1d(t).ravel():
        in_range("temperature", v, 0.0, 95.0, "degC")
    c = np.zeros_like(t)
    for k, a in enumerate(_MARCZAK):
        c = c + a * t**k
    return float(c) if c.ndim == 0 else c


def attenuation_water(frequency, temperature=20.0, *, excess=0.0, power=2.0):
    """Amplitude attenuation coefficient of fresh water.

    Parameters
    ----------
    frequency : float or array_like
        Frequency in Hz (> 0).
    temperature : float
        Water temperature in degC, 0 to 80 (Pinkerton's table).
    excess : float, optional
        Extra loss coefficient in Np/m/Hz**power, e.g. scattering by turbidity.
    power : float, optional
        Frequency exponent of the excess term (1 to 2 for suspensions).

    Returns
    -------
    alpha : float or ndarray
        Amplitude attenuation in Np/m; an echo over path length L is scaled by
        ``exp(-alpha * L)``.
    """
    f = np.asarray(frequency, dtype=np.float64)
    if np.any(~np.isfinite(f)) or np.any(f <= 0):
        raise_bad = f[~np.isfinite(f) | (f <= 0)].ravel()[0]
        positive("frequency", raise_bad, "Hz")
    in_range("temperature", temperature, 0.0, 80.0, "degC")
    in_range("excess", excess, 0.0, np.inf, "Np/m/Hz**power")
    in_range("power", power, 0.0, 4.0)
    a2 = np.interp(float(temperature), _PINKERTON_T, _PINKERTON_A) * 1e-15
    alpha = a2 * f**2 + excess * f**power
    return float(alpha) if alpha.ndim == 0 else alpha


@dataclass(frozen=True)
class Medium:
    """A homogeneous propagation medium.

    Parameters
    ----------
    c : float
        Speed of sound in m/s.
    alpha_coeff : float
        Attenuation coefficient in Np/m/Hz**alpha_power.
    alpha_power : float
        Frequency exponent of the attenuation (2 for pure water).

    Examples
    --------
    >>> m = Medium.water(20.0)
    >>> round(m.c, 1)
    1482.4
    """

    c: float = 1480.0
    alpha_coeff: float = 25.3e-15
    alpha_power: float = 2.0

    def __post_init__(self):
        in_range("c", self.c, 100.0, 10000.0, "m/s")
        in_range("alpha_coeff", self.alpha_coeff, 0.0, np.inf, "Np/m/Hz**power")
        in_range("alpha_power", self.alpha_power, 0.0, 4.0)

    @classmethod
    def water(cls, temperature: float = 20.0, *, excess: float = 0.0) -> "Medium":
        """Fresh water at ``temperature`` degC (excess loss in Np/m/Hz**2)."""
        return cls(c=sound_speed_water(temperature),
                   alpha_coeff=attenuation_water(1.0, temperature) + excess,
                   alpha_power=2.0)

    def attenuation(self, frequency):
        """Amplitude attenuation in Np/m at ``frequency`` (Hz)."""
        return self.alpha_coeff * np.asarray(frequency, dtype=np.float64) ** self.alpha_power

    def wavelength(self, frequency: float) -> float:
        """Wavelength in m at ``frequency`` (Hz)."""
        return self.c / positive("frequency", frequency, "Hz")
