"""Vector reconstruction: exact recovery, covariance vs Monte Carlo, conditioning, flags, 2D/3D."""

import numpy as np
import pytest

from ultrasound import DataError, ShapeError
from ultrasound.array import load_probe
from ultrasound.vector import angle_spread, design_matrix, reconstruct, solve

F0, C = 4e6, 1480.0


def line_geometry(r, pitch=2.5e-3, n=7):
    gate = np.array([r, 0.0, 0.0])
    el = np.stack([np.zeros(n), (np.arange(n) - (n - 1) / 2) * pitch, np.zeros(n)], axis=1)
    e_rx = (el - gate) / np.linalg.norm(el - gate, axis=1, keepdims=True)
    return np.array([-1.0, 0.0, 0.0]), e_rx


def test_exact_recovery_2d_in_the_plane():
    e_tx, e_rx = line_geometry(0.06)
    v = np.array([0.03, -0.02, 0.0])
    fd = design_matrix(e_tx, e_rx, f0=F0, c=C) @ v
    fit = reconstruct(fd, np.ones(7), e_tx, e_rx, f0=F0, c=C)
    assert np.allclose(fit.velocity, v, atol=1e-12)
    assert fit.n_dims == 2
    assert fit.covariance[2, 2] == 0.0                     # nothing claimed across the plane
    assert fit.residual == pytest.approx(0.0, abs=1e-9)


def test_conditioning_matches_the_anchor_table():
    # uvp-anchors 1.1: 7 elements, 2.5 mm pitch, unit noise on b_i = c f_Di / f0
    for r, lat, ax in ((0.1, 7.6, 0.19), (0.2, 15.1, 0.19), (0.4, 30.2, 0.19)):
        e_tx, e_rx = line_geometry(r)
        var_fd = (F0 / C) ** 2 * np.ones(7)                 # unit variance of b_i in (m/s)^2
        fit = reconstruct(np.zeros(7), var_fd, e_tx, e_rx, f0=F0, c=C)
        std = np.sqrt(np.diag(fit.covariance))
        assert std[1] == pytest.approx(lat, rel=0.02)
        assert std[0] == pytest.approx(ax, rel=0.05)
        assert fit.condition == pytest.approx(std[1] / std[0], rel=0.05)
    e_tx, e_rx = line_geometry(0.4)
    assert reconstruct(np.zeros(7), 1.0, e_tx, e_rx, f0=F0, c=C, max_condition=100).flagged
    e_tx, e_rx = line_geometry(0.1)
    assert not reconstruct(np.zeros(7), 1.0, e_tx, e_rx, f0=F0, c=C, max_condition=100).flagged


def test_covariance_matches_monte_carlo():
    rng = np.random.default_rng(0)
    e_tx, e_rx = line_geometry(0.05)
    v = np.array([0.05, 0.03, 0.0])
    sig = rng.uniform(2.0, 8.0, 7)                          # Hz, unequal channel noise
    a = design_matrix(e_tx, e_rx, f0=F0, c=C)
    fd = a @ v + sig * rng.standard_normal((4000, 7))
    fit = reconstruct(fd, sig**2, e_tx, e_rx, f0=F0, c=C)
    assert np.allclose(fit.velocity.mean(0), v, atol=4 * np.sqrt(np.diag(fit.covariance[0])).max() / np.sqrt(4000))
    emp = np.cov(fit.velocity[:, :2].T)
    assert np.allclose(emp, fit.covariance[0, :2, :2], rtol=0.1)
    assert np.median(fit.residual) == pytest.approx(1.0, rel=0.15)
    # weighting beats equal weights
    eq = reconstruct(fd, np.ones(7), e_tx, e_rx, f0=F0, c=C)
    assert np.var(eq.velocity[:, 1]) > np.var(fit.velocity[:, 1])


