"""Calibration of the reported velocity covariance against Monte Carlo scatter (issue 3: "report both
honestly through the covariance"), and the njit kernels of ultrasound.uvp._covariance against numpy.

Monte Carlo: independent particle seeds, SNR 20 dB, 64 pulses. The normalised error ``(estimate - truth) /
reported std`` must have an RMS near 1 and about 95 % of it inside 2 sigma. Measured (docs/uvp.md,
"Covariance calibration"; 16-40 realizations per case) with the model covariance ``(A^T W A)^+`` the RMS is
2.4-4.1, with the calibrated covariance 0.8-1.2 for these cases. Bounds here: [0.5, 1.4] for the dense probe
(the calibration is conservative there, 0.77-1.02 measured over 16-24 seeds, and 8 realizations x 6 gates
give about +-0.1),
[0.7, 1.4] for the seed probe's principal component (1.11 measured; 10 x 16 gates, about +-0.07).
"""

import math

import numpy as np
import pytest

from ultrasound import ParameterError
from ultrasound.uvp import _covariance as cv
from ultrasound.array import LinearArray, load_probe
from ultrasound.simulate import Firing, PulseTrain, ReceiveWindow, Seeding, Uniform, ensemble
from ultrasound.uvp import (MeasurementLine, UVPSettings, calibrated_covariance, effective_rows, nyquist_velocity,
                            process_line)

C, FS, PRF = 1480.0, 16e6, 2e3
UPPER = load_probe("rhinous-dual-4mhz").upper
ZU = UPPER.origin[2]
VNY = nyquist_velocity(PRF, UPPER.f0, C)
V = 0.6 * VNY * np.array([math.cos(0.5), math.sin(0.5), 0.0])
# the dense-probe set-up of tests/ultrasound/test_vector.py: 32 x 0.45 mm at 0.5 mm, ~5-cycle burst, Hann taper, focus 37 mm
DENSE_BURST = LinearArray(32, 0.5e-3, 4e6, element_width=0.45e-3, bandwidth=0.2, origin=tuple(UPPER.origin),
                          name="dense-32-burst")
HANN32 = tuple(np.hanning(34)[1:-1])


# -- the njit kernels against an independent numpy computation ----------------------------------------------

def _sqrt_pinv_sqrt(a):
    lam, vec = np.linalg.eigh(0.5 * (a + a.T))
    keep = lam > 1e-9 * max(lam[-1], 0.0) if lam[-1] > 0 else np.zeros(3, bool)
    r = (vec * np.where(keep, np.sqrt(np.where(keep, lam, 0.0)), 0.0)) @ vec.T
    ri = (vec * np.where(keep, 1.0 / np.sqrt(np.where(keep, lam, 1.0)), 0.0)) @ vec.T
    return r, ri


