"""Tests of the pulse-echo forward model against independent truths.

Truths used: the geometric arrival time (r_i + r_j) / c, the spreading law, the analytic
attenuated Gaussian checked against an FFT application of exp(-a L f^2), the analytic
sinc * cos directivity, reciprocity, linear superposition of time-shifted FMC rows, the
realised noise level, and the image-source echo R / (2 z) of a smooth plane (Kirchhoff).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings, strategies as st
from scipy.signal import hilbert

from ultrasound.array import LinearArray, load_probe
from ultrasound.errors import DataError, GeometryError, ParameterError, RhinousError, ShapeError
from ultrasound.medium import Medium
from ultrasound.simulate import (Firing, PulseTrain, ReceiveWindow, Seeding, SurfaceScatterers, Uniform, add_noise,
                                 attenuated_pulse, debris_slug, ensemble, full_matrix, mesh_scatterers, plane_mesh,
                                 pulse_sigma_t, signal_level, time_axis, tone_burst, transmit)

C = 1480.0
NO_ATT = Medium(C, 0.0)


@pytest.fixture(scope="session")
def arr7():
    return LinearArray(7, 2.5e-3, 4e6, element_width=1.0e-3, bandwidth=0.6)


@pytest.fixture(scope="session", autouse=True)
def warm_jit(arr7):
    """Compile (or load from cache) every kernel variant once per session."""
    full_matrix(arr7, [[0.02, 0.0, 0.0]], window=ReceiveWindow(C, 40e6, 64))
    transmit(arr7, np.zeros(7), [[0.02, 0.0, 0.0]], window=ReceiveWindow(C, 40e6, 64))
    v, f = plane_mesh((0.02, 0, 0), (-1, 0, 0), (2e-3, 2e-3))
    s = mesh_scatterers(v, f, spacing=1e-3)
    full_matrix(arr7, s, window=ReceiveWindow(C, 40e6, 64))
    transmit(arr7, np.zeros(7), s, window=ReceiveWindow(C, 40e6, 64))


def envelope_peak_time(x, fs, t0=0.0):
    """Time of the envelope maximum, refined by a parabola through log-envelope (exact for a Gaussian)."""
    env = np.abs(hilbert(np.asarray(x, dtype=np.float64)))
    k = int(np.argmax(env))
    y0, y1, y2 = np.log(env[k - 1: k + 2])
    frac = 0.5 * (y0 - y2) / (y0 - 2 * y1 + y2)
    peak = math.exp(y1 - 0.25 * (y0 - y2) * frac)
    return t0 + (k + frac) / fs, peak


# -- pulse ---------------------------------------------------------------------------

def test_tone_burst_spectrum_bandwidth():
    f0, bw, fs = 4e6, 0.6, 200e6
    t, p = tone_burst(f0, bw, fs, n_sigma=6.0)
    assert p[len(p) // 2] == pytest.approx(1.0)
    spec = np.abs(np.fft.rfft(p, 1 << 16))
    f = np.fft.rfftfreq(1 << 16, 1 / fs)
    half = f[spec >= 0.5 * spec.max()]
    assert f[np.argmax(spec)] == pytest.approx(f0, rel=2e-3)
    assert (half.max() - half.min()) / f0 == pytest.approx(bw, rel=5e-3)


def test_time_axis():
    t = time_axis(5, 10e6, 2e-6)
    assert np.allclose(t, 2e-6 + np.arange(5) * 1e-7)


def test_attenuated_pulse_matches_fft_filter():
    """The closed-form attenuated pulse equals the FFT application of exp(-a L f^2)."""
    f0, bw, fs, a, L = 8e6, 0.6, 400e6, 2e-13, 0.3       # strong loss: beta - 1 = 0.28
    n = 1 << 14
    t = (np.arange(n) - n // 2) / fs
    st = pulse_sigma_t(f0, bw)
    p = np.exp(-0.5 * (t / st) ** 2) * np.cos(2 * np.pi * f0 * t)
    f = np.fft.fftfreq(n, 1 / fs)
    ref = np.real(np.fft.ifft(np.fft.fft(np.fft.ifftshift(p)) * np.exp(-a * L * f**2)))
    ref = np.fft.fftshift(ref)
    amp, fc, st2 = attenuated_pulse(f0, bw, a, L)
    model = amp * np.exp(-0.5 * (t / st2) ** 2) * np.cos(2 * np.pi * fc * t)
    assert np.max(np.abs(model - ref)) < 2e-3 * np.max(np.abs(ref))
    assert fc < f0 and st2 > st


@pytest.mark.parametrize("fs_over_f0, n_sigma", [(2.05, 4.0), (10.0, 4.0), (100.0, 12.0)])
def test_kernel_recurrence_equals_direct_formula(fs_over_f0, n_sigma):
    """The kernel's recurrence reproduces exp(-t^2/2s^2) cos(2 pi f0 t) sample by sample
    (float32 output), within +- n_sigma and exactly zero outside."""
    f0, z = 4e6, 0.03
    fs = fs_over_f0 * f0
    one = LinearArray(1, 1e-3, f0, element_width=1e-3)
    n = int(3 * 2 * z / C * fs)
    d = full_matrix(one, [[z, 0, 0]], window=ReceiveWindow(C, fs, n), medium=NO_ATT, directivity=False,
                    spreading=False, n_sigma=n_sigma)[0, 0]
    tt = time_axis(n, fs) - 2 * z / C
    st = pulse_sigma_t(f0, 0.6)
    ref = np.where(np.abs(tt) <= n_sigma * st,
                   np.exp(-0.5 * (tt / st) ** 2) * np.cos(2 * np.pi * f0 * tt), 0.0)
    assert np.max(np.abs(d - ref)) < 1e-6


# -- point scatterers ------------------------------------------------------------------

def test_arrival_time_matches_geometry(arr7):
    fs = 40e6
    rng = np.random.default_rng(3)
    pt = np.array([[0.035, 0.004, 0.0]])
    d = full_matrix(arr7, pt, window=ReceiveWindow(C, fs, 2400, 2e-6), medium=Medium(C))
    r = np.linalg.norm(arr7.positions - pt, axis=1)
    for i, j in [(0, 0), (0, 6), (3, 5), tuple(rng.integers(0, 7, 2))]:
        t_est, _ = envelope_peak_time(d[i, j], fs, t0=2e-6)
        assert abs(t_est - (r[i] + r[j]) / C) < 1.0 / (10 * fs)


def test_reciprocity(arr7):
    rng = np.random.default_rng(0)
    pts = np.column_stack([rng.uniform(0.01, 0.05, 20), rng.uniform(-0.01, 0.01, 20), np.zeros(20)])
    d = full_matrix(arr7, pts, rng.uniform(0.2, 1.0, 20), window=ReceiveWindow(C, 40e6, 3000))
    assert np.abs(d).max() > 0
    assert np.array_equal(d, d.transpose(1, 0, 2))


def test_spreading_law():
    one = LinearArray(1, 1e-3, 4e6, element_width=1e-3)
    fs = 40e6
    peaks = []
    for z in (0.02, 0.05):
        d = full_matrix(one, [[z, 0, 0]], window=ReceiveWindow(C, fs, 3000), medium=NO_ATT)
        peaks.append(envelope_peak_time(d[0, 0], fs)[1])
    assert peaks[0] / peaks[1] == pytest.approx((0.05 / 0.02) ** 2, rel=2e-3)
    d = full_matrix(one, [[0.02, 0, 0]], window=ReceiveWindow(C, fs, 3000), medium=NO_ATT, spreading=False)
    assert envelope_peak_time(d[0, 0], fs)[1] == pytest.approx(1.0, rel=2e-3)


def test_attenuation_factor():
    one = LinearArray(1, 1e-3, 8e6, element_width=1e-3, bandwidth=0.6)
    fs, z = 80e6, 0.08
    med = Medium(C, alpha_coeff=1e-13)
    a = full_matrix(one, [[z, 0, 0]], window=ReceiveWindow(C, fs, 9000), medium=med, spreading=False)
    b = full_matrix(one, [[z, 0, 0]], window=ReceiveWindow(C, fs, 9000), medium=NO_ATT, spreading=False)
    L, sf = 2 * z, 0.6 * 8e6 / (2 * math.sqrt(2 * math.log(2)))
    beta = 1 + 2 * 1e-13 * L * sf**2
    expect = math.exp(-1e-13 * L * 8e6**2 / beta) / math.sqrt(beta)
    ratio = envelope_peak_time(a[0, 0], fs)[1] / envelope_peak_time(b[0, 0], fs)[1]
    assert ratio == pytest.approx(expect, rel=2e-3)
    # other power law: amplitude factor exp(-alpha(f0) L), pulse shape unchanged
    med1 = Medium(C, alpha_coeff=2e-7, alpha_power=1.0)
    c1 = full_matrix(one, [[z, 0, 0]], window=ReceiveWindow(C, fs, 9000), medium=med1, spreading=False)
    assert np.allclose(c1, b * math.exp(-2e-7 * 8e6 * L), atol=1e-6)


def test_directivity_ratio():
    w, f0 = 1.0e-3, 4e6
    one = LinearArray(1, 1e-3, f0, element_width=w)
    fs, r = 40e6, 0.03
    lam = C / f0
    peaks = {}
    for th in (0.0, 0.3):
        pt = [[r * math.cos(th), r * math.sin(th), 0.0]]
        d = full_matrix(one, pt, window=ReceiveWindow(C, fs, 2000), medium=NO_ATT)
        peaks[th] = envelope_peak_time(d[0, 0], fs)[1]
    x = w * math.sin(0.3) / lam
    dth = math.sin(math.pi * x) / (math.pi * x) * math.cos(0.3)
    assert peaks[0.3] / peaks[0.0] == pytest.approx(dth**2, rel=2e-3)
    # behind the face: no echo
    d = full_matrix(one, [[-0.03, 0, 0]], window=ReceiveWindow(C, fs, 2000))
    assert not np.any(d)


def test_dual_plane_uses_14_elements():
    s = load_probe("rhinous-dual-4mhz")
    pt = np.array([[0.03, 0.002, -0.006]])
    d = full_matrix(s, pt, window=ReceiveWindow(C, 40e6, 2000))
    assert d.shape == (14, 14, 2000)
    r = np.linalg.norm(s.positions - pt, axis=1)
    t_est, _ = envelope_peak_time(d[2, 10], 40e6)
    assert abs(t_est - (r[2] + r[10]) / C) < 1 / (10 * 40e6)
    # amplitudes: each sub-array's own directivity (upper along Y, lower along Z)
    d = full_matrix(s, pt, window=ReceiveWindow(C, 40e6, 2000), medium=NO_ATT)
    D = np.concatenate([s.upper.directivity(pt[0], C), s.lower.directivity(pt[0], C)])
    for i, j in [(2, 10), (9, 13), (0, 6)]:
        peak = envelope_peak_time(d[i, j], 40e6)[1]
        assert peak == pytest.approx(D[i] * D[j] / (r[i] * r[j]), rel=3e-3)


def test_snr_realised(arr7):
    pts = [[0.03, 0.0, 0.0], [0.04, 0.003, 0.0]]
    clean = full_matrix(arr7, pts, window=ReceiveWindow(C, 40e6, 3000))
    noisy = full_matrix(arr7, pts, window=ReceiveWindow(C, 40e6, 3000), snr_db=12.0, rng=7)
    again = full_matrix(arr7, pts, window=ReceiveWindow(C, 40e6, 3000), snr_db=12.0, rng=7)
    assert np.array_equal(noisy, again)
    noise = noisy.astype(np.float64) - clean
    snr = 20 * math.log10(signal_level(clean) / noise.std())
    assert abs(snr - 12.0) < 0.5
    with pytest.raises(DataError):
        add_noise(np.zeros((3, 100)), 10.0)


# -- delay-law shots -------------------------------------------------------------------

def test_transmit_superposition(arr7):
    """A delayed shot equals sum_i apod_i * FMC[i, j](t - d_i) (each row simulated with t0 - d_i)."""
    rng = np.random.default_rng(1)
    pts = np.column_stack([rng.uniform(0.02, 0.04, 5), rng.uniform(-5e-3, 5e-3, 5), np.zeros(5)])
    amps = rng.uniform(0.5, 1.5, 5)
    delays = rng.uniform(0.0, 1.3e-6, 7)
    apod = rng.uniform(0.2, 1.0, 7)
    fs, ns, t0 = 40e6, 2500, 1e-6
    shot = transmit(arr7, delays, pts, amps, window=ReceiveWindow(C, fs, ns, t0), apodization=apod)
    ref = np.zeros((7, ns))
    for i in range(7):
        ref += apod[i] * full_matrix(arr7, pts, amps, window=ReceiveWindow(C, fs, ns, t0 - delays[i]))[i]
    assert shot.shape == (7, ns)
    assert np.max(np.abs(shot - ref)) < 1e-5 * np.max(np.abs(ref))


def test_transmit_batched_equals_loop(arr7):
    rng = np.random.default_rng(2)
    n_shots = 4
    pts = np.column_stack([rng.uniform(0.02, 0.04, 30), rng.uniform(-5e-3, 5e-3, 30),
                           np.zeros(30)])
    moving = pts[None] + np.arange(n_shots)[:, None, None] * np.array([1e-5, 2e-6, 0.0])
    delays = rng.uniform(0.0, 1e-6, (n_shots, 7))
    out = transmit(arr7, delays, moving, window=ReceiveWindow(C, 40e6, 2200))
    assert out.shape == (n_shots, 7, 2200)
    for s in range(n_shots):
        one = transmit(arr7, delays[s], moving[s], window=ReceiveWindow(C, 40e6, 2200))
        assert np.array_equal(out[s], one)
    # shared delays over per-shot scatterers
    out2 = transmit(arr7, delays[0], moving, window=ReceiveWindow(C, 40e6, 2200))
    assert np.array_equal(out2[0], out[0])
    # read-only / broadcast inputs reuse the compiled kernels (no second JIT signature)
    ro = moving.copy()
    ro.setflags(write=False)
    transmit(arr7, np.broadcast_to(delays[0], (n_shots, 7)), ro, window=ReceiveWindow(C, 40e6, 100))
    full_matrix(arr7, ro[0], window=ReceiveWindow(C, 40e6, 100))
    from ultrasound.simulate import _kernels
    assert len(_kernels.shots_kernel.signatures) == 1
    assert len(_kernels.fmc_kernel.signatures) == 1


# -- bad input -------------------------------------------------------------------------

@pytest.mark.parametrize("kw, exc", [
    (dict(fs=8e6), ParameterError),          # fs <= 2 f0
    (dict(fs=7e6), ParameterError),
    (dict(n_samples=0), ParameterError),
    (dict(n_samples=2.5), ParameterError),
    (dict(c=-1.0), ParameterError),
    (dict(t0=float("nan")), ParameterError),
    (dict(snr_db=float("inf")), ParameterError),
    (dict(medium=Medium(1500.0)), ParameterError),   # disagrees with c
])
def test_bad_parameters(arr7, kw, exc):
    win = dict(c=C, fs=40e6, n_samples=100)
    win.update({k: v for k, v in kw.items() if k in ("c", "fs", "n_samples", "t0")})
    rest = {k: v for k, v in kw.items() if k not in win}
    with pytest.raises(exc) as info:
        full_matrix(arr7, [[0.03, 0, 0]], window=ReceiveWindow(**win), **rest)
    assert isinstance(info.value, RhinousError)


def test_receive_window_is_the_one_way_to_give_the_sampling(arr7):
    w = ReceiveWindow(np.float32(1480.0), 40e6, np.int64(100), t0=np.float64(1e-6))
    assert (w.c, w.n_samples, w.t0) == (1480.0, 100, 1e-6) and type(w.n_samples) is int
    with pytest.raises(ParameterError, match="c = 50.0 m/s is outside the allowed range \\[100, 10000\\]"):
        ReceiveWindow(50.0, 40e6, 100)
    with pytest.raises(ParameterError, match="window must be a ReceiveWindow"):
        full_matrix(arr7, [[0.03, 0, 0]], window=(C, 40e6, 100))
    with pytest.raises(ParameterError, match="window must be a ReceiveWindow"):
        transmit(arr7, np.zeros(7), [[0.03, 0, 0]], window=dict(c=C, fs=40e6, n_samples=100))
    with pytest.raises(TypeError):                       # no second, keyword way
        full_matrix(arr7, [[0.03, 0, 0]], c=C, fs=40e6, n_samples=100)


def test_nyquist_message_names_numbers(arr7):
    with pytest.raises(ParameterError, match="fs = 8e\\+06 Hz.*2 \\* f0 = 8e\\+06"):
        full_matrix(arr7, [[0.03, 0, 0]], window=ReceiveWindow(C, 8e6, 100))


def test_bad_shapes_and_data(arr7):
    kw = dict(window=ReceiveWindow(C, 40e6, 100))
    with pytest.raises(ShapeError):
        full_matrix(arr7, [[0.03, 0]], **kw)
    with pytest.raises(ShapeError):
        full_matrix(arr7, np.zeros((2, 3, 3)) + 0.03, **kw)
    with pytest.raises(ShapeError):
        full_matrix(arr7, [[0.03, 0, 0]], [1.0, 2.0], **kw)
    with pytest.raises(DataError):
        full_matrix(arr7, [[np.nan, 0, 0]], **kw)
    with pytest.raises(DataError):
        full_matrix(arr7, [[0.03, 0, 0]], [np.inf], **kw)
    with pytest.raises(GeometryError):
        full_matrix(arr7, [arr7.positions[0]], **kw)
    with pytest.raises(GeometryError):
        full_matrix("probe", [[0.03, 0, 0]], **kw)
    with pytest.raises(ShapeError):
        transmit(arr7, np.zeros(6), [[0.03, 0, 0]], **kw)
    with pytest.raises(DataError):
        transmit(arr7, np.full(7, np.nan), [[0.03, 0, 0]], **kw)
    with pytest.raises(ShapeError):
        transmit(arr7, np.zeros((3, 7)), np.zeros((4, 1, 3)) + 0.03, **kw)
    with pytest.raises(ShapeError):
        transmit(arr7, np.zeros(7), [[0.03, 0, 0]], apodization=np.ones(5), **kw)
    with pytest.raises(ParameterError):
        tone_burst(4e6, 0.6, 8e6)


# -- ensemble records (ultrasound.simulate.flow) ----------------------------------------

def test_pulse_train_times_and_refusals():
    assert PulseTrain(5, prf=2e3).times.tolist() == [0.0, 5e-4, 1e-3, 1.5e-3, 2e-3]
    st = PulseTrain(5, stagger=(1e-3, 1.5e-3)).times
    assert np.allclose(np.diff(st), [1e-3, 1.5e-3, 1e-3, 1.5e-3], rtol=0, atol=1e-15)
    bad = [(dict(n_pulses=0, prf=1e3), "n_pulses = 0 must be an integer >= 1"),
           (dict(n_pulses=4.5, prf=1e3), "n_pulses = 4.5"),
           (dict(n_pulses=4), "give exactly one of prf .* or stagger"),
           (dict(n_pulses=4, prf=1e3, stagger=(1e-3, 2e-3)), "give exactly one of prf"),
           (dict(n_pulses=4, prf=-1e3), "prf = -1000.0 Hz"),
           (dict(n_pulses=4, stagger=(1e-3,)), "stagger = \\(0.001,\\) must be two intervals"),
           (dict(n_pulses=4, stagger=(1e-3, 0.0)), "T2 = 0.0 s")]
    for kw, msg in bad:
        with pytest.raises(ParameterError, match=msg):
            PulseTrain(**kw)


def test_seeding_counts_and_refusals():
    box = ([0.0, -0.01, 0.002], [0.02, 0.01, 0.0045])             # 20 x 20 x 2.5 mm = 1e-6 m^3
    assert Seeding(box, density=3.2e9).count == 3200
    assert Seeding(box, n_particles=40.0).count == 40
    assert Seeding(box, density=3.2e9).volume == pytest.approx(1e-6, rel=1e-12)
    bad = [(dict(region=([0.0, 0.0, 0.0], [0.01, 0.0, 0.01]), density=1e9), ParameterError,
            "the max corner must exceed the min corner"),
           (dict(region=([0.0, 0.0], [0.01, 0.01]), density=1e9), ShapeError, "region must be"),
           (dict(region=box), ParameterError, "give exactly one of density .* or n_particles"),
           (dict(region=box, density=1e9, n_particles=10), ParameterError, "give exactly one"),
           (dict(region=box, density=-1.0), ParameterError, "density = -1.0 1/m\\^3"),
           (dict(region=box, n_particles=2.5), ParameterError, "n_particles = 2.5 must be an integer >= 1"),
           (dict(region=box, density=1e8, max_particles=50), ParameterError,
            "the seeding gives 100 particles; allowed 1..50"),
           (dict(region=box, density=1e14), ParameterError, "gives 100000000 particles; allowed 1..200000")]
    for kw, err, msg in bad:
        with pytest.raises(err, match=msg):
            Seeding(**kw)


def test_firing_laws_and_refusals(arr7):
    from ultrasound.steering import delay_law
    d, a = Firing(theta=0.2, focus_range=0.03).transmit_law(arr7, C)
    assert np.array_equal(d, delay_law(arr7, c=C, theta=0.2, focus_range=0.03, allow_grating_lobes=True))
    assert np.array_equal(a, np.ones(7))
    d, a = Firing(element=6).transmit_law(arr7, C)
    assert not d.any() and a.tolist() == [0, 0, 0, 0, 0, 0, 1]
    w = np.hanning(9)[1:-1]
    assert np.array_equal(Firing(apodization=w).transmit_law(arr7, C)[1], w)
    for kw, err, msg in [(dict(element=2, focus_range=0.03), ParameterError, "drop element"),
                         (dict(element=2, apodization=w), ParameterError, "drop element"),
                         (dict(element=-1), ParameterError, "element = -1 must be an integer >= 0"),
                         (dict(theta=2.0), ParameterError, "theta = 2.0 rad is outside"),
                         (dict(focus_range=0.0), ParameterError, "focus_range = 0.0 m"),
                         (dict(apodization=np.zeros(7)), ShapeError, "not all zero")]:
        with pytest.raises(err, match=msg):
            Firing(**kw)
    with pytest.raises(ParameterError, match="element = 7 must be an integer in \\[0, 6\\]"):
        Firing(element=7).transmit_law(arr7, C)
    with pytest.raises(ShapeError, match="must be 7 weights"):
        Firing(apodization=np.ones(5)).transmit_law(arr7, C)


def test_ensemble_is_transmit_of_its_particles_with_the_firing_law(arr7):
    """One pulse of a still cloud: the ensemble's RF is :func:`transmit` of its particles (scattering
    strengths drawn after the seeding from the same generator) with the firing's law."""
    win = ReceiveWindow(C, 16e6, 1400, 5e-6)
    box = ([0.02, -0.01, -0.001], [0.04, 0.01, 0.001])
    for firing in (Firing(element=3), Firing(theta=-0.1, focus_range=0.03, apodization=np.hanning(9)[1:-1])):
        ens = ensemble(arr7, Uniform((0.0, 0.0, 0.0)), window=win, pulses=PulseTrain(1, prf=1e3),
                       seeding=Seeding(box, n_particles=25), firing=firing, rng=4)
        gen = np.random.default_rng(4)
        gen.random((4 * 25 + 64, 3))                                        # the seeding draw
        amps = 0.5 + gen.random(25)
        delays, apod = firing.transmit_law(arr7, C)
        ref = transmit(arr7, delays, ens.particles, amps, window=win, apodization=apod, spreading=False)
        assert np.array_equal(ens.rf[0], ref) and np.abs(ref).max() > 0
        assert np.array_equal(ens.delays, delays) and np.array_equal(ens.apodization, apod)
    for name, kw in (("window", dict(window=(C, 16e6, 1400))), ("pulses", dict(pulses=8)),
                     ("seeding", dict(seeding=box)), ("firing", dict(firing=0.1))):
        args = dict(window=win, pulses=PulseTrain(1, prf=1e3), seeding=Seeding(box, n_particles=5))
        args.update(kw)
        with pytest.raises(ParameterError, match=f"{name} must be a"):
            ensemble(arr7, Uniform((0.0, 0.0, 0.0)), **args)


