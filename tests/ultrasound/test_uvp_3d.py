"""3-D vector velocity: one sub-array transmits, both sub-arrays receive the same volume (issue 3).

Truth from the simulator (``ensemble(..., receivers=sensor)``). Bounds of the issue: magnitude
<= 5 %, direction <= 3 deg where the channel-angle spread is >= 10 deg, SNR 20 dB, 0.6 v_Ny.
Measured figures and reasoning: docs/uvp.md, "3-D vectors: both sub-arrays receive".
"""

import math

import numpy as np
import pytest

from ultrasound import ParameterError, ShapeError
from ultrasound.array import DualPlaneArray, LinearArray, load_probe, receive_subarrays
from ultrasound.simulate import Firing, PulseTrain, ReceiveWindow, Seeding, Uniform, ensemble
from ultrasound.uvp import (LineProcessor, MeasurementLine, UVPSettings, effective_rows, gate_iq, nyquist_velocity,
                            process_line)
from ultrasound.vector import angle_spread
from .test_vector import vector_errors  # noqa: E402  (one definition)

C, FS, PRF = 1480.0, 16e6, 2e3
SEED = load_probe("rhinous-dual-4mhz")
ZU = SEED.upper.origin[2]
VNY = nyquist_velocity(PRF, SEED.upper.f0, C)
# 0.6 v_Ny at 29 deg in the upper plane's azimuth and 23 deg out of it: x, y and z all present
V3 = 0.6 * VNY * np.array([math.cos(0.5) * math.cos(0.4), math.sin(0.5) * math.cos(0.4), math.sin(0.4)])

# a dense dual-plane probe of the seed's layout (the dense-probe set-up of tests/ultrasound/test_vector.py for each
# sub-array): 32 x 0.45 mm elements at 0.5 mm pitch, ~5-cycle burst (20 % bandwidth), Hann transmit taper
_DENSE_KW = dict(n_elements=32, pitch=0.5e-3, f0=4e6, element_width=0.45e-3, bandwidth=0.2)
DENSE_DUAL = DualPlaneArray(LinearArray(**_DENSE_KW, origin=SEED.upper.origin, axis=SEED.upper.axis, name="dense-up"),
                            LinearArray(**_DENSE_KW, origin=SEED.lower.origin, axis=SEED.lower.axis, name="dense-lo"),
                            name="dense-dual")
HANN32 = tuple(np.hanning(34)[1:-1])




def seed_line(tx=None, **kw):
    base = dict(first_gate=0.03, gate_spacing=2e-3, gate_length=1.5e-3, n_gates=8)
    base.update(kw)
    return MeasurementLine(SEED.upper if tx is None else tx, **base)


