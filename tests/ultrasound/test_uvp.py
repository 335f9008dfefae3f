"""End-to-end UVP acceptance on simulated ensembles with known truth (issue 3).

Probes: the seed sensor's upper sub-array (``rhinous-dual-4mhz``: 7 elements, 2.5 mm pitch)
for the along-beam profiles, and a classic single-element UVP transducer (5 mm, 4 MHz,
narrow beam) where the truth varies across the beam (pipe, sink): a 7 x 1 mm element
transmit insonifies a +-20 mm wide shell at 50 mm, which would smear those fields.
"""

import math

import numpy as np
import pytest

from ultrasound import ConfigError, DataError, ParameterError, ShapeError
from ultrasound.array import LinearArray, load_probe
from ultrasound.simulate import (Firing, PoiseuillePipe, PulseTrain, ReceiveWindow, Seeding, SolidBodyRotation, Uniform,
                                 WallSink, ensemble)
from ultrasound.uvp import (LineProcessor, MeasurementLine, UVPSettings, check_configuration, depth_velocity_product,
                            effective_rows, flow_map, gate_iq, max_depth, nyquist_velocity, process_line,
                            pulse_length)
from ultrasound.vector import design_matrix

C, FS = 1480.0, 16e6
UPPER = load_probe("rhinous-dual-4mhz").upper
ZU = UPPER.origin[2]
UVP1 = LinearArray(1, 1e-3, 4e6, element_width=5e-3, name="uvp-5mm")
BOX = ([0.015, -0.045, ZU - 0.0015], [0.085, 0.045, ZU + 0.0015])


def assert_within_std(v, ref, cov, k):
    """``v`` equals ``ref`` within ``k`` stated standard deviations per solved component (the
    diagonal of ``cov``); components the fit did not solve (zero variance) must agree exactly."""
    v, ref = np.asarray(v), np.asarray(ref)
    assert np.array_equal(np.isnan(v), np.isnan(ref))
    keep = ~np.isnan(ref)
    std = np.sqrt(np.maximum(np.einsum("...ii->...i", cov), 0.0))[keep]
    d = np.abs(v - ref)[keep]
    solved = std > 0
    assert np.all(d[solved] <= k * std[solved]), (d[solved] / std[solved]).max()
    assert np.all(d[~solved] == 0.0)


def rms_rel(meas, true):
    return float(np.sqrt(np.mean((np.asarray(meas) - true) ** 2)) / np.sqrt(np.mean(np.asarray(true) ** 2)))


@pytest.fixture(scope="session")
def warm():
    """Compile (or load from cache) the numba kernels once."""
    line = MeasurementLine(UPPER, first_gate=0.03, n_gates=2, gate_length=1.5e-3)
    rf = np.zeros((8, 7, 1000), np.float32)
    rf[:, :, 500] = 1.0
    process_line(rf, line, UVPSettings(prf=2e3, c=C, fs=FS, clutter="none", backend="numba", geometry="point"))
    return True


def upper_line(**kw):
    base = dict(first_gate=0.035, gate_spacing=2e-3, gate_length=1.5e-3, n_gates=16)
    base.update(kw)
    return MeasurementLine(UPPER, **base)


def test_physical_limits():
    assert nyquist_velocity(4e3, 4e6, C) == pytest.approx(C * 4e3 / 16e6)
    assert max_depth(4e3, C) == pytest.approx(C / 8e3)
    assert nyquist_velocity(1480, 4e6, C) * max_depth(1480, C) == pytest.approx(depth_velocity_product(4e6, C))
    assert depth_velocity_product(4e6, 1480.0) == pytest.approx(0.068, abs=5e-4)    # anchors table
    assert pulse_length(4e6, 0.6, C) == pytest.approx(C / 2 * 4 * math.log(2) / (math.pi * 0.6 * 4e6))