# -- surfaces --------------------------------------------------------------------------

def _plate_echo(array, tilt, z=0.02, spacing_frac=0.5, roughness=math.inf, directivity=True):
    lam = C / array.f0
    v, f = plane_mesh((z, 0, 0), (-math.cos(tilt), math.sin(tilt), 0.0), (0.012, 0.012))
    s = mesh_scatterers(v, f, spacing=lam * spacing_frac, reflection=1.0, roughness=roughness,
                        diffuse=0.0)
    t0 = 2 * z / C - 10e-6
    return full_matrix(array, s, window=ReceiveWindow(C, 40e6, 1000, t0), medium=NO_ATT, directivity=directivity), s


def test_flat_plate_image_source_amplitude():
    """Kirchhoff sum over a smooth plate at normal incidence = image-source echo R p(t - 2z/c) / (2z)."""
    one = LinearArray(1, 1e-3, 4e6, element_width=1e-3)
    z = 0.02
    for spacing_frac in (0.25, 0.5):
        d, _ = _plate_echo(one, 0.0, z, spacing_frac, directivity=False)
        t, peak = envelope_peak_time(d[0, 0], 40e6, t0=2 * z / C - 10e-6)
        assert peak * 2 * z == pytest.approx(1.0, abs=5e-3)
        assert abs(t - 2 * z / C) < 1 / (10 * 40e6)
        # waveform and polarity: R p(t - 2z/c) / (2z) within the specular echo (edge waves come later)
        tt = time_axis(1000, 40e6, 2 * z / C - 10e-6) - 2 * z / C
        win = np.abs(tt) < 0.7e-6
        ref = np.exp(-0.5 * (tt / pulse_sigma_t(4e6, 0.6)) ** 2) * np.cos(2 * np.pi * 4e6 * tt) / (2 * z)
        assert np.max(np.abs(d[0, 0] - ref)[win]) < 5e-3 * ref.max()