def test_receivers_layout_and_default_is_the_transmitting_array():
    up, lo = SEED.upper, SEED.lower
    plain = seed_line()
    same = seed_line(receivers=up)
    again = seed_line(receivers=load_probe("rhinous-dual-4mhz").upper)     # equal geometry, another object
    for ln in (plain, same, again):
        assert ln.n_rx == 7 and ln.transmit_channels.tolist() == list(range(7))
        assert np.array_equal(ln.e_rx(), plain.e_rx()) and np.array_equal(ln.gate_times(C), plain.gate_times(C))
    assert np.array_equal(effective_rows(same, C), effective_rows(plain, C))
    both = seed_line(receivers=SEED)
    assert both.n_rx == 14 and np.array_equal(both.rx_positions, SEED.positions)       # device channel order
    assert np.array_equal(both.e_rx()[:, :7], plain.e_rx())
    assert np.array_equal(both.gate_times(C)[:, :7], plain.gate_times(C))
    rows3, rows2 = effective_rows(both, C), effective_rows(plain, C)
    assert rows3.shape == (8, 14, 3) and np.array_equal(rows3[:, :7], rows2)          # own channels unchanged
    assert np.all(rows2[..., 2] == 0.0) and np.all(rows3[:, 7:, 2] < 0)               # the lower ones see z
    low = seed_line(tx=lo, receivers=SEED)
    assert low.transmit_channels.tolist() == list(range(7, 14))
    assert receive_subarrays(lo, SEED)[1] == 7
    # the simulator: noise-free, the dual-receive ensemble holds the single-array ensemble on its channels
    box = ([0.02, -0.02, ZU - 0.0015], [0.05, 0.02, ZU + 0.0015])
    kw = dict(window=ReceiveWindow(C, FS, 1100), pulses=PulseTrain(3, prf=PRF), seeding=Seeding(box, density=3e7),
              rng=4)
    one = ensemble(up, Uniform(V3), **kw)
    dual = ensemble(up, Uniform(V3), receivers=SEED, **kw)
    assert dual.rf.shape == (3, 14, 1100) and np.array_equal(dual.rf[:, :7], one.rf)
    assert np.array_equal(dual.delays, one.delays) and np.array_equal(dual.apodization, one.apodization)
    assert np.abs(dual.rf[:, 7:]).max() > 0.05 * np.abs(one.rf).max()                 # the lower ones hear it
    lbox = ([0.02, -0.0015, -ZU - 0.02], [0.05, 0.0015, -ZU + 0.02])
    kw["seeding"] = Seeding(lbox, density=3e7)
    assert np.array_equal(ensemble(lo, Uniform(V3), receivers=SEED, **kw).rf[:, 7:], ensemble(lo, Uniform(V3), **kw).rf)


def test_bad_receivers_are_refused():
    with pytest.raises(ParameterError, match="not the transmitting array"):
        seed_line(receivers=SEED.lower)
    with pytest.raises(ParameterError, match="not a sub-array of receivers"):
        seed_line(receivers=DENSE_DUAL)
    with pytest.raises(ParameterError, match="must be None, a LinearArray or a DualPlaneArray"):
        seed_line(receivers="both")
    with pytest.raises(ParameterError, match="must be None, a LinearArray or a DualPlaneArray"):
        seed_line(receivers=SEED.positions)
    other_f0 = DualPlaneArray(SEED.upper, LinearArray(7, 2.5e-3, 5e6, element_width=1e-3, origin=SEED.lower.origin,
                                                      axis=SEED.lower.axis))
    with pytest.raises(ParameterError, match="f0 = 5e"):
        seed_line(receivers=other_f0)
    box = ([0.02, -0.02, ZU - 0.0015], [0.05, 0.02, ZU + 0.0015])
    with pytest.raises(ParameterError, match="not a sub-array of receivers"):
        ensemble(SEED.upper, Uniform(V3), window=ReceiveWindow(C, FS, 1100), pulses=PulseTrain(3, prf=PRF),
                 seeding=Seeding(box, density=3e7), receivers=DENSE_DUAL)
    with pytest.raises(ShapeError, match="14"):               # a 14-channel line needs 14-channel RF
        process_line(np.zeros((8, 7, 1100)), seed_line(receivers=SEED), UVPSettings(prf=PRF, c=C, fs=FS))


@pytest.fixture(scope="module")
def dense_3d():
    """6 gates of 3 mm at 29-44 mm, upper sub-array focused at 37 mm, all 64 elements receiving."""
    kw = dict(first_gate=0.029, gate_spacing=3e-3, gate_length=3e-3, n_gates=6, focus_range=0.037,
              apodization=HANN32)
    up = DENSE_DUAL.upper
    line3 = MeasurementLine(up, receivers=DENSE_DUAL, **kw)
    line2 = MeasurementLine(up, **kw)
    box = ([0.021, -0.008, ZU - 0.0015], [0.055, 0.008, ZU + 0.0015])
    ens = ensemble(up, Uniform(V3), window=ReceiveWindow(C, FS, 1250), pulses=PulseTrain(64, prf=PRF),
                   seeding=Seeding(box, density=2e8), firing=Firing(focus_range=0.037, apodization=HANN32), rng=1,
                   snr_db=20, receivers=DENSE_DUAL)
    return line3, line2, ens