def test_configuration_errors_name_the_limit():
    line = upper_line(first_gate=0.05, n_gates=100, gate_spacing=1e-3)
    with pytest.raises(ConfigError, match="PRF = 8000 Hz is too high"):
        check_configuration(line, prf=8e3, c=C, fs=FS, n_samples=4000, n_pulses=64)
    with pytest.raises(ConfigError, match="shorter than the pulse"):
        check_configuration(upper_line(gate_length=0.1e-3), prf=2e3, c=C, fs=FS, n_samples=2000, n_pulses=64)
    with pytest.raises(ConfigError, match="too short for a wall-filter cut-off of 1 Hz"):
        check_configuration(upper_line(), prf=4e3, c=C, fs=FS, n_samples=2000, n_pulses=64, cutoff=1.0)
    with pytest.raises(ConfigError, match="record"):
        check_configuration(upper_line(), prf=2e3, c=C, fs=FS, n_samples=500, n_pulses=64)
    with pytest.raises(ConfigError, match="2.5 f0"):
        check_configuration(upper_line(), prf=2e3, c=C, fs=9e6, n_samples=2000, n_pulses=64)
    with pytest.raises(ParameterError):
        MeasurementLine(UPPER, transmit_element=7)
    with pytest.raises(ShapeError):
        process_line(np.zeros((8, 6, 1000)), upper_line(), UVPSettings(prf=2e3, c=C, fs=FS))


def test_uniform_flow_along_beam_error_at_20db(warm):
    prf = 2e3
    vny = nyquist_velocity(prf, UPPER.f0, C)
    v = 0.6 * vny * np.array([math.cos(0.5), math.sin(0.5), 0.0])
    line = upper_line()
    ens = ensemble(UPPER, Uniform(v), window=ReceiveWindow(C, FS, 1600), pulses=PulseTrain(64, prf=prf),
                   seeding=Seeding(BOX, density=2e8), rng=1, snr_db=20)
    res = process_line(ens.rf, line, UVPSettings(prf=prf, c=C, fs=FS))
    assert res.valid.all()
    truth = v @ line.direction
    assert rms_rel(res.axial[res.valid], truth) <= 0.02
    # the single-plane vector fit of this sparse probe is ill-conditioned: flagged, not dropped
    assert res.flagged.all() and np.all(np.isfinite(res.velocity))


def test_rotation_along_beam_error_at_20db(warm):
    prf = 2e3
    vny = nyquist_velocity(prf, UPPER.f0, C)
    y0 = 0.03
    field = SolidBodyRotation(0.5 * vny / y0, center=(0.05, y0, ZU))
    line = upper_line(gate_spacing=3e-3, gate_length=3e-3, n_gates=11)
    ens = ensemble(UPPER, field, window=ReceiveWindow(C, FS, 1600), pulses=PulseTrain(128, prf=prf),
                   seeding=Seeding(BOX, density=2e8), rng=2, snr_db=20)
    res = process_line(ens.rf, line, UVPSettings(prf=prf, c=C, fs=FS))
    truth = field(res.positions) @ line.direction           # = omega * y0 all along the line
    assert np.allclose(truth, 0.5 * vny)
    assert res.valid.all()
    assert rms_rel(res.axial, truth) <= 0.02


def test_staggered_prt_dealiasing_to_1p8_nyquist(warm):
    prf = 2e3
    vny = nyquist_velocity(prf, UPPER.f0, C)
    v = np.array([1.8 * vny, 0.0, 0.0])
    t1, t2 = 1 / prf, 4 / (3 * prf)
    line = upper_line(gate_length=3e-3, gate_spacing=3e-3, n_gates=11)
    ens = ensemble(UPPER, Uniform(v), window=ReceiveWindow(C, FS, 1600), pulses=PulseTrain(64, stagger=(t1, t2)),
                   seeding=Seeding(BOX, density=2e8), rng=3, snr_db=20)
    res = process_line(ens.rf, line, UVPSettings(dealias="staggered", c=C, fs=FS), pulse_times=ens.pulse_times)
    assert res.valid.all()
    assert rms_rel(res.axial, v[0]) <= 0.02
    with pytest.raises(ParameterError):
        process_line(ens.rf, line, UVPSettings(c=C, fs=FS), pulse_times=ens.pulse_times)


def test_extended_autocorrelation_dealiasing_to_1p6_nyquist(warm):
    prf = 2e3
    vny = nyquist_velocity(prf, UPPER.f0, C)
    v = np.array([1.6 * vny, 0.0, 0.0])
    line = upper_line(gate_length=3e-3, gate_spacing=3e-3, n_gates=11)
    ens = ensemble(UPPER, Uniform(v), window=ReceiveWindow(C, FS, 1600), pulses=PulseTrain(64, prf=prf),
                   seeding=Seeding(BOX, density=2e8), rng=4, snr_db=20)
    plain = process_line(ens.rf, line, UVPSettings(prf=prf, c=C, fs=FS))
    assert np.all(np.abs(plain.axial - v[0]) > vny)           # aliased without dealiasing
    res = process_line(ens.rf, line, UVPSettings(prf=prf, c=C, fs=FS, dealias="eam", estimator="kasai"))
    assert res.valid.all()
    assert rms_rel(res.axial, v[0]) <= 0.02


