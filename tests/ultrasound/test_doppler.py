"""Doppler estimators, wall filters and dealiasing on synthetic IQ with known Doppler phase."""

import math

import numpy as np
import pytest

from ultrasound import ConfigError, ParameterError, ShapeError
from ultrasound.clutter import (iir_highpass, regression_cutoff, regression_filter, regression_order,
                                regression_response, wall_filter)
from ultrasound.doppler import (autocorrelation, dealias_dual_prf, doppler_frequency, extended_autocorrelation,
                                loupas, nyquist_velocity, staggered_autocorrelation, validity_mask)

F0, C, PRF = 4e6, 1480.0, 4e3
VNY = C * PRF / (4 * F0)


def tone_ensemble(v, n_pulses, n_gates, snr_db, rng, times=None, spread=0.0):
    """IQ of a scatterer population moving at v (m/s, + away): random-phase speckle per gate, noise."""
    t = np.arange(n_pulses) / PRF if times is None else np.asarray(times)
    fd = -2 * F0 * np.asarray(v, dtype=float).reshape(-1, 1) / C
    phase0 = rng.uniform(0, 2 * np.pi, (n_gates, 1))
    x = np.exp(1j * (phase0 + 2 * np.pi * fd * t[None, :]))
    if spread:
        x = x * np.exp(1j * np.cumsum(rng.normal(0, spread, x.shape), axis=1))
    sigma = 10 ** (-snr_db / 20) / math.sqrt(2)
    noise = sigma * (rng.standard_normal(x.shape) + 1j * rng.standard_normal(x.shape))
    return x + noise


def test_nyquist_and_sign_convention():
    assert nyquist_velocity(PRF, F0, C) == pytest.approx(VNY)
    assert nyquist_velocity(PRF, F0, C, lag=2) == pytest.approx(VNY / 2)
    # a receding scatterer (delay grows) lowers the demodulated phase: negative f_D, positive v
    n = np.arange(32)
    tau = 2 * 0.05 * n / PRF / C
    iq = np.exp(-2j * np.pi * F0 * tau)
    fd, _, _ = doppler_frequency(iq, prf=PRF)
    assert fd == pytest.approx(-2 * F0 * 0.05 / C, rel=1e-9)
    assert autocorrelation(iq, prf=PRF, f0=F0, c=C).velocity == pytest.approx(0.05, rel=1e-9)


@pytest.mark.parametrize("frac", [-0.9, -0.3, 0.1, 0.5, 0.9])
def test_kasai_accuracy_at_20db(frac):
    rng = np.random.default_rng(1)
    v = frac * VNY
    iq = tone_ensemble(np.full(200, v), 64, 200, 20.0, rng)
    est = autocorrelation(iq, prf=PRF, f0=F0, c=C)
    rms = np.sqrt(np.mean((est.velocity - v) ** 2))
    assert rms <= 0.02 * abs(v) + 1e-3 * VNY
    # variance proxy: 2 (v_Ny/pi)^2 (1 - |R1|/R0), |R1|/R0 = SNR/(1+SNR) for a pure tone plus noise
    rho = 100 / 101
    assert np.median(est.variance) == pytest.approx(2 * (VNY / np.pi) ** 2 * (1 - rho), rel=0.3)


def test_lag_and_average_axes():
    rng = np.random.default_rng(2)
    v = 0.02 * VNY                                             # slow flow: use a larger lag
    iq = tone_ensemble(np.full(40, v), 128, 40, 20.0, rng).reshape(8, 5, 128)
    est = autocorrelation(iq, prf=PRF, f0=F0, c=C, lag=8, average=1)
    assert est.velocity.shape == (8,)
    assert np.allclose(est.velocity, v, rtol=0.05)
    with pytest.raises(ShapeError):
        autocorrelation(iq, prf=PRF, f0=F0, c=C, lag=200)
    with pytest.raises(ParameterError):
        autocorrelation(iq, prf=PRF, f0=F0, c=C, lag=0)