def test_3d_from_both_subarrays():
    sensor = load_probe("rhinous-dual-4mhz")
    gate = np.array([0.05, 0.0, 0.0])
    el = sensor.positions
    e_rx = (el - gate) / np.linalg.norm(el - gate, axis=1, keepdims=True)
    e_tx = -gate / np.linalg.norm(gate)
    v = np.array([0.02, 0.01, -0.015])
    fd = design_matrix(e_tx, e_rx, f0=F0, c=C) @ v
    fit = reconstruct(fd, np.ones(14), e_tx, e_rx, f0=F0, c=C)
    assert fit.n_dims == 3
    assert np.allclose(fit.velocity, v, atol=1e-12)


def test_invalid_channels_and_flags():
    e_tx, e_rx = line_geometry(0.05)
    v = np.array([0.05, 0.03, 0.0])
    fd = design_matrix(e_tx, e_rx, f0=F0, c=C) @ v
    bad = fd.copy()
    bad[2] += 300.0                                          # an outlier channel marked invalid
    valid = np.ones(7, bool)
    valid[2] = False
    fit = reconstruct(bad, np.ones(7), e_tx, e_rx, f0=F0, c=C, valid=valid)
    assert np.allclose(fit.velocity, v, atol=1e-12)
    one = reconstruct(fd, np.ones(7), e_tx, e_rx, f0=F0, c=C, valid=np.eye(7, dtype=bool)[3])
    assert one.flagged and one.n_dims == 1                  # one channel: 1D along its bisector, flagged
    none = reconstruct(fd, np.ones(7), e_tx, e_rx, f0=F0, c=C, valid=np.zeros(7, bool))
    assert none.flagged and not np.isfinite(none.condition)


def test_batched_gates_and_errors():
    e_tx, e_rx = line_geometry(0.05)
    rows = design_matrix(e_tx, e_rx, f0=F0, c=C)
    vs = np.random.default_rng(1).normal(0, 0.05, (10, 3)) * [1, 1, 0]
    fit = solve(vs @ rows.T, np.ones((10, 7)), np.broadcast_to(rows, (10, 7, 3)))
    assert np.allclose(fit.velocity, vs, atol=1e-12)
    with pytest.raises(DataError):
        reconstruct(np.zeros(7), np.zeros(7), e_tx, e_rx, f0=F0, c=C)
    with pytest.raises(ShapeError):
        reconstruct(np.zeros(6), np.ones(7), e_tx, e_rx, f0=F0, c=C)


def test_angle_spread():
    _, e_rx = line_geometry(0.0858)                        # outer elements at +-7.5 mm
    assert np.rad2deg(angle_spread(e_rx)) == pytest.approx(10.0, abs=0.05)
    valid = np.zeros(7, bool)
    valid[2:5] = True
    assert angle_spread(e_rx, valid) < angle_spread(e_rx)


# -- vector acceptance on simulated ensembles (issue 3: magnitude <= 5 %, direction <= 3 deg where the
#    channel-angle spread is >= 10 deg, SNR 20 dB, 0.6 v_Ny) -------------------------------------------
# Measured numbers and the reasoning: docs/uvp.md, "Vector velocity: what works and what does not".

import math  # noqa: E402

from ultrasound.array import LinearArray  # noqa: E402
from ultrasound.simulate import (Firing, PulseTrain, ReceiveWindow, Seeding, SolidBodyRotation, Uniform,  # noqa: E402
                                 ensemble)
from ultrasound.uvp import MeasurementLine, UVPSettings, effective_rows, nyquist_velocity, process_line  # noqa: E402

FS, PRF = 16e6, 2e3
SEED_UPPER = load_probe("rhinous-dual-4mhz").upper
ZU = SEED_UPPER.origin[2]
# a dense probe of the seed's aperture: 32 x 0.45 mm elements at 0.5 mm pitch (16 mm, as the seed's 7 x 2.5 mm)
DENSE = LinearArray(32, 0.5e-3, 4e6, element_width=0.45e-3, origin=tuple(SEED_UPPER.origin), name="dense-32")
# the same probe driven with a ~5-cycle burst (20 % bandwidth) and a Hann transmit taper: a clean focused beam
DENSE_BURST = LinearArray(32, 0.5e-3, 4e6, element_width=0.45e-3, bandwidth=0.2, origin=tuple(SEED_UPPER.origin),
                          name="dense-32-burst")