def test_poiseuille_pipe_profile(warm):
    prf, r_pipe, u_max, alpha = 2e3, 0.015, 0.25, math.radians(60)
    axis = np.array([math.cos(alpha), math.sin(alpha), 0.0])
    pipe = PoiseuillePipe(u_max, r_pipe, center=(0.06, 0.0, 0.0), axis=axis)
    chord = r_pipe / math.sin(alpha)
    line = MeasurementLine(UVP1, first_gate=0.06 - chord, gate_spacing=0.75e-3, gate_length=1e-3,
                           n_gates=int(2 * chord / 0.75e-3) + 1)
    ens = ensemble(UVP1, pipe, window=ReceiveWindow(C, FS, 1700), pulses=PulseTrain(512, prf=prf),
                   seeding=Seeding(([0.035, -0.025, -0.00075], [0.085, 0.025, 0.00075]), density=2e9), rng=5,
                   snr_db=20)
    res = process_line(ens.rf, line, UVPSettings(prf=prf, c=C, fs=FS))
    rho = np.abs(line.ranges - 0.06) * math.sin(alpha)
    central = rho < 0.8 * r_pipe
    profile = res.axial / math.cos(alpha)
    truth = u_max * (1 - (rho / r_pipe) ** 2)
    assert res.valid[central].all()
    assert np.max(np.abs(profile[central] - truth[central])) <= 0.02 * u_max


def test_wall_sink_14_l_per_min(warm):
    q, prf = 14e-3 / 60, 1e3
    assert q == pytest.approx(2.33e-4, rel=2e-3)
    sink = WallSink(q, outlet=(0.2, 0.0, 0.0), wall_normal=(-1.0, 0.0, 0.0))
    line = MeasurementLine(UVP1, first_gate=0.05, gate_spacing=5e-3, gate_length=1.5e-3, n_gates=21)
    ens = ensemble(UVP1, sink, window=ReceiveWindow(C, FS, 3400), pulses=PulseTrain(512, prf=prf),
                   seeding=Seeding(([0.02, -0.025, -0.001], [0.2, 0.025, 0.001]), density=5e8), rng=6, snr_db=20)
    res = process_line(ens.rf, line, UVPSettings(prf=prf, c=C, fs=FS, cutoff=1.0))
    dist = 0.2 - line.ranges                                   # 50 .. 150 mm from the outlet
    truth = WallSink.speed(q, dist)                            # toward the outlet = away from the probe
    assert truth[0] == pytest.approx(1.65e-3, rel=0.01) and truth[-1] == pytest.approx(14.8e-3, rel=0.01)
    assert res.valid.all()
    assert np.all(np.abs(res.axial / truth - 1) <= 0.10)


def test_zero_flow_stays_in_the_noise_floor_and_noise_is_invalid(warm):
    prf = 2e3
    line = upper_line()
    ens = ensemble(UPPER, Uniform((0.0, 0.0, 0.0)), window=ReceiveWindow(C, FS, 1600), pulses=PulseTrain(64, prf=prf),
                   seeding=Seeding(BOX, density=2e8), rng=7, snr_db=20)
    res = process_line(ens.rf, line, UVPSettings(prf=prf, c=C, fs=FS, clutter="none"))
    assert res.valid.all()
    assert np.all(np.abs(res.axial) <= 4 * res.axial_std)      # the stated noise floor, 4 sigma
    assert np.sqrt(np.mean((res.axial / res.axial_std) ** 2)) <= 2.0
    # with the wall filter on, stationary echoes are clutter: nothing is reported as flow
    filt = process_line(ens.rf, line, UVPSettings(prf=prf, c=C, fs=FS, clutter="regression", clutter_order=1))
    assert not filt.valid.any()
    noise = ensemble(UPPER, Uniform((0.1, 0.0, 0.0)), window=ReceiveWindow(C, FS, 1600),
                     pulses=PulseTrain(64, prf=prf), seeding=Seeding(BOX, density=2e8), rng=8, noise_only=True)
    for clutter in ("none", "regression"):
        nres = process_line(noise.rf, line, UVPSettings(prf=prf, c=C, fs=FS, clutter=clutter))
        assert not nres.valid.any()
        assert not nres.channel_valid.any()