def _reference(vel, cov, rkm, rk, f_mean, var, valid_ch, rows, kf, f0, usable, half):
    """The calibration written out with numpy.linalg, gate by gate (no shared code with the kernels)."""
    G = vel.shape[0]
    M = rkm.shape[-1]
    split = np.zeros((G, 3, 3))
    have = np.zeros(G, bool)
    for g in range(G):
        use = valid_ch[g]
        if not usable[g] or not use.any():
            continue
        za, zb = rkm[g, :, : M // 2].sum(-1), rkm[g, :, M // 2:].sum(-1)
        d_f = kf * f0 / f_mean[g] * (np.angle(za * np.conj(rk[g])) - np.angle(zb * np.conj(rk[g])))
        w = np.where(use, 1.0 / var[g], 0.0)
        dv = cov[g] @ (rows[g].T @ (w * d_f))
        split[g], have[g] = np.outer(dv, dv) / 4.0, True
    roots = [_sqrt_pinv_sqrt(c) for c in cov]
    kb = [ri @ s @ ri for (r, ri), s in zip(roots, split)]
    kd = {}
    for g in range(1, G - 1):
        if usable[g - 1] and usable[g] and usable[g + 1]:
            _, wi = _sqrt_pinv_sqrt(cov[g - 1] + 4 * cov[g] + cov[g + 1])
            w = wi @ (vel[g - 1] - 2 * vel[g] + vel[g + 1])
            kd[g] = np.outer(w, w)
    out = cov.copy()
    for g in range(G):
        if not usable[g]:
            continue
        win = range(max(0, g - half), min(G, g + half + 1))
        b = [kb[j] for j in win if usable[j] and have[j]]
        d = [kd[j] for j in win if j in kd]
        if not b and not d:
            continue
        k_b = np.mean(b, axis=0) if b else np.zeros((3, 3))
        if d:
            lam, vec = np.linalg.eigh(np.mean(d, axis=0) - k_b)
            k_b = k_b + (vec * np.maximum(lam, 0.0)) @ vec.T
        if len(b) + len(d) < 3:                                      # rank-deficient: floor at the model
            lam, vec = np.linalg.eigh(k_b - np.eye(3))
            k_b = np.eye(3) + (vec * np.maximum(lam, 0.0)) @ vec.T
        r, _ = _sqrt_pinv_sqrt(cov[g])
        out[g] = r @ k_b @ r
    return out


def _random_line(rng, G=9, I=6, M=7, planar=True):
    rows = rng.normal(0.0, 3e3, (G, I, 3))
    rows[..., 0] -= 5e3
    if planar:
        rows[..., 2] = 0.0
    var = rng.uniform(1.0, 9.0, (G, I))
    valid_ch = rng.random((G, I)) > 0.15
    valid_ch[:, :2] = True
    w = np.where(valid_ch, 1.0 / var, 0.0)
    nw = np.einsum("gi,gik,gil->gkl", w, rows, rows)
    cov = np.linalg.pinv(nw, hermitian=True)
    vel = rng.normal(0.0, 0.02, (G, 3)) * ([1, 1, 0] if planar else 1.0)
    rkm = rng.normal(1.0, 0.3, (G, I, M)) * np.exp(1j * (0.4 + rng.normal(0, 0.3, (G, I, M))))
    rk = rkm.mean(-1)
    f_mean = rng.uniform(3.7e6, 4.1e6, (G, I))
    return vel, cov, rkm, rk, f_mean, var, valid_ch, rows


@pytest.mark.parametrize("planar", [True, False])
def test_kernels_equal_an_independent_numpy_computation(planar):
    rng = np.random.default_rng(7 + planar)
    vel, cov, rkm, rk, f_mean, var, valid_ch, rows = _random_line(rng, planar=planar)
    usable = np.ones(len(vel), bool)
    usable[4] = False                                               # a gate without a vector breaks the chain
    kf, f0 = PRF / (2 * math.pi), 4e6
    got = calibrated_covariance(vel, cov, usable, rows, var, valid_ch, (rkm, rk, f_mean, kf, f0, True))
    want = _reference(vel, cov, rkm, rk, f_mean, var, valid_ch, rows, kf, f0, usable, 2)
    assert np.allclose(got, want, rtol=1e-9, atol=1e-12 * np.abs(want).max())
    assert np.array_equal(got[4], cov[4])                           # unusable gates keep the model covariance
    if planar:
        assert np.all(got[:, 2, :] == 0.0) or np.abs(got[:, 2, :]).max() < 1e-12 * np.abs(got).max()
    # the 3 x 3 Jacobi solver against numpy.linalg.eigh
    lam, vec, m = np.empty(3), np.empty((3, 3)), np.empty((3, 3))
    for a in list(cov) + [np.diag([3.0, 1.0, 2.0]), np.zeros((3, 3))]:
        cv.eig_sym3(a, lam, vec, m)
        want_l = np.linalg.eigvalsh(a)
        assert np.allclose(lam, want_l, atol=1e-12 * max(np.abs(want_l).max(), 1e-300))
        assert np.allclose(vec @ np.diag(lam) @ vec.T, a, atol=1e-12 * max(np.abs(a).max(), 1e-300))


def test_consistent_errors_leave_the_model_covariance_unchanged():
    """If every half-gate split scatters exactly as the model says (K_split = I) and the vectors are
    smooth (no second-difference scatter), the calibration returns the model covariance."""
    rng = np.random.default_rng(3)
    vel, cov, *_ = _random_line(rng)
    G = len(vel)
    vel = np.broadcast_to(vel[0], vel.shape).copy()                  # D = 0
    work = cv.line_work(G)
    out = np.empty_like(cov)
    cv.calibrate_line(vel, cov, cov.copy(), np.ones(G, bool), np.ones(G, bool), 2, out, *work)
    assert np.allclose(out, cov, rtol=1e-9, atol=1e-12 * np.abs(cov).max())
    # the split alone says twice the variance: the calibration follows it
    cv.calibrate_line(vel, cov, 2.0 * cov, np.ones(G, bool), np.ones(G, bool), 2, out, *work)
    assert np.allclose(out, 2.0 * cov, rtol=1e-9, atol=1e-12 * np.abs(cov).max())
    # neither estimate available (no split, isolated usable gates): the model covariance
    usable = np.zeros(G, bool)
    usable[::2] = True
    cv.calibrate_line(vel, cov, cov, np.zeros(G, bool), usable, 2, out, *work)
    assert np.array_equal(out, cov)
    with pytest.raises(ParameterError):
        calibrated_covariance(vel, cov, usable, np.zeros((G, 3, 3)), np.ones((G, 3)), np.ones((G, 3), bool), half=-1)


def test_a_gate_with_too_few_replicas_is_never_below_the_model_covariance():
    """A gate whose neighbours within the pooling window are unusable pools one split replica:
    a rank-1 correction that would state zero variance across it (seen on a noise-level survey
    line: principal std 0.02 mm/s beside 0.4 mm/s). It is floored at the model covariance, and
    follows the replica where that says more."""
    rng = np.random.default_rng(11)
    vel, cov, rkm, rk, f_mean, var, valid_ch, rows = _random_line(rng, planar=False)
    G = len(vel)
    usable = np.zeros(G, bool)
    usable[[0, 4, 8]] = True                                         # isolated gates (half = 2)
    kf, f0 = PRF / (2 * math.pi), 4e6
    got = calibrated_covariance(vel, cov, usable, rows, var, valid_ch, (rkm, rk, f_mean, kf, f0, True))
    want = _reference(vel, cov, rkm, rk, f_mean, var, valid_ch, rows, kf, f0, usable, 2)
    assert np.allclose(got, want, rtol=1e-9, atol=1e-12 * np.abs(want).max())
    for g in np.flatnonzero(usable):
        _, ri = _sqrt_pinv_sqrt(cov[g])
        k = ri @ got[g] @ ri
        assert np.linalg.eigvalsh(k).min() > 1.0 - 1e-9                # never below the model covariance
        assert np.linalg.eigvalsh(k).max() > 1.0 + 1e-6 or np.allclose(k, np.eye(3))


def test_model_option_and_velocities_unchanged():
    line = MeasurementLine(UPPER, first_gate=0.035, gate_spacing=2e-3, gate_length=1.5e-3, n_gates=8)
    ens = ensemble(UPPER, Uniform(V), window=ReceiveWindow(C, FS, 1300), pulses=PulseTrain(32, prf=PRF),
                   seeding=Seeding(([0.025, -0.03, ZU - 0.0015], [0.06, 0.03, ZU + 0.0015]), density=2e8), rng=5,
                   snr_db=20)
    rows = effective_rows(line, C, return_centroids=True)
    cal = process_line(ens.rf, line, UVPSettings(prf=PRF, c=C, fs=FS), rows=rows)
    mod = process_line(ens.rf, line, UVPSettings(prf=PRF, c=C, fs=FS, covariance="model"), rows=rows)
    assert np.array_equal(cal.velocity, mod.velocity) and np.array_equal(cal.var_doppler, mod.var_doppler)
    assert not np.allclose(cal.covariance, mod.covariance)
    u = line.direction
    assert np.allclose(cal.axial_std, np.sqrt(np.einsum("i,gij,j->g", u, cal.covariance, u)))
    assert np.allclose(cal.principal_std, np.sqrt(np.einsum("gi,gij,gj->g", cal.principal_direction,
                                                            cal.covariance, cal.principal_direction)))
    with pytest.raises(ParameterError):
        process_line(ens.rf, line, UVPSettings(prf=PRF, c=C, fs=FS, covariance="sandwich"), rows=rows)


# -- Monte Carlo calibration against the simulator truth ---------------------------------------------------

def _normalised_errors(line, array, seeds, region, rows, *, n_samples, firing=Firing()):
    """z = (estimate - truth) / reported std per (realization, gate) for the model and the calibrated covariance."""
    out = {"model": [], "calibrated": []}
    u = line.direction
    for seed in seeds:
        ens = ensemble(array, Uniform(V), window=ReceiveWindow(C, FS, n_samples), pulses=PulseTrain(64, prf=PRF),
                       seeding=Seeding(region, density=2e8), firing=firing, rng=seed, snr_db=20)
        for kind in out:
            res = process_line(ens.rf, line, UVPSettings(prf=PRF, c=C, fs=FS, covariance=kind), rows=rows)
            assert res.valid.all()
            sd = np.sqrt(np.diagonal(res.covariance, axis1=1, axis2=2))
            out[kind].append(np.column_stack([(res.velocity[:, 0] - V[0]) / sd[:, 0],
                                              (res.velocity[:, 1] - V[1]) / sd[:, 1],
                                              (res.principal - res.principal_direction @ V) / res.principal_std,
                                              (res.axial - u @ V) / res.axial_std]))
    return {k: np.concatenate(v) for k, v in out.items()}          # (n, 4): x, y, principal, axial


def _rms(z):
    return np.sqrt(np.mean(z**2, axis=0))


def test_dense_probe_uniform_flow_covariance_is_calibrated():
    """Dense probe (tests/ultrasound/test_vector.py set-up, seeding box +-8 mm across the beam for speed: the same
    miscalibration as +-30 mm, 3.2 / 2.3 x in axial / lateral std). 8 realizations x 6 gates. Measured here:
    model RMS z 4.1 (x, axial) and 2.4 (y, lateral); calibrated 1.20 and 0.81, 94 % and 96 % inside 2 sigma
    (16 other seeds: 1.02 and 0.80; the +-30 mm box, 24 seeds: 0.77 and 0.79)."""
    line = MeasurementLine(DENSE_BURST, first_gate=0.029, gate_spacing=3e-3, gate_length=3e-3, n_gates=6,
                           focus_range=0.037, apodization=HANN32)
    rows = effective_rows(line, C, return_centroids=True)
    z = _normalised_errors(line, DENSE_BURST, range(2000, 2008), ([0.021, -0.008, ZU - 0.0015],
                           [0.055, 0.008, ZU + 0.0015]), rows, n_samples=1250,
                           firing=Firing(focus_range=0.037, apodization=HANN32))
    model, cal = _rms(z["model"]), _rms(z["calibrated"])
    assert np.all(model[:2] > 2.0)                                   # the model covariance is 2-3.5 x optimistic
    assert np.all((cal[:2] >= 0.5) & (cal[:2] <= 1.4)), cal
    assert np.all(np.mean(np.abs(z["calibrated"][:, :2]) <= 2, axis=0) >= 0.88)
    assert np.allclose(z["calibrated"][:, 3], z["calibrated"][:, 0])  # axial = x for this line


def test_seed_probe_principal_component_covariance_is_calibrated():
    """Seed probe, 16 gates of 1.5 mm at 35-65 mm, 10 realizations: the best-measured component (along the
    array normal) was 2.4 x optimistic in std. Measured here: model RMS z 2.19, calibrated 1.06, 94 % inside
    2 sigma (40 other seeds: 2.39 and 1.11)."""
    line = MeasurementLine(UPPER, first_gate=0.035, gate_spacing=2e-3, gate_length=1.5e-3, n_gates=16)
    rows = effective_rows(line, C, return_centroids=True)
    z = _normalised_errors(line, UPPER, range(3000, 3010), ([0.015, -0.045, ZU - 0.0015], [0.085, 0.045, ZU + 0.0015]),
                           rows, n_samples=1600)
    model, cal = _rms(z["model"]), _rms(z["calibrated"])
    assert model[2] > 1.8
    assert 0.7 <= cal[2] <= 1.4, cal
    assert np.mean(np.abs(z["calibrated"][:, 2]) <= 2) >= 0.88