def test_3d_uniform_flow_with_a_dense_dual_plane_probe(dense_3d):
    """Met with both sub-arrays receiving: measured magnitude 2.0 %, direction 1.8 deg RMS (seed 1; seeds 2
    and 3: 1.3 % / 2.1 deg and 2.5 % / 2.9 deg), conditioning 18-28, the out-of-plane z component within
    6 % at every gate (calibrated std 1.4-3.5 mm/s of 43 mm/s; the model covariance said 0.7)."""
    line3, _, ens = dense_3d
    assert np.all(np.degrees(angle_spread(line3.e_rx())) >= 10.0)         # where the bound applies
    res = process_line(ens.rf, line3, UVPSettings(prf=PRF, c=C, fs=FS))
    assert res.velocity.shape == (6, 3) and res.f_doppler.shape == (6, 64)
    assert res.valid.all() and res.channel_valid.all() and not res.flagged.any() and np.all(res.condition < 40)
    assert np.all(np.linalg.eigvalsh(res.covariance) > 0)                  # a 3-D fit: every direction claimed
    mag, ang = vector_errors(res.velocity, np.broadcast_to(V3, res.velocity.shape))
    assert mag <= 0.05 and ang <= 3.0
    assert np.all(np.abs(res.velocity[:, 2] / V3[2] - 1) <= 0.08)          # all three components
    assert np.all(np.abs(res.velocity[:, 0] / V3[0] - 1) <= 0.02)
    assert np.sqrt(np.mean((res.velocity[:, 1] / V3[1] - 1) ** 2)) <= 0.10
    assert np.all(np.sqrt(res.covariance[:, 2, 2]) < 0.1 * V3[2])


def test_2d_fit_of_the_same_data_cannot_see_the_out_of_plane_component(dense_3d):
    """The upper sub-array's 32 channels of the same ensemble: a 2-D fit in its x-y plane. It reports
    z = 0 with zero variance (nothing claimed across the plane) and the in-plane projection right, so
    against the 3-D truth it is off by the elevation: magnitude cos(23 deg) - 1 = -7.9 % (measured
    -6.6 % RMS) and direction 23 deg."""
    _, line2, ens = dense_3d
    res = process_line(ens.rf[:, :32], line2, UVPSettings(prf=PRF, c=C, fs=FS))
    assert res.valid.all() and not res.flagged.any()
    assert np.all(res.velocity[:, 2] == 0.0) and np.all(res.covariance[:, 2, :] == 0.0)
    v_plane = V3 * [1.0, 1.0, 0.0]
    mag, ang = vector_errors(res.velocity, np.broadcast_to(v_plane, res.velocity.shape))
    assert mag <= 0.05 and ang <= 3.0
    mag, ang = vector_errors(res.velocity, np.broadcast_to(V3, res.velocity.shape))
    elevation = math.degrees(math.asin(V3[2] / np.linalg.norm(V3)))
    assert ang == pytest.approx(elevation, abs=1.0) and elevation > 20.0
    signed = np.mean(np.linalg.norm(res.velocity, axis=1)) / np.linalg.norm(V3) - 1
    assert signed == pytest.approx(math.cos(math.radians(elevation)) - 1, abs=0.025)