def test_numba_and_numpy_agree(warm):
    prf = 2e3
    rng = np.random.default_rng(9)
    rf = rng.standard_normal((32, 7, 1700)).astype(np.float32)
    line = upper_line(n_gates=16)
    a, _ = gate_iq(rf, line, UVPSettings(prf=prf, c=C, fs=FS, backend="numba"))
    b, _ = gate_iq(rf, line, UVPSettings(prf=prf, c=C, fs=FS, backend="numpy"))
    assert np.allclose(a, b, rtol=1e-4, atol=1e-4 * np.abs(b).max())
    ens = ensemble(UPPER, Uniform((0.05, 0.02, 0.0)), window=ReceiveWindow(C, FS, 1600),
                   pulses=PulseTrain(32, prf=prf), seeding=Seeding(BOX, density=1e8), rng=10, snr_db=20)
    for est in ("kasai", "loupas"):
        ra = process_line(ens.rf, line,
                          UVPSettings(prf=prf, c=C, fs=FS, backend="numba", estimator=est, clutter_order=2))
        rb = process_line(ens.rf, line,
                          UVPSettings(prf=prf, c=C, fs=FS, backend="numpy", estimator=est, clutter_order=2))
        assert np.allclose(ra.f_doppler, rb.f_doppler, atol=1e-3)
        assert np.array_equal(ra.channel_valid, rb.channel_valid)
        assert np.allclose(ra.axial, rb.axial, atol=1e-5)


def test_fused_line_processor_equals_the_numpy_chain(warm):
    """LineProcessor (fused numba kernels, int16 or float32 RF) = process_line(backend="numpy")."""
    prf = 2e3
    line = upper_line(n_gates=16)
    ens = ensemble(UPPER, Uniform((0.05, 0.02, 0.0)), window=ReceiveWindow(C, FS, 1600),
                   pulses=PulseTrain(32, prf=prf), seeding=Seeding(BOX, density=1e8), rng=10, snr_db=20)
    rf16 = np.round(ens.rf * (8000.0 / np.abs(ens.rf).max())).astype(np.int16)   # as the ADC delivers it
    rows = effective_rows(line, C, return_centroids=True)
    for est, order in (("loupas", 2), ("kasai", 0)):
        proc = LineProcessor(line, UVPSettings(prf=prf, c=C, fs=FS, estimator=est, clutter_order=order),
                             n_samples=1600, n_pulses=32, rows=rows)
        ref = process_line(rf16.astype(np.float32), line,
                           UVPSettings(prf=prf, c=C, fs=FS, backend="numpy", estimator=est, clutter_order=order),
                           rows=rows)
        for rf in (rf16, rf16.astype(np.float32)):
            res = proc(rf)
            assert res.valid.all() and np.array_equal(res.channel_valid, ref.channel_valid)
            assert np.array_equal(res.flagged, ref.flagged)
            assert np.allclose(res.f_doppler, ref.f_doppler, atol=2e-3)              # Hz, float32 sums
            assert np.allclose(res.var_doppler, ref.var_doppler, rtol=1e-3)
            assert np.allclose(res.f_mean, ref.f_mean, rtol=1e-6)
            assert np.allclose(res.axial, ref.axial, atol=1e-6)
            # the lateral components of the seed probe are ill-conditioned (condition ~1500): compare
            # them relative to their stated std (ultrasound.uvp.LineProcessor documents 1e-3 std)
            assert_within_std(res.velocity, ref.velocity, ref.covariance, 1e-3)
            assert np.allclose(res.covariance, ref.covariance, rtol=1e-3, atol=1e-3 * np.abs(ref.covariance).max())
            assert np.allclose(res.condition, ref.condition, rtol=1e-6)
            assert np.allclose(res.principal_direction, ref.principal_direction, atol=1e-6)
            assert np.allclose(res.principal, ref.principal, atol=1e-6)
        assert np.allclose(proc(rf16).power, ref.power, rtol=1e-4)
    # refusals: wrong shape, NaN inside a gate (outside the gates it is never read), bad options
    with pytest.raises(ShapeError):
        proc(rf16[:, :, :1500])
    bad = ens.rf.copy()
    bad[3, 2, proc.samples_used[1] + 5:] = np.nan
    proc(bad)
    bad[3, 2, proc.samples_used[0] + 200] = np.nan
    with pytest.raises(DataError, match="receiver 2"):
        proc(bad)
    with pytest.raises(ParameterError):
        LineProcessor(line, UVPSettings(prf=prf, c=C, fs=FS, clutter="iir"), n_samples=1600, n_pulses=32)
    with pytest.raises(ConfigError, match="record"):
        LineProcessor(line, UVPSettings(prf=prf, c=C, fs=FS), n_samples=800, n_pulses=32)
    # other sampling rates (window length != 8) take the generic FIR
    line10 = upper_line(n_gates=4)
    rf = np.random.default_rng(3).standard_normal((16, 7, 2000)).astype(np.float32)
    p10 = LineProcessor(line10, UVPSettings(prf=prf, c=C, fs=20e6, geometry="point", clutter="none"), n_samples=2000,
                        n_pulses=16)
    r10 = process_line(rf, line10,
                       UVPSettings(prf=prf, c=C, fs=20e6, backend="numpy", geometry="point", clutter="none"))
    assert np.allclose(p10(rf).power, r10.power, rtol=1e-4)
    assert np.allclose(p10(rf).coherence, r10.coherence, atol=1e-5)
    assert not p10(rf).valid.any()                                   # white noise is never flow


