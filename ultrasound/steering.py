"""Phased-array delay laws: steering, focusing, both, and grating-lobe checks.

Angles are in rad, measured in the array's plane from the element normal toward the
array's ``axis`` (so a positive angle steers toward the elements at positive lateral
position). Delays are in s, non-negative, and say when each element fires after the
first one.

Steering a linear array by ``theta`` delays neighbouring elements by
``dt = d sin(theta) / c`` (thesis Eq. A.1, ``theta = arcsin(c dt / d)``).

Grating lobes of a steered array of pitch ``d`` at wavelength ``lambda`` appear at
``sin(theta_m) = sin(theta) - m lambda / d`` for every integer ``m != 0`` with
``|sin(theta_m)| <= 1`` (the visible region). A pitch below ``lambda / (1 + |sin theta|)``
keeps them out; the seed sensor's 2.5 mm pitch does not, so its laws need
``allow_grating_lobes=True`` (total focusing and a short pulse suppress them in images).

Examples
--------
>>> import numpy as np
>>> from ultrasound.array import LinearArray
>>> from ultrasound.steering import delay_law, steering_angle
>>> a = LinearArray(16, 0.15e-3, 5e6)
>>> tau = delay_law(a, c=1480.0, theta=np.deg2rad(20))
>>> round(float(np.rad2deg(steering_angle(tau[1] - tau[0], a.pitch, 1480.0))), 6)
20.0
"""

from __future__ import annotations

import math

import numpy as np

from .validate import in_range, points, positive
from .errors import GratingLobeError, ParameterError

__all__ = ["steering_angle", "element_delay", "beam_direction", "steering_delays",
           "focusing_delays", "delay_law", "grating_lobe_angles", "check_grating_lobes",
           "max_steering_angle"]


def _theta(theta) -> float:
    return in_range("theta", theta, -math.pi / 2, math.pi / 2, "rad", lo_open=True, hi_open=True)


def steering_angle(dt, pitch, c):
    """Steering angle from the inter-element delay, ``theta = arcsin(c dt / d)`` (Eq. A.1).

    Parameters
    ----------
    dt : float or array_like
        Delay between neighbouring elements in s.
    pitch : float
        Inter-element spacing ``d`` in m.
    c : float
        Speed of sound in m/s.

    Returns
    -------
    theta : float or ndarray
        Steering angle in rad.

    Raises
    ------
    ParameterError
        If ``|c dt / d| > 1`` (no real angle).
    """
    d = positive("pitch", pitch, "m")
    c = positive("c", c, "m/s")
    s = c * np.asarray(dt, dtype=np.float64) / d
    if np.any(np.abs(s) > 1.0):
        worst = float(np.max(np.abs(np.asarray(dt, dtype=np.float64))))
        raise ParameterError(f"dt = {worst:g} s gives |c dt / d| = {float(np.max(np.abs(s))):g} > 1; "
                             f"|dt| must be <= d / c = {d / c:g} s")
    out = np.arcsin(s)
    return float(out) if out.ndim == 0 else out


def element_delay(theta, pitch, c) -> float:
    """Inter-element delay ``dt = d sin(theta) / c`` in s for steering angle ``theta`` (rad)."""
    return positive("pitch", pitch, "m") * math.sin(_theta(theta)) / positive("c", c, "m/s")


def beam_direction(array, theta=0.0) -> np.ndarray:
    """Unit vector (3,) of the beam steered by ``theta`` (rad) in the array's plane."""
    t = _theta(theta)
    return math.cos(t) * np.asarray(array.normal) + math.sin(t) * np.asarray(array.axis)


def _lateral(array) -> np.ndarray:
    return (array.positions - np.asarray(array.origin)) @ np.asarray(array.axis)


def steering_delays(array, theta, *, c) -> np.ndarray:
    """Plane-wave steering delays (s) for ``array`` at angle ``theta`` (rad).

    Element ``i`` at lateral position ``x_i`` fires at ``x_i sin(theta) / c``, shifted so
    that the first element fires at 0.

    Examples
    --------
    >>> from ultrasound.array import LinearArray
    >>> steering_delays(LinearArray(3, 1e-3, 1e6), 0.0, c=1500.0)
    array([0., 0., 0.])
    """
    c = positive("c", c, "m/s")
    tau = _lateral(array) * math.sin(_theta(theta)) / c
    return (tau - tau.min()) + 0.0  # + 0.0 turns -0.0 into 0.0