def test_loupas_corrects_the_mean_frequency():
    # echoes centred at 3.6 MHz (attenuation downshift) demodulated at 4 MHz
    f_rf, fs, v = 3.6e6, 16e6, 0.1
    m, n = np.meshgrid(np.arange(8), np.arange(48), indexing="ij")
    iq = np.exp(2j * np.pi * ((f_rf - F0) * m / fs - 2 * f_rf * v / C * n / PRF))
    est = loupas(iq, prf=PRF, fs=fs, f_demod=F0, c=C)
    assert est.f_mean == pytest.approx(f_rf, rel=1e-9)
    assert est.velocity == pytest.approx(v, rel=1e-9)
    kasai = autocorrelation(iq, prf=PRF, f0=F0, c=C, average=0).velocity
    assert kasai == pytest.approx(v * f_rf / F0, rel=1e-9)     # Kasai is off by f_rf / f0


def test_noise_only_is_invalid_and_flow_is_valid():
    rng = np.random.default_rng(3)
    noise = (rng.standard_normal((500, 64)) + 1j * rng.standard_normal((500, 64))) / math.sqrt(2)
    est = autocorrelation(noise, prf=PRF, f0=F0, c=C)
    assert not validity_mask(est.power, est.variance, v_nyquist=VNY).any()
    flow = tone_ensemble(np.full(500, 0.3 * VNY), 64, 500, 20.0, rng)
    est = autocorrelation(flow, prf=PRF, f0=F0, c=C)
    assert validity_mask(est.power, est.variance, v_nyquist=VNY).all()
    # with a known noise power, weak echoes fail the SNR test
    assert not validity_mask(est.power, est.variance, v_nyquist=VNY, noise_power=1.0, min_snr_db=6).any()


@pytest.mark.parametrize("frac", [0.5, 1.4, 1.9, -1.9, 2.5])
def test_staggered_prt_dealiasing_up_to_2x_nyquist(frac):
    rng = np.random.default_rng(4)
    t1, t2 = 1 / PRF, 4 / (3 * PRF)
    times = np.concatenate([[0.0], np.cumsum(np.tile([t1, t2], 32))])[:64]
    v = frac * VNY
    iq = tone_ensemble(np.full(100, v), 64, 100, 20.0, rng, times=times)
    est = staggered_autocorrelation(iq, t1=t1, t2=t2, f0=F0, c=C)
    rms = np.sqrt(np.mean((est.velocity - v) ** 2))
    assert rms <= 0.02 * abs(v)
    plain = autocorrelation(iq, prf=PRF, f0=F0, c=C).velocity
    if abs(frac) > 1:
        assert np.all(np.abs(plain - v) > 0.5 * VNY)             # single PRF aliases


def test_dual_prf_dealiasing():
    rng = np.random.default_rng(5)
    p1, p2 = PRF, 0.75 * PRF
    for frac in (-1.9, -0.7, 0.4, 1.6, 1.95):
        v = frac * VNY
        x1 = tone_ensemble(np.full(50, v), 64, 50, 20.0, rng)
        t2 = np.arange(64) / p2
        x2 = tone_ensemble(np.full(50, v), 64, 50, 20.0, rng, times=t2)
        v1 = autocorrelation(x1, prf=p1, f0=F0, c=C).velocity
        v2 = autocorrelation(x2, prf=p2, f0=F0, c=C).velocity
        out = dealias_dual_prf(v1, v2, prf1=p1, prf2=p2, f0=F0, c=C)
        assert np.sqrt(np.mean((out - v) ** 2)) <= 0.02 * abs(v)
    with pytest.raises(ParameterError):
        dealias_dual_prf(0.1, 0.1, prf1=PRF, prf2=PRF * 1.01, f0=F0, c=C)