def test_fused_line_processor_other_sampling_lag_and_filter_order(warm):
    """The fused chain's general paths = the numpy chain: a non-integer carrier period (fs = 4.5 f0:
    dense taps, a sub-sample grid of 4 samples, so the carrier phase step applied to R(1, 0) is not 1),
    lag 2, an odd ensemble, a 2-vector wall filter, and a line of 70 gates (two blocks, the last one short)."""
    prf, fs = 2e3, 18e6
    line = upper_line(n_gates=70, gate_spacing=0.6e-3)
    ens = ensemble(UPPER, Uniform((0.05, 0.02, 0.0)), window=ReceiveWindow(C, fs, 1900),
                   pulses=PulseTrain(33, prf=prf), seeding=Seeding(BOX, density=1e8), rng=12, snr_db=20)
    proc = LineProcessor(line, UVPSettings(prf=prf, c=C, fs=fs, clutter_order=1, lag=2, geometry="point"),
                         n_samples=1900, n_pulses=33)
    plan = proc._plan
    assert len(plan.bounds) == 3 and plan.ph_i != 0.0 and plan.step == 4            # the paths this test is for
    ref = process_line(ens.rf, line,
                       UVPSettings(prf=prf, c=C, fs=fs, backend="numpy", clutter_order=1, lag=2, geometry="point"))
    res = proc(ens.rf.astype(np.float32))
    assert res.valid.mean() > 0.9 and np.array_equal(res.channel_valid, ref.channel_valid)
    assert np.allclose(res.f_doppler, ref.f_doppler, atol=2e-3)
    assert np.allclose(res.f_mean, ref.f_mean, rtol=1e-6)
    assert np.allclose(res.power, ref.power, rtol=1e-4)
    assert np.allclose(res.var_doppler, ref.var_doppler, rtol=1e-3)
    assert_within_std(res.velocity, ref.velocity, ref.covariance, 1e-3)


def test_fused_atan2_equals_libm():
    """The inlined atan2 of the fused estimator = math.atan2 to rounding, every quadrant and edge."""
    from ultrasound.uvp._fused import atan2
    rng = np.random.default_rng(5)
    y = rng.standard_normal(3000) * 10.0 ** rng.uniform(-8, 8, 3000)
    x = rng.standard_normal(3000) * 10.0 ** rng.uniform(-8, 8, 3000)
    edges = [(0.0, 1.0), (-0.0, -1.0), (0.0, -1.0), (1.0, 0.0), (-1.0, 0.0), (0.0, 0.0), (-0.0, -0.0),
             (1.0, 1.0), (-1.0, -1.0), (math.tan(0.66), 1.0), (1e-300, -1.0), (math.inf, 1.0), (1.0, -math.inf),
             (math.nan, 1.0)]
    for yy, xx in list(zip(y, x)) + edges:
        want = math.atan2(yy, xx)
        got = atan2(yy, xx)
        assert (math.isnan(got) and math.isnan(want)) or (abs(got - want) <= 4e-16 * max(abs(want), 1e-300)
                                                          and math.copysign(1, got) == math.copysign(1, want))