def test_flat_plate_tilt_weakens_echo(arr7):
    d0, _ = _plate_echo(arr7, 0.0)
    d1, _ = _plate_echo(arr7, math.radians(20))
    d2, _ = _plate_echo(arr7, math.radians(20), roughness=0.15)
    p0 = np.abs(hilbert(d0[3, 3])).max()
    p1 = np.abs(hilbert(d1[3, 3])).max()
    p2 = np.abs(hilbert(d2[3, 3])).max()
    assert p0 * 0.04 == pytest.approx(0.997, abs=0.01)   # R / (2 z) with directivity ~1
    assert p1 < 0.05 * p0
    assert p2 < p1
    assert np.array_equal(d1, d1.transpose(1, 0, 2))


def test_facet_lobe_and_back_face():
    """One facet seen by one element: amplitude ratio = cos(psi) * lobe(psi); back face gives 0."""
    one = LinearArray(1, 1e-3, 4e6, element_width=1e-3)
    z, sig, fd = 0.03, 0.3, 0.1
    peaks = {}
    for psi in (0.0, 0.4):
        s = SurfaceScatterers([[z, 0.0, 0.0]], [[-math.cos(psi), math.sin(psi), 0.0]], [1e-8],
                              reflection=0.5, roughness=sig, diffuse=fd)
        d = full_matrix(one, s, window=ReceiveWindow(C, 40e6, 2000), medium=NO_ATT)
        peaks[psi] = envelope_peak_time(d[0, 0], 40e6)[1]
    lobe = (1 - fd) * math.exp(-0.4**2 / (2 * sig**2)) + fd * math.cos(0.4)
    assert peaks[0.4] / peaks[0.0] == pytest.approx(math.cos(0.4) * lobe, rel=2e-3)
    # normal incidence amplitude: R dA / (2 pi c) * |d/dt p| peak / z^2, |dp/dt|max ~ 2 pi f_eff
    back = SurfaceScatterers([[z, 0.0, 0.0]], [[1.0, 0.0, 0.0]], [1e-8], reflection=0.5)
    assert not np.any(full_matrix(one, back, window=ReceiveWindow(C, 40e6, 2000)))