@pytest.mark.parametrize("frac", [0.6, 1.5, -1.9])
def test_extended_autocorrelation_picks_the_right_fold(frac):
    # Gaussian-envelope speckle of many scatterers moving rigidly; fast time at fs = 4 f0
    rng = np.random.default_rng(6)
    fs, sig_t = 4 * F0, 0.156e-6
    v = frac * VNY
    n_p, n_fast, n_sc, n_gates = 32, 64, 60, 40
    t = np.arange(n_fast) / fs
    tau0 = rng.uniform(0.5e-6, 3.5e-6, (n_gates, n_sc))
    amp = rng.standard_normal((n_gates, n_sc))
    n = np.arange(n_p)
    tau = tau0[..., None] + 2 * v * n / PRF / C                     # (G, S, N)
    env = np.exp(-((t[None, None, :, None] - tau[:, :, None, :]) ** 2) / (2 * sig_t**2))
    iq = np.sum(amp[:, :, None, None] * env * np.exp(-2j * np.pi * F0 * tau[:, :, None, :]), axis=1)
    iq = iq + 0.1 * np.abs(iq).mean() * (rng.standard_normal(iq.shape) + 1j * rng.standard_normal(iq.shape))
    est = extended_autocorrelation(iq, prf=PRF, f0=F0, c=C, fs=fs, max_fold=2)
    aliased = autocorrelation(iq, prf=PRF, f0=F0, c=C, average=-2).velocity
    true_fold = np.round((v - aliased) / (2 * VNY))
    picked = np.round((est.velocity - aliased) / (2 * VNY))
    assert np.allclose(est.velocity, aliased + 2 * VNY * picked)     # only the fold changes
    assert np.mean(picked == true_fold) >= 0.95
    good = picked == true_fold
    # precision is limited here by scatterers sweeping through the short window (up to 11 mm)
    assert np.sqrt(np.mean((est.velocity[good] - v) ** 2)) <= 0.06 * abs(v)


def test_regression_filter_removes_polynomials_and_keeps_flow():
    prf, n = 1e3, 256
    t = np.arange(n) / prf
    clutter = 1e3 * (1 + 2 * t + 3 * t**2)
    flow = np.exp(2j * np.pi * 60 * t)
    y = regression_filter(clutter + flow, 2, prf=prf)
    assert np.allclose(y, regression_filter(flow, 2, prf=prf), atol=1e-6)
    assert abs(np.vdot(flow, y)) / n > 0.95
    # the response: the order-p filter cuts below its cut-off, passes above
    for p in (0, 2, 5):
        fc = regression_cutoff(n, p, prf=prf)
        assert regression_response(fc, n, p, prf=prf) == pytest.approx(0.5, abs=0.01)
        assert regression_response(0.2 * fc, n, p, prf=prf) < 0.3
        assert regression_response(3 * fc, n, p, prf=prf) > 0.8
    assert regression_cutoff(n, regression_order(10.0, n, prf=prf), prf=prf) <= 10.0


def test_regression_on_staggered_times():
    t = np.cumsum(np.tile([1e-3, 4e-3 / 3], 40))
    clutter = 50.0 + 20.0 * t
    y = wall_filter(clutter + 0j, prf=None, cutoff=10.0, times=t)
    assert np.max(np.abs(y)) < 1e-9


def test_iir_highpass_at_1hz():
    prf = 200.0
    t = np.arange(int(4 * prf)) / prf                       # 4 s ensemble
    slow_clutter = 100.0 * (1 + 0.05 * np.sin(2 * np.pi * 0.1 * t))
    flow = np.exp(2j * np.pi * 5.0 * t)                      # 5 Hz Doppler (slow flow near an outlet)
    y = iir_highpass(slow_clutter + flow, prf=prf, cutoff=1.0)
    core = slice(int(prf), -int(prf))
    assert np.abs(y[core] - flow[core]).max() < 0.05
    with pytest.raises(ConfigError, match="1 / cutoff"):
        iir_highpass(np.ones(100), prf=prf, cutoff=1.0)       # 0.5 s < 1 s


def test_wall_filter_errors():
    with pytest.raises(ConfigError, match="too short"):
        wall_filter(np.ones(64), prf=4e3, cutoff=1.0)          # 16 ms cannot cut at 1 Hz
    with pytest.raises(ParameterError):
        wall_filter(np.ones(64), prf=4e3, cutoff=10.0, method="fir")
    with pytest.raises(ParameterError):
        wall_filter(np.ones(64), prf=4e3, cutoff=3e3)