def test_measurement_volume_model_matches_the_simulator(warm):
    """The sparse probe's receive volumes flatten the across-array Doppler slope; the model predicts it."""
    prf = 2e3
    v = np.array([0.1 * math.cos(0.5), 0.1 * math.sin(0.5), 0.0])
    line = upper_line(first_gate=0.04, n_gates=11)
    rows = effective_rows(line, C)
    point = design_matrix(line.e_tx(), line.e_rx(), f0=UPPER.f0, c=C)
    meas = []
    for seed in (11, 12):
        ens = ensemble(UPPER, Uniform(v), window=ReceiveWindow(C, FS, 1600), pulses=PulseTrain(64, prf=prf),
                       seeding=Seeding(BOX, density=2e8), rng=seed)
        meas.append(process_line(ens.rf, line, UVPSettings(prf=prf, c=C, fs=FS, clutter="none"), rows=rows).f_doppler)
    fd = np.mean(meas, axis=(0, 1))                           # per-channel mean over gates and seeds
    err_volume = np.abs(fd - (rows @ v).mean(0))
    err_point = np.abs(fd - (point @ v).mean(0))
    slope_point = np.ptp((point @ v).mean(0))
    assert slope_point > 30.0                                  # Hz across the 7 channels for a point gate
    assert err_volume.max() < 0.25 * slope_point               # the volume model explains the data
    assert err_point.max() > 0.3 * slope_point                 # the point model does not


def test_flow_map_sweep(warm):
    prf = 2e3
    v = np.array([0.05, 0.0, 0.0])
    lines = [upper_line(theta=t, n_gates=6, gate_spacing=4e-3) for t in (-0.1, 0.0, 0.1)]
    ens = [ensemble(UPPER, Uniform(v), window=ReceiveWindow(C, FS, 1600), pulses=PulseTrain(32, prf=prf),
                    seeding=Seeding(BOX, density=1e8), firing=Firing(theta=ln.theta), rng=20 + i, snr_db=20).rf
           for i, ln in enumerate(lines)]
    fm = flow_map(ens, lines, UVPSettings(prf=prf, c=C, fs=FS))
    assert fm.positions.shape == (18, 3) and fm.covariance.shape == (18, 3, 3)
    assert np.array_equal(fm.line_index, np.repeat([0, 1, 2], 6))
    assert np.allclose(fm.theta[6:12], 0.0)
    with pytest.raises(ShapeError):
        flow_map(ens[:2], lines, UVPSettings(prf=prf, c=C, fs=FS))


def test_flow_map_runs_the_fused_chain_where_the_settings_allow_it(warm, monkeypatch):
    """flow_map = process_line per line (numpy reference) within the LineProcessor tolerance where the fused
    chain runs the settings, and exactly process_line where it does not (IIR, dealiasing, backend numpy)."""
    prf = 2e3
    lines = [upper_line(theta=t, n_gates=6, gate_spacing=4e-3) for t in (-0.1, 0.1)]
    ens = [ensemble(UPPER, Uniform((0.05, 0.02, 0.0)), window=ReceiveWindow(C, FS, 1600),
                    pulses=PulseTrain(32, prf=prf), seeding=Seeding(BOX, density=1e8), firing=Firing(theta=ln.theta),
                    rng=30 + i, snr_db=20).rf for i, ln in enumerate(lines)]
    used, call = [], LineProcessor.__call__
    monkeypatch.setattr(LineProcessor, "__call__", lambda self, rf: used.append(self.line) or call(self, rf))
    for s in (UVPSettings(prf=prf, c=C, fs=FS), UVPSettings(prf=prf, c=C, fs=FS, clutter="none", estimator="kasai",
                                                            covariance="model")):
        assert LineProcessor.runs(s)
        used.clear()
        fm = flow_map(ens, lines, s)
        assert len(used) == 2 and all(a is b for a, b in zip(used, lines))     # one fused LineProcessor per line
        refs = [process_line(e, ln, s.replace(backend="numpy")) for e, ln in zip(ens, lines)]
        ref = {f: np.concatenate([getattr(r, f) for r in refs]) for f in ("velocity", "covariance", "axial",
                                                                         "principal", "valid", "flagged")}
        assert fm.valid.all() and np.array_equal(fm.valid, ref["valid"]) and np.array_equal(fm.flagged, ref["flagged"])
        assert np.allclose(fm.axial, ref["axial"], atol=1e-6) and np.allclose(fm.principal, ref["principal"], atol=1e-6)
        assert_within_std(fm.velocity, ref["velocity"], ref["covariance"], 1e-3)
        assert np.allclose(fm.covariance, ref["covariance"], rtol=1e-3, atol=1e-3 * np.abs(ref["covariance"]).max())
    monkeypatch.undo()
    # the other settings: process_line, nothing else (a LineProcessor would refuse them)
    calls = []
    monkeypatch.setattr(LineProcessor, "__init__", lambda self, *a, **k: calls.append(a))
    for s in (UVPSettings(prf=prf, c=C, fs=FS, clutter="iir", cutoff=80.0, backend="numpy"),
              UVPSettings(prf=prf, c=C, fs=FS, dealias="eam", backend="numpy"),
              UVPSettings(prf=prf, c=C, fs=FS, backend="numpy")):
        assert not LineProcessor.runs(s)
        fm = flow_map(ens, lines, s)
        ref = [process_line(e, ln, s) for e, ln in zip(ens, lines)]
        assert np.array_equal(fm.velocity, np.concatenate([r.velocity for r in ref]), equal_nan=True)
        assert np.array_equal(fm.axial_std, np.concatenate([r.axial_std for r in ref]), equal_nan=True)
    assert not calls
    monkeypatch.undo()
    # the input checks of process_line hold on the fused path too: NaN anywhere, wrong channel count
    bad = [e.copy() for e in ens]
    bad[1][0, 0, -1] = np.nan                      # outside every gate: the fused kernel would not read it
    with pytest.raises(DataError):
        flow_map(bad, lines, UVPSettings(prf=prf, c=C, fs=FS))
    with pytest.raises(ShapeError):
        flow_map([e[:, :6] for e in ens], lines, UVPSettings(prf=prf, c=C, fs=FS))