def focusing_delays(array, focus, *, c) -> np.ndarray:
    """Delays (s) that make every element's wave arrive at ``focus`` (3,) m together.

    The element farthest from the focus fires first (delay 0).
    """
    c = positive("c", c, "m/s")
    f = points("focus", focus).reshape(3)
    r = np.linalg.norm(array.positions - f[None, :], axis=1)
    depth = float((f - np.asarray(array.origin)) @ np.asarray(array.normal))
    if depth <= 0.0:
        from .errors import GeometryError
        raise GeometryError(f"focus {tuple(f)} m is {depth:g} m from the array face along its normal; "
                            "it must be in front of the array (> 0)")
    return (r.max() - r) / c


def grating_lobe_angles(pitch, frequency, theta=0.0, *, c) -> np.ndarray:
    """Angles (rad) of the grating lobes inside the visible region.

    Parameters
    ----------
    pitch : float
        Element pitch in m.
    frequency : float
        Frequency in Hz.
    theta : float
        Steering angle in rad.
    c : float
        Speed of sound in m/s.

    Returns
    -------
    angles : ndarray
        Sorted grating-lobe directions in rad, empty if none is visible.

    Examples
    --------
    >>> grating_lobe_angles(0.3e-3, 5e6, 0.0, c=1480.0).size   # pitch 1.01 lambda
    2
    >>> grating_lobe_angles(0.1e-3, 5e6, 0.5, c=1480.0).size   # pitch 0.34 lambda
    0
    """
    d = positive("pitch", pitch, "m")
    lam = positive("c", c, "m/s") / positive("frequency", frequency, "Hz")
    s0 = math.sin(_theta(theta))
    m_max = int(math.ceil(2.0 * d / lam)) + 1
    out = []
    for m in range(-m_max, m_max + 1):
        if m == 0:
            continue
        s = s0 - m * lam / d
        if abs(s) <= 1.0:
            out.append(math.asin(s))
    return np.array(sorted(out))


def max_steering_angle(pitch, frequency, *, c) -> float:
    """Largest |theta| (rad) with no grating lobe in the visible region; 0 if pitch >= lambda."""
    lam = positive("c", c, "m/s") / positive("frequency", frequency, "Hz")
    d = positive("pitch", pitch, "m")
    x = lam / d - 1.0
    return 0.0 if x <= 0.0 else (math.pi / 2 if x >= 1.0 else math.asin(x))


def check_grating_lobes(array, theta=0.0, *, c, frequency=None) -> None:
    """Raise :class:`GratingLobeError` if steering ``array`` by ``theta`` puts a grating lobe in view.

    ``frequency`` defaults to the array's centre frequency (Hz).
    """
    if array.n_elements < 2:
        return
    f = array.f0 if frequency is None else frequency
    lobes = grating_lobe_angles(array.pitch, f, theta, c=c)
    if lobes.size:
        lam = c / f
        limit = max_steering_angle(array.pitch, f, c=c)
        hint = (f"grating-free steering needs |theta| < {math.degrees(limit):.2f} deg" if limit > 0
                else f"pitch {array.pitch * 1e3:g} mm >= lambda = {lam * 1e3:.3g} mm, so no steering angle is free")
        raise GratingLobeError(
            f"steering {array.name!r} to theta = {math.degrees(theta):.2f} deg at {f / 1e6:g} MHz puts grating "
            f"lobe(s) at {', '.join(f'{math.degrees(a):.1f}' for a in lobes)} deg inside the visible region "
            f"(pitch {array.pitch * 1e3:g} mm = {array.pitch / lam:.2f} lambda); {hint}; "
            "pass allow_grating_lobes=True to accept them")


def delay_law(array, *, c, theta=0.0, focus_range=None, allow_grating_lobes=False) -> np.ndarray:
    """Transmit/receive delay law (s) steering to ``theta`` and optionally focusing.

    Parameters
    ----------
    array : LinearArray
        The array.
    c : float
        Speed of sound in m/s.
    theta : float
        Steering angle in rad (from the normal toward ``array.axis``).
    focus_range : float, optional
        Focal distance in m along the steered beam from the array centre; plane-wave
        steering if omitted.
    allow_grating_lobes : bool
        Accept a law whose grating lobes are in the visible region.

    Returns
    -------
    delays : (n_elements,) ndarray
        Firing delays in s, the earliest at 0.

    Raises
    ------
    GratingLobeError
        If a grating lobe is visible and ``allow_grating_lobes`` is False.

    Examples
    --------
    >>> import numpy as np
    >>> from ultrasound.array import LinearArray
    >>> a = LinearArray(8, 0.1e-3, 4e6)
    >>> delay_law(a, c=1480.0, theta=0.2, focus_range=0.03).shape
    (8,)
    """
    t = _theta(theta)
    if not allow_grating_lobes:
        check_grating_lobes(array, t, c=c)
    if focus_range is None:
        return steering_delays(array, t, c=c)
    fr = positive("focus_range", focus_range, "m")
    focus = np.asarray(array.origin) + fr * beam_direction(array, t)
    return focusing_delays(array, focus, c=c)
