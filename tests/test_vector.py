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