def test_steered_sparse_line_measures_the_principal_component(warm):
    """Steering the sparse probe by 0.25 rad does not steer its Doppler sensitivity: the best-measured
    component stays near the array normal, and that component is right within 2 %."""
    prf = 2e3
    vny = nyquist_velocity(prf, UPPER.f0, C)
    v = 0.6 * vny * np.array([math.cos(0.5), math.sin(0.5), 0.0])
    line = upper_line(theta=0.25)
    ens = ensemble(UPPER, Uniform(v), window=ReceiveWindow(C, FS, 1600), pulses=PulseTrain(64, prf=prf),
                   seeding=Seeding(BOX, density=2e8), firing=Firing(theta=0.25), rng=13, snr_db=20)
    res = process_line(ens.rf, line, UVPSettings(prf=prf, c=C, fs=FS))
    truth = res.principal_direction @ v
    assert rms_rel(res.principal, truth) <= 0.02
    assert np.all(np.abs(np.arctan2(res.principal_direction[:, 1], res.principal_direction[:, 0])) < 0.1)
    assert np.all(res.principal_std < res.axial_std)            # along the steered beam: ill-determined


def test_cli_simulated_sink(tmp_path, warm):
    import json

    import h5py

    from fusion.cli import main

    out = tmp_path / "sink"
    assert main(["uvp", "--simulate", "sink", "--out", str(out), "--pulses", "256", "--seed", "3"]) == 0
    summ = json.loads((out / "summary.json").read_text())
    assert summ["scenario"] == "sink" and summ["n_valid"] == summ["n_gates"] == 21
    assert summ["principal_max_error_rel"] < 0.5          # relative to the RMS speed over 50-150 mm
    with h5py.File(out / "flow_map.h5") as f:
        assert f["velocity"].attrs["units"] == "m/s" and f["positions"].attrs["units"] == "m"
        assert f["covariance"].shape == (21, 3, 3)
        truth = f["truth/principal"][()]
        assert np.all(np.abs(f["principal"][()] / truth - 1) <= 0.10)
    assert (out / "flow_map.png").stat().st_size > 10_000
    assert main(["uvp", "--out", str(out)]) == 1           # neither --simulate nor a recording