def test_surface_transmit_superposition(arr7):
    v, f = plane_mesh((0.025, 0.001, 0), (-1, 0.2, 0), (0.006, 0.006))
    s = mesh_scatterers(v, f, spacing=C / 4e6 / 2)
    delays = np.linspace(0, 0.6e-6, 7)
    shot = transmit(arr7, delays, s, window=ReceiveWindow(C, 40e6, 1500, 25e-6))
    ref = sum(full_matrix(arr7, s, window=ReceiveWindow(C, 40e6, 1500, 25e-6 - delays[i]))[i]
              for i in range(7))
    assert np.abs(ref).max() > 0
    assert np.max(np.abs(shot - ref)) < 1e-5 * np.max(np.abs(ref))


def test_mesh_scatterers_sampling():
    v, f = plane_mesh((0.03, 0, 0), (-1, 0, 0), (0.01, 0.004))
    s = mesh_scatterers(v, f, spacing=0.5e-3)
    assert s.total_area == pytest.approx(0.01 * 0.004, rel=1e-12)
    assert np.allclose(s.normals, [-1, 0, 0])
    assert np.allclose(s.positions[:, 0], 0.03)
    assert np.all(np.abs(s.positions[:, 1]) <= 0.005) and np.all(np.abs(s.positions[:, 2]) <= 0.002)
    # sample density: about one per spacing^2 / 2 (triangular lattice of the longest edge)
    nn = np.sort(np.linalg.norm(s.positions[:, None, :] - s.positions[None, :, :], axis=-1), axis=1)[:, 1]
    assert nn.max() < 0.5e-3
    s2 = mesh_scatterers(v, f, spacing=0.5e-3)
    assert np.array_equal(s.positions, s2.positions)
    assert s.reflection == pytest.approx((20e6 - 1.48e6) / (20e6 + 1.48e6))
    culled = mesh_scatterers(v, f, spacing=0.5e-3, visible_from=[[0.0, 0.0, 0.0]])
    assert len(culled) == len(s)
    with pytest.raises(GeometryError):
        mesh_scatterers(v, f, spacing=0.5e-3, visible_from=[[0.06, 0.0, 0.0]])
    with pytest.raises(ParameterError):
        mesh_scatterers(v, f, spacing=0.0)
    with pytest.raises(ShapeError):
        mesh_scatterers(v, [[0, 1, 7]], spacing=1e-3)
    with pytest.raises(ParameterError):
        mesh_scatterers(v, f, spacing=1e-6, max_samples=1000)
    with pytest.raises(ParameterError):
        full_matrix(LinearArray(7, 2.5e-3, 4e6), s, [1.0], window=ReceiveWindow(C, 40e6, 10))