def test_seed_probe_with_both_subarrays_is_flagged_not_silently_wrong():
    """The seed sensor, upper sub-array transmitting, 14 channels, gates 30-44 mm: the lower elements add
    z (gate mean within 1 %, calibrated std 4-8 mm/s), but y stays the seed's lost lateral component, so the
    conditioning figure is 430-900 (462-900 plane wave, 432-767 focused; one plane: 315-648) and every gate
    is flagged. The point-gate rows look well conditioned (17-21) and give y = 0 and z 14 % low."""
    box = ([0.022, -0.03, ZU - 0.0015], [0.054, 0.03, ZU + 0.0015])
    for focus in (None, 0.037):
        line = seed_line(focus_range=focus, receivers=SEED)
        assert np.all(np.degrees(angle_spread(line.e_rx())) >= 10.0)
        ens = ensemble(SEED.upper, Uniform(V3), window=ReceiveWindow(C, FS, 1250), pulses=PulseTrain(64, prf=PRF),
                       seeding=Seeding(box, density=2e8), firing=Firing(focus_range=focus), rng=1, snr_db=20,
                       receivers=SEED)
        res = process_line(ens.rf, line, UVPSettings(prf=PRF, c=C, fs=FS))
        assert res.valid.all() and res.flagged.all() and np.all(res.condition >= 300)
        one = process_line(ens.rf[:, :7], seed_line(focus_range=focus), UVPSettings(prf=PRF, c=C, fs=FS))
        assert np.all(res.condition > one.condition)                    # the 3-D fit is no better conditioned
        sd = np.sqrt(np.diagonal(res.covariance, axis1=1, axis2=2))
        assert np.all(sd[:, 1] > 20 * sd[:, 2])                          # what is lost is y, not z
        assert abs(np.mean(res.velocity[:, 2]) / V3[2] - 1) <= 0.05 and np.all(sd[:, 2] < 0.25 * V3[2])
        assert np.sqrt(np.mean((res.principal / (res.principal_direction @ V3) - 1) ** 2)) <= 0.02
        pt = process_line(ens.rf, line, UVPSettings(prf=PRF, c=C, fs=FS, geometry="point"))
        assert not pt.flagged.any()                                      # well conditioned on paper ...
        _, ang = vector_errors(pt.velocity, np.broadcast_to(V3, pt.velocity.shape))
        assert ang >= 20.0 and np.mean(pt.velocity[:, 2]) < 0.9 * V3[2]  # ... and wrong in fact


def test_seed_probe_lower_transmit_upper_receivers_is_conditioned_but_loose():
    """The other way round, the lower sub-array transmitting: the upper elements lie across its x-z plane
    (their y spread is not collapsed by the volume, which spreads along z) and 17 mm off its origin along
    z (a bistatic lever on the lower array's lateral z), so the seed gets a 3-D fit with conditioning
    22-32 at 35-55 mm, not flagged. Measured (2 seeds, plane and focused): x within 1 %, gate means of
    y 17.1-19.6 and z 25.6-28.3 mm/s (truth 20, 30), per-gate errors 1.5-3 x the model std (A^T W A)^+:
    the volume model is approximate for this wide shell (docs/uvp.md). The calibrated covariance covers
    it (z RMS error 0.74 x its median calibrated std for this seed, 1.5 x the model's)."""
    v = np.array([0.05, 0.02, 0.03])
    z = SEED.lower.origin[2]
    line = seed_line(tx=SEED.lower, first_gate=0.035, n_gates=11, receivers=SEED)
    box = ([0.025, -0.0015, z - 0.035], [0.065, 0.0015, z + 0.035])
    ens = ensemble(SEED.lower, Uniform(v), window=ReceiveWindow(C, FS, 1500), pulses=PulseTrain(64, prf=PRF),
                   seeding=Seeding(box, density=2e8), rng=10, snr_db=20, receivers=SEED)
    res = process_line(ens.rf, line, UVPSettings(prf=PRF, c=C, fs=FS))
    assert res.valid.all() and not res.flagged.any() and np.all((res.condition > 15) & (res.condition < 40))
    assert np.all(np.abs(res.velocity[:, 0] / v[0] - 1) <= 0.02)
    mean = res.velocity.mean(axis=0)
    assert abs(mean[1] / v[1] - 1) <= 0.2 and abs(mean[2] / v[2] - 1) <= 0.15
    sd = np.sqrt(np.diagonal(res.covariance, axis1=1, axis2=2))
    model = process_line(ens.rf, line, UVPSettings(prf=PRF, c=C, fs=FS, covariance="model"))
    sd_model = np.sqrt(np.diagonal(model.covariance, axis1=1, axis2=2))
    z_rms = np.sqrt(np.mean((res.velocity - v) ** 2, axis=0))[2]
    assert z_rms > 1.2 * np.median(sd_model[:, 2])                    # looser than the model claims ...
    assert z_rms < 1.5 * np.median(sd[:, 2])                          # ... within what the calibration says