def test_flow_fields_against_their_formulas():
    from ultrasound.simulate import RoundJet, advect

    jet = RoundJet(3.0, 0.01, origin=(0.0, 0.0, 0.0), direction=(1.0, 0.0, 0.0))
    x = np.array([[0.3, 0.0, 0.0], [0.6, 0.0, 0.0], [0.3, 0.094 * 0.3, 0.0], [0.02, 0.0, 0.0]])
    u = jet(x)[:, 0]
    assert u[0] == pytest.approx(5.8 * 3.0 * 0.01 / 0.3)                 # centre line B U_j d / x
    assert u[1] == pytest.approx(u[0] / 2)                                # 1/x decay
    assert u[2] == pytest.approx(u[0] / 2)                                # half-width S x
    assert u[3] == pytest.approx(3.0)                                     # potential core
    sink = WallSink(2.33e-4, outlet=(0.2, 0.0, 0.0), wall_normal=(-1.0, 0.0, 0.0), background=(0.0, 1e-3, 0.0))
    v = sink([[0.1, 0.0, 0.0]])[0]
    assert v[0] == pytest.approx(2.33e-4 / (2 * math.pi * 0.1**2)) and v[1] == pytest.approx(1e-3)
    assert not sink.inside(np.array([[0.25, 0.0, 0.0]]))[0]              # behind the wall
    pipe = PoiseuillePipe(0.2, 0.01)
    assert pipe.flow_rate == pytest.approx(math.pi * 0.01**2 * 0.1)      # pi R^2 U_mean
    assert np.allclose(pipe([[0.005, 0.3, 0.0]])[0], [0.0, 0.2 * 0.75, 0.0])
    rot = SolidBodyRotation(2.0, center=(0.0, 0.0, 0.0))
    p = advect(rot, [[0.05, 0.0, 0.0]], math.pi / 4, substeps=50)[0]     # a quarter turn at 2 rad/s
    assert np.allclose(p, [0.0, 0.05, 0.0], atol=1e-7)


def test_settings_are_validated_once_with_the_bad_value_and_the_range():
    """UVPSettings refuses every bad choice or range on construction, naming the value and what is allowed;
    the chain's entry points take nothing else."""
    from ultrasound import BackendError
    ok = dict(prf=2e3, c=C, fs=FS)
    bad = [(dict(clutter="fir"), ParameterError, "clutter = 'fir' is not one of 'regression', 'iir', 'none'"),
           (dict(estimator="mean"), ParameterError, "'loupas', 'kasai'"),
           (dict(dealias="fold"), ParameterError, "None, 'staggered', 'eam'"),
           (dict(geometry="cone"), ParameterError, "'volume', 'point'"),
           (dict(covariance="sandwich"), ParameterError, "'calibrated', 'model'"),
           (dict(backend="cuda"), BackendError, "'numba', 'numpy'"),
           (dict(lag=0), ParameterError, "lag = 0 must be an integer >= 1"),
           (dict(lag=1.5), ParameterError, "lag = 1.5"),
           (dict(clutter_order=33), ParameterError, r"clutter_order = 33 must be an integer in \[0, 32\]"),
           (dict(max_fold=-1), ParameterError, r"max_fold = -1 must be an integer in \[0, 16\]"),
           (dict(min_coherence=1.0), ParameterError, r"min_coherence = 1.0 is outside the allowed range \(0, 1\)"),
           (dict(max_condition=0.0), ParameterError, "max_condition = 0.0 must be a finite number > 0"),
           (dict(cutoff=-1.0), ParameterError, "cutoff = -1.0 Hz"),
           (dict(clutter="iir"), ParameterError, "needs cutoff"),
           (dict(t0=math.nan), ParameterError, "t0 = nan s"),
           (dict(prf=None), ParameterError, "prf = None"),
           (dict(prf=-2e3), ParameterError, "prf = -2000.0 Hz"),
           (dict(c=0.0), ParameterError, "c = 0.0 m/s"),
           (dict(fs=math.inf), ParameterError, "fs = inf Hz")]
    for change, err, msg in bad:
        with pytest.raises(err, match=msg):
            UVPSettings(**{**ok, **change})
    s = UVPSettings(**ok, lag=2.0, clutter_order=1.0)
    assert (s.lag, s.clutter_order) == (2, 1) and type(s.lag) is int        # normalised
    assert UVPSettings(c=C, fs=FS, dealias="staggered").prf is None          # staggered: pulse_times instead
    with pytest.raises(ParameterError, match="lag = 0"):
        s.replace(lag=0)                                                      # variants are validated too
    with pytest.raises(AttributeError):
        s.lag = 3                                                             # frozen
    line = upper_line(n_gates=4)
    rf = np.zeros((16, 7, 1600), np.float32)
    with pytest.raises(ParameterError, match="settings must be a UVPSettings"):
        process_line(rf, line, dict(ok))
    with pytest.raises(ParameterError, match="dealias = 'eam'"):
        LineProcessor(line, s.replace(dealias="eam"), n_samples=1600, n_pulses=16)
    with pytest.raises(TypeError):
        process_line(rf, line, prf=2e3, c=C, fs=FS)                          # no keyword chain any more