HANN32 = tuple(np.hanning(34)[1:-1])


def vector_errors(fit_v, true_v):
    mag = np.linalg.norm(fit_v, axis=-1) / np.linalg.norm(true_v, axis=-1) - 1.0
    cosang = np.sum(fit_v * true_v, -1) / np.linalg.norm(fit_v, axis=-1) / np.linalg.norm(true_v, axis=-1)
    ang = np.degrees(np.arccos(np.clip(cosang, -1.0, 1.0)))
    return float(np.sqrt(np.mean(mag**2))), float(np.sqrt(np.mean(ang**2)))


def dense_run(array, field, n_pulses, seed, apodization=None, model=False):
    """6 gates of 3 mm at 29-44 mm, transmit focused at 37 mm, every element receiving its own gate.
    With ``model``, also the same ensemble processed with ``covariance="model"``."""
    line = MeasurementLine(array, first_gate=0.029, gate_spacing=3e-3, gate_length=3e-3, n_gates=6,
                           focus_range=0.037, apodization=apodization)
    box = ([0.021, -0.03, ZU - 0.0015], [0.055, 0.03, ZU + 0.0015])
    ens = ensemble(array, field, window=ReceiveWindow(C, FS, 1250), pulses=PulseTrain(n_pulses, prf=PRF),
                   seeding=Seeding(box, density=2e8), firing=Firing(focus_range=0.037, apodization=apodization),
                   rng=seed, snr_db=20)
    rows = effective_rows(line, C, return_centroids=True)
    res = process_line(ens.rf, line, UVPSettings(prf=PRF, c=C, fs=FS), rows=rows)
    assert np.all(np.degrees(angle_spread(line.e_rx())) >= 10.0)   # where the bound applies
    if model:
        return line, res, process_line(ens.rf, line, UVPSettings(prf=PRF, c=C, fs=FS, covariance="model"), rows=rows)
    return line, res


def rotation():
    vny = nyquist_velocity(PRF, DENSE.f0, C)
    return SolidBodyRotation(0.5 * vny / 0.03, center=(0.038, 0.03, ZU))        # omega = 3.1 rad/s


def test_vector_acceptance_uniform_flow():
    """Met with an honest configuration (dense aperture, focused Hann-tapered ~5-cycle burst, per-receiver
    gates, measurement-volume sensitivities, 64 pulses): measured magnitude 1.3 %, direction 1.1 deg RMS."""
    v = 0.6 * nyquist_velocity(PRF, DENSE.f0, C) * np.array([math.cos(0.5), math.sin(0.5), 0.0])
    line, res = dense_run(DENSE_BURST, Uniform(v), 64, 1, HANN32)
    assert res.valid.all() and not res.flagged.any() and np.all(res.condition < 25)
    mag, ang = vector_errors(res.velocity, np.broadcast_to(v, res.velocity.shape))
    assert mag <= 0.05 and ang <= 3.0
    assert np.sqrt(np.mean((res.axial / (v @ line.direction) - 1) ** 2)) <= 0.02


def test_vector_acceptance_solid_body_rotation():
    """Same configuration in a rotation (lateral -28..+19 mm/s along the line, along-beam 92 mm/s):
    measured for this seed (3) magnitude 0.5 %, direction 2.2 deg RMS; seeds 4 and 5: 1.4 and 2.1 deg."""
    field = rotation()
    line, res = dense_run(DENSE_BURST, field, 64, 3, HANN32)
    truth = field(res.positions)
    assert res.valid.all() and not res.flagged.any()
    mag, ang = vector_errors(res.velocity, truth)
    assert mag <= 0.05 and ang <= 3.0
    assert np.sqrt(np.mean((res.axial / (truth @ line.direction) - 1) ** 2)) <= 0.02
    # the lateral component really is resolved along the line (not a constant): slope d V_y / d x = omega
    slope = np.polyfit(line.ranges, res.velocity[:, 1], 1)[0]
    assert slope == pytest.approx(field.omega, rel=0.15)