def test_backends_agree_on_14_channels():
    """process_line numba = numpy and LineProcessor (int16 and float32) = numpy on a 14-channel line."""
    line = seed_line(first_gate=0.06, n_gates=16, receivers=SEED)
    box = ([0.05, -0.03, ZU - 0.0015], [0.1, 0.03, ZU + 0.0015])
    ens = ensemble(SEED.upper, Uniform((0.05, 0.02, 0.03)), window=ReceiveWindow(C, FS, 2100),
                   pulses=PulseTrain(32, prf=PRF), seeding=Seeding(box, density=1e8), rng=10, snr_db=20,
                   receivers=SEED)
    a, _ = gate_iq(ens.rf, line, UVPSettings(prf=PRF, c=C, fs=FS, backend="numba"))
    b, _ = gate_iq(ens.rf, line, UVPSettings(prf=PRF, c=C, fs=FS, backend="numpy"))
    assert a.shape[1] == 14 and np.allclose(a, b, rtol=1e-4, atol=1e-4 * np.abs(b).max())
    rows = effective_rows(line, C, return_centroids=True)
    ref = process_line(ens.rf, line, UVPSettings(prf=PRF, c=C, fs=FS, backend="numpy", clutter_order=2), rows=rows)
    nb_ = process_line(ens.rf, line, UVPSettings(prf=PRF, c=C, fs=FS, backend="numba", clutter_order=2), rows=rows)
    proc = LineProcessor(line, UVPSettings(prf=PRF, c=C, fs=FS, clutter_order=2), n_samples=2100, n_pulses=32,
                         rows=rows)
    assert proc.line.n_rx == 14 and ref.channel_valid.mean() > 0.95
    rf16 = np.round(ens.rf * (8000.0 / np.abs(ens.rf).max())).astype(np.int16)
    ref16 = process_line(rf16.astype(np.float32), line,
                         UVPSettings(prf=PRF, c=C, fs=FS, backend="numpy", clutter_order=2), rows=rows)
    for res, want in ((nb_, ref), (proc(ens.rf), ref), (proc(rf16), ref16), (proc(rf16.astype(np.float32)), ref16)):
        assert res.f_doppler.shape == (16, 14)
        assert np.array_equal(res.channel_valid, want.channel_valid) and np.array_equal(res.flagged, want.flagged)
        assert np.allclose(res.f_doppler, want.f_doppler, atol=2e-3)
        assert np.allclose(res.var_doppler, want.var_doppler, rtol=1e-3)
        assert np.allclose(res.velocity, want.velocity, atol=1e-4)
        assert np.allclose(res.condition, want.condition, rtol=1e-6)
        assert np.allclose(res.principal, want.principal, atol=1e-5)
    numpy_proc = LineProcessor(line, UVPSettings(prf=PRF, c=C, fs=FS, clutter_order=2, backend="numpy"),
                               n_samples=2100, n_pulses=32, rows=rows)
    assert np.allclose(numpy_proc(ens.rf).velocity, ref.velocity, atol=1e-12)


def test_cli_simulated_uniform_received_on_both_subarrays(tmp_path):
    import json

    import h5py

    from fusion.cli import main

    out = tmp_path / "both"
    assert main(["uvp", "--simulate", "uniform", "--receive", "both", "--pulses", "16", "--out", str(out)]) == 0
    summ = json.loads((out / "summary.json").read_text())
    assert summ["receive"] == "both" and summ["n_rx"] == 14 and summ["n_valid"] == summ["n_gates"] == 55
    assert summ["fraction_flagged"] == 1.0 and summ["median_condition"] > 300      # the seed probe, as pinned above
    assert summ["principal_rms_error_rel"] < 0.03
    with h5py.File(out / "flow_map.h5") as f:
        assert f["covariance"].shape == (55, 3, 3) and np.all(f["covariance"][:, 2, 2] > 0)   # z is claimed
    assert main(["uvp", "--simulate", "sink", "--receive", "both", "--out", str(tmp_path / "sink")]) == 1