def test_debris_slug_closed_and_deterministic():
    v, f = debris_slug(position=(0.07, 0.0, 0.0), seed=4)
    v2, f2 = debris_slug(position=(0.07, 0.0, 0.0), seed=4)
    v3, _ = debris_slug(position=(0.07, 0.0, 0.0), seed=5)
    assert np.array_equal(v, v2) and np.array_equal(f, f2) and not np.allclose(v, v3)
    # closed, consistently wound 2-manifold: every directed edge once, its reverse once
    edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    fwd = {tuple(e) for e in edges}
    assert len(fwd) == len(edges) and all((b, a) in fwd for a, b in fwd)
    # outward: divergence theorem volume > 0 and near the ellipsoid's 4/3 pi abc
    c = v.mean(axis=0)
    vol = np.einsum("ij,ij->i", v[f[:, 0]] - c, np.cross(v[f[:, 1]] - c, v[f[:, 2]] - c)).sum() / 6
    assert vol == pytest.approx(4 / 3 * math.pi * 0.05 * 0.02 * 0.015, rel=0.15)
    ext = v.max(axis=0) - v.min(axis=0)
    assert ext[0] == pytest.approx(0.10, rel=0.15) and ext[1] == pytest.approx(0.04, rel=0.3)
    assert np.allclose(c, (0.07, 0, 0), atol=3e-3)
    smooth, _ = debris_slug(roughness=0.0)
    r = ((smooth - (0.08, 0, 0)) / (0.05, 0.02, 0.015)) ** 2
    assert np.allclose(r.sum(axis=1), 1.0)
    with pytest.raises(ParameterError):
        debris_slug(roughness=0.1)
    with pytest.raises(ParameterError):
        debris_slug(size=(0.1, -0.04, 0.03))