def test_vector_limit_of_the_seed_probe_is_pinned():
    """The seed probe (7 x 1 mm at 2.5 mm = 6.8 wavelengths) cannot: its per-element short pulses spread the
    transmit over a +-20 mm shell, the receivers' volumes differ, the across-array Doppler slope collapses.
    Plane-wave or focused transmit alike: conditioning >= 300 (all gates flagged); fitting the point-gate
    Eq. A.2 instead gives a biased vector (measured: magnitude about -12 %, direction about 30 deg RMS)."""
    v = 0.6 * nyquist_velocity(PRF, SEED_UPPER.f0, C) * np.array([math.cos(0.5), math.sin(0.5), 0.0])
    box = ([0.022, -0.03, ZU - 0.0015], [0.054, 0.03, ZU + 0.0015])
    for focus in (None, 0.037):
        line = MeasurementLine(SEED_UPPER, first_gate=0.03, gate_spacing=2e-3, gate_length=1.5e-3, n_gates=8,
                               focus_range=focus)
        assert np.all(np.degrees(angle_spread(line.e_rx())) >= 10.0)
        ens = ensemble(SEED_UPPER, Uniform(v), window=ReceiveWindow(C, FS, 1250), pulses=PulseTrain(64, prf=PRF),
                       seeding=Seeding(box, density=2e8), firing=Firing(focus_range=focus), rng=1, snr_db=20)
        vol = process_line(ens.rf, line, UVPSettings(prf=PRF, c=C, fs=FS))
        assert vol.valid.all() and vol.flagged.all() and np.all(vol.condition >= 300)
        pt = process_line(ens.rf, line, UVPSettings(prf=PRF, c=C, fs=FS, geometry="point"))
        assert not pt.flagged.any()                                  # well conditioned on paper ...
        mag, ang = vector_errors(pt.velocity, np.broadcast_to(v, pt.velocity.shape))
        assert mag >= 0.08 and ang >= 20.0                           # ... and wrong in fact
        assert np.mean(np.linalg.norm(pt.velocity, axis=1)) < np.linalg.norm(v)   # lateral slope flattened
    # the burst + Hann taper that rescues the dense probe does not rescue the sparse one (grating lobes at
    # +-8.5 deg of a narrow-band beam): measured conditioning about 600
    burst = LinearArray(7, 2.5e-3, 4e6, element_width=1e-3, bandwidth=0.2, origin=tuple(SEED_UPPER.origin))
    hann7 = tuple(np.hanning(9)[1:-1])
    line, res = dense_run(burst, Uniform(v), 16, 1, hann7)
    assert res.flagged.all() and np.all(res.condition >= 300)


def test_vector_limit_of_a_short_untapered_pulse_in_rotation_is_pinned():
    """The same dense probe with the short pulse (60 % bandwidth) and no taper fails in the rotation: the
    aperture's edge waves put each receiver's volume elsewhere, so the along-beam shear dV_x/dy = -omega
    leaks into the across-array slope (a pure shear with no lateral flow reads 10-70 mm/s lateral).
    Measured: direction 19 deg RMS at 64 pulses (15 deg at 128), far outside the model covariance
    (A^T W A)^+; the along-beam component stays within 2 %. The leak varies from gate to gate, so the
    calibrated covariance (docs/uvp.md, covariance calibration) sees much of it in the neighbouring-gate
    scatter: measured lateral error 1.9 x its calibrated std (12 x the model std's)."""
    field = rotation()
    line, res, res_model = dense_run(DENSE, field, 64, 3, model=True)
    truth = field(res.positions)
    assert np.sqrt(np.mean((res.axial / (truth @ line.direction) - 1) ** 2)) <= 0.02
    mag, ang = vector_errors(res.velocity, truth)
    assert 10.0 <= ang <= 30.0 and mag <= 0.12
    assert np.array_equal(res.velocity, res_model.velocity)          # only the covariance differs
    lat_rms = np.sqrt(np.mean((res.velocity[:, 1] - truth[:, 1]) ** 2))
    assert lat_rms > 5 * np.sqrt(np.mean(res_model.covariance[:, 1, 1]))
    assert lat_rms < 3 * np.sqrt(np.mean(res.covariance[:, 1, 1]))
