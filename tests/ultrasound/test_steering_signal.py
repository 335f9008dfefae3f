"""Delay laws against geometric truth; signal conditioning against analytic signals."""

import math

import numpy as np
import pytest

from ultrasound import DataError, GeometryError, GratingLobeError, ParameterError
from ultrasound.array import LinearArray, load_probe
from ultrasound.signal import (analytic, bandpass, envelope, iq_demodulate, log_compress, lowpass, tgc,
                               tgc_profile)
from ultrasound.steering import (beam_direction, check_grating_lobes, delay_law, element_delay,
                                 focusing_delays, grating_lobe_angles, max_steering_angle,
                                 steering_angle, steering_delays)

C = 1480.0


def test_equation_a1_round_trip():
    for deg in (-40.0, -5.0, 0.0, 12.5, 60.0):
        dt = element_delay(math.radians(deg), 0.5e-3, C)
        assert math.degrees(steering_angle(dt, 0.5e-3, C)) == pytest.approx(deg, abs=1e-9)
    with pytest.raises(ParameterError, match="dt"):
        steering_angle(1e-6, 0.5e-3, C)


def test_steered_wavefront_arrives_together_in_far_field():
    a = LinearArray(16, 0.15e-3, 5e6)
    theta = math.radians(25.0)
    tau = steering_delays(a, theta, c=C)
    assert tau.min() == 0.0
    far = 10.0 * beam_direction(a, theta)           # 10 m away along the beam
    arrival = tau + np.linalg.norm(far - a.positions, axis=1) / C
    assert np.ptp(arrival) < 1e-9                     # far-field plane wave: equal to < 1 ns
    assert np.allclose(np.diff(tau), 0.15e-3 * math.sin(theta) / C)


def test_focusing_delays_equalise_arrival_at_focus():
    a = LinearArray(32, 0.2e-3, 5e6)
    law = delay_law(a, c=C, theta=math.radians(-15.0), focus_range=0.03)
    focus = 0.03 * beam_direction(a, math.radians(-15.0))
    arrival = law + np.linalg.norm(focus - a.positions, axis=1) / C
    assert np.ptp(arrival) < 1e-12
    with pytest.raises(GeometryError, match="in front"):
        focusing_delays(a, [-0.01, 0.0, 0.0], c=C)


def test_grating_lobes_analytic_positions():
    lam = C / 5e6
    # pitch = lambda: lobes at +-90 deg unsteered; steered by 10 deg, one at asin(sin10 - 1)
    assert np.allclose(np.degrees(grating_lobe_angles(lam, 5e6, 0.0, c=C)), [-90.0, 90.0])
    lobes = grating_lobe_angles(lam, 5e6, math.radians(10.0), c=C)
    assert np.allclose(lobes, [math.asin(math.sin(math.radians(10.0)) - 1.0)])
    # the limit |theta| < asin(lambda/d - 1)
    d = 0.6 * lam
    limit = max_steering_angle(d, 5e6, c=C)
    assert limit == pytest.approx(math.asin(1 / 0.6 - 1))
    assert grating_lobe_angles(d, 5e6, 0.99 * limit, c=C).size == 0
    assert grating_lobe_angles(d, 5e6, 1.01 * limit, c=C).size == 1


def test_grating_lobe_request_is_refused_unless_allowed():
    sensor = load_probe("rhinous-dual-4mhz").upper        # 2.5 mm pitch = 6.8 lambda
    with pytest.raises(GratingLobeError, match="visible region"):
        delay_law(sensor, c=C, theta=math.radians(10.0))
    law = delay_law(sensor, c=C, theta=math.radians(10.0), allow_grating_lobes=True)
    assert law.shape == (7,)
    fine = LinearArray(32, 0.1e-3, 5e6)
    check_grating_lobes(fine, math.radians(60.0), c=C)      # 0.34 lambda: free everywhere


def _tone(fs, n, f, phase=0.0, t0=0.0):
    t = t0 + np.arange(n) / fs
    return np.cos(2 * np.pi * f * t + phase)


def test_bandpass_keeps_band_and_rejects_outside():
    fs = 50e6
    x = _tone(fs, 5000, 4e6) + _tone(fs, 5000, 18e6) + 0.5
    y = bandpass(x, fs, 2e6, 6e6)
    mid = slice(500, -500)
    assert np.std(y[mid]) * math.sqrt(2) == pytest.approx(1.0, rel=0.02)
    resid = y[mid] - _tone(fs, 5000, 4e6)[mid]
    assert np.std(resid) < 0.02
    with pytest.raises(ParameterError, match="f_high"):
        bandpass(x, fs, 2e6, 30e6)
    with pytest.raises(DataError, match="NaN"):
        bandpass(np.array([1.0, np.nan, 2.0]), fs, 1e6, 2e6)


def test_iq_demodulation_recovers_phase_and_envelope():
    fs, f0 = 40e6, 4e6
    n = 4000
    t0 = 7.3e-6
    # a tone 10 kHz above f0 with a known phase: IQ = exp(j (2 pi df t + phi))
    df, phi = 10e3, 0.7
    t = t0 + np.arange(n) / fs
    x = np.cos(2 * np.pi * (f0 + df) * t + phi)
    iq, fs_iq = iq_demodulate(x, fs, f0, decimation=5, t0=t0)
    assert fs_iq == 8e6 and iq.shape == (800,)
    tt = t[::5]
    expected = np.exp(1j * (2 * np.pi * df * tt + phi))
    mid = slice(100, -100)
    assert np.max(np.abs(iq[mid] - expected[mid])) < 2e-3
    with pytest.raises(ParameterError, match="decimation"):
        iq_demodulate(x, fs, f0, decimation=20)


def test_envelope_of_gaussian_pulse():
    fs = 50e6
    t = np.arange(2000) / fs
    env_true = np.exp(-((t - 20e-6) / 0.3e-6) ** 2)
    x = env_true * np.cos(2 * np.pi * 5e6 * t)
    assert np.max(np.abs(envelope(x) - env_true)) < 1e-3
    z = analytic(x.astype(np.float32))
    assert z.dtype == np.complex64
    assert np.allclose(envelope(z), np.abs(z))


def test_tgc_inverts_attenuation_and_spreading():
    fs, c, alpha = 20e6, 1480.0, 3.0
    n = 2000
    t = np.arange(1, n + 1) / fs
    r = c * t / 2
    x = np.exp(-2 * alpha * r) / r**2
    y = tgc(x, fs, c=c, alpha=alpha, spreading=2.0, t0=1 / fs, r_ref=1.0)
    assert np.allclose(y, 1.0)
    with pytest.raises(ParameterError, match="alpha"):
        tgc(x, fs, c=c, alpha=-1.0)
    g = tgc_profile(np.ones(100), 1e6, [0.0, 20.0], 50e-6)
    assert g[0] == pytest.approx(1.0) and g[50] == pytest.approx(10.0) and g[99] == pytest.approx(10.0)
    assert g[25] == pytest.approx(10 ** 0.5)


def test_lowpass_and_log_compress():
    fs = 10e6
    x = _tone(fs, 3000, 0.1e6) + _tone(fs, 3000, 3e6)
    y = lowpass(x, fs, 1e6)
    assert np.std(y[300:-300] - _tone(fs, 3000, 0.1e6)[300:-300]) < 0.01
    db = log_compress(np.array([[2.0, 0.2], [0.02, 0.0]]), 30.0)
    assert db.tolist() == [[0.0, -20.0], [-30.0, -30.0]]
    assert np.all(log_compress(np.zeros(4), 50.0) == -50.0)