def test_debris_echo_starts_at_nearest_surface():
    """Rugged slug below the sensor: the first strong monostatic echo comes from the nearest facet."""
    one = LinearArray(1, 1e-3, 2e6, element_width=1e-3, bandwidth=0.6)
    lam = C / 2e6
    v, f = debris_slug(size=(0.04, 0.03, 0.02), position=(0.045, 0.0, 0.0), roughness=1e-3,
                       correlation=6e-3, n_lon=48, n_lat=24, seed=2)
    s = mesh_scatterers(v, f, spacing=lam / 2, visible_from=one.positions, roughness=0.5)
    fs = 20e6
    d = full_matrix(one, s, window=ReceiveWindow(C, fs, 1200, 30e-6), medium=NO_ATT)
    env = np.abs(hilbert(d[0, 0].astype(np.float64)))
    first = np.argmax(env > 0.3 * env.max())
    r_min = np.min(np.linalg.norm(s.positions - one.positions[0], axis=1))
    t_first = 30e-6 + first / fs
    sig_t = pulse_sigma_t(2e6, 0.6)
    assert -3 * sig_t < t_first - 2 * r_min / C < 2 * lam / C


# -- random geometries -----------------------------------------------------------------


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(x=st.floats(0.008, 0.06), y=st.floats(-0.01, 0.01), z=st.floats(-0.004, 0.004),
       i=st.integers(0, 6), j=st.integers(0, 6), t0=st.floats(0.0, 5e-6))
def test_random_point_arrival_and_amplitude(arr7, x, y, z, i, j, t0):
    fs = 40e6
    pt = np.array([[x, y, z]])
    r = np.linalg.norm(arr7.positions - pt, axis=1)
    d = full_matrix(arr7, pt, window=ReceiveWindow(C, fs, int((2 * r.max() / C - t0) * fs) + 200, t0), medium=NO_ATT)
    assert np.array_equal(d[i, j], d[j, i])
    D = arr7.directivity(pt[0], C)
    assume(abs(D[i] * D[j]) > 1e-3)          # not in a directivity null
    t_est, peak = envelope_peak_time(d[i, j], fs, t0=t0)
    assert abs(t_est - (r[i] + r[j]) / C) < 1 / (10 * fs)
    assert peak == pytest.approx(abs(D[i] * D[j]) / (r[i] * r[j]), rel=3e-3)
    assert np.sign(d[i, j, np.argmax(np.abs(d[i, j]))]) == np.sign(D[i] * D[j])


def test_focused_shot_adds_coherently(arr7):
    """Focusing delays (lead's steering.focusing_delays) make all transmit echoes arrive together:
    the receive-j peak is the coherent sum  sum_i D_i D_j / (r_i r_j)  at t = (max r + r_j) / c."""
    from ultrasound.steering import focusing_delays
    fs = 40e6
    focus = np.array([0.03, 0.004, 0.0])
    d = focusing_delays(arr7, focus, c=C)
    shot = transmit(arr7, d, focus[None], window=ReceiveWindow(C, fs, 2400), medium=NO_ATT)
    r = np.linalg.norm(arr7.positions - focus, axis=1)
    D = arr7.directivity(focus, C)
    for j in (0, 3, 6):
        t, peak = envelope_peak_time(shot[j], fs)
        assert abs(t - (r.max() + r[j]) / C) < 1 / (10 * fs)
        assert peak == pytest.approx(np.sum(D * D[j] / (r * r[j])), rel=3e-3)


def test_height_jitter_ament_factor():
    """Random heights h ~ N(0, s^2) along the normal cut the coherent specular echo by exp(-2 k^2 s^2)."""
    f0 = 4e6
    lam, z = C / f0, 0.02
    one = LinearArray(1, 1e-3, f0, element_width=1e-3, bandwidth=0.3)
    v, f = plane_mesh((z, 0, 0), (-1, 0, 0), (0.012, 0.012))
    t0 = 2 * z / C - 10e-6
    amps = []
    for hj in (0.0, lam / 20):
        s = mesh_scatterers(v, f, spacing=lam / 4, reflection=1.0, roughness=math.inf, diffuse=0.0,
                            height_jitter=hj, seed=0)
        d = full_matrix(one, s, window=ReceiveWindow(C, 40e6, 1000, t0), medium=NO_ATT, directivity=False)
        amps.append(np.abs(hilbert(d[0, 0].astype(np.float64)))[400])
    k = 2 * math.pi / lam
    assert amps[1] / amps[0] == pytest.approx(math.exp(-2 * k**2 * (lam / 20) ** 2), rel=0.03)
    with pytest.raises(ParameterError):
        mesh_scatterers(v, f, spacing=lam, height_jitter=-1e-4)
