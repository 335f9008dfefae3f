"""Imaging physics against independent truths (simulator ground truth, diffraction theory,
hand counts) and the project's errors on bad input.

The agreement of the back ends with the numpy reference is in test_imaging_backends.py;
the physics here runs on the default (numba) back end.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from ultrasound.array import LinearArray, load_probe
from ultrasound.errors import (DataError, GeometryError, GratingLobeError, ParameterError,
                               RhinousError, ShapeError)
from ultrasound.imaging import coherence_factor, saft, sector_scan, tfm, to_db
from ultrasound.simulate import ReceiveWindow, debris_slug, full_matrix, mesh_scatterers

C = 1480.0
FS = 40e6


@pytest.fixture(scope="session", autouse=True)
def warm_numba():
    """Load (or compile) the numba builds once per session, outside the timed tests."""
    a = LinearArray(4, 0.3e-3, 5e6)
    d = np.zeros((4, 4, 200), np.float32)
    big = a.plane_grid(np.linspace(-1e-3, 1e-3, 800), np.linspace(1e-3, 2e-3, 400))
    for grid in (a.plane_grid([0.0], [2e-3]), big):
        tfm(d, a, grid, c=C, fs=FS)
        tfm(d, a, grid, c=C, fs=FS, envelope=True, coherence=True)
    full_matrix(a, [[2e-3, 0.0, 0.0]], window=ReceiveWindow(C, FS, 200))


def _probe(name):
    return load_probe("linear-64-5mhz") if name == "64" else load_probe("rhinous-dual-8mhz").upper


def _point(arr, depth, lateral):
    return np.asarray(arr.origin) + depth * np.asarray(arr.normal) + lateral * np.asarray(arr.axis)


def _n_samples(arr, pts, margin=300):
    r = np.linalg.norm(np.atleast_2d(pts)[:, None, :] - arr.positions[None], axis=-1).max()
    return int(2 * r / C * FS) + margin


def _fwhm(profile, x):
    """Full width at half maximum of a single-peaked profile, linear interpolation."""
    p = profile / profile.max()
    i = int(np.argmax(p))
    lo = i
    while lo > 0 and p[lo] >= 0.5:
        lo -= 1
    hi = i
    while hi < p.size - 1 and p[hi] >= 0.5:
        hi += 1
    assert p[lo] < 0.5 and p[hi] < 0.5, "the profile does not fall to -6 dB inside the grid"
    x_lo = np.interp(0.5, [p[lo], p[lo + 1]], [x[lo], x[lo + 1]])
    x_hi = np.interp(0.5, [p[hi], p[hi - 1]], [x[hi], x[hi - 1]])
    return x_hi - x_lo


# -- acceptance: point scatterers ----------------------------------------------------------
# The 7-element sub-array's resolution check runs with the simulator's element directivity
# off: its 0.5 mm elements (2.7 lambda at 8 MHz) have a -6 dB half-angle of about 13 deg,
# less than the 24 deg the aperture's edges subtend at 20 mm, so directivity tapers the
# aperture and widens the beam beyond lambda z / D, which assumes uniform weighting. The
# 64-element array (0.27 mm = 0.9 lambda elements) keeps directivity on.
POINT_CASES = [("64", 20e-3, 1.0e-3, True), ("64", 30e-3, -2.0e-3, True),
               ("7", 20e-3, 0.5e-3, False), ("7", 30e-3, -0.8e-3, False)]


@pytest.mark.parametrize("probe,depth,lateral,directivity", POINT_CASES)
def test_point_scatterer_peak_and_width(probe, depth, lateral, directivity):
    arr = _probe(probe)
    lam = C / arr.f0
    truth = _point(arr, depth, lateral)
    data = full_matrix(arr, truth[None], window=ReceiveWindow(C, FS, _n_samples(arr, truth)), directivity=directivity)
    est = lam * depth / arr.aperture  # diffraction estimate of the -6 dB width
    step = lam / 20
    # grid offset from the truth by a third of a step; +-2 mm laterally, so that the
    # sparse array's grating lobes (z lambda / pitch = 1.2-1.8 mm away) are in the search
    lat = lateral + step / 3 + np.arange(-int(2e-3 / step), int(2e-3 / step) + 1) * step
    dep = depth + step / 3 + np.arange(-30, 31) * step
    img = tfm(data, arr, arr.plane_grid(lat, dep), c=C, fs=FS, envelope=True)
    iz, ix = np.unravel_index(int(np.argmax(img)), img.shape)
    err = np.hypot(lat[ix] - lateral, dep[iz] - depth)
    assert err <= lam / 4, f"peak {err * 1e6:.1f} um from the scatterer, lambda/4 = {lam / 4 * 1e6:.1f} um"
    near = np.abs(lat - lat[ix]) <= 3 * est
    width = _fwhm(img[iz, near], lat[near])
    assert abs(width / est - 1.0) <= 0.25, f"-6 dB width {width * 1e3:.3f} mm vs lambda z / D = {est * 1e3:.3f} mm"


@pytest.mark.parametrize("probe,depth,directivity", [("64", 20e-3, True), ("7", 25e-3, False)])
def test_two_scatterers_twice_the_width_apart_are_resolved(probe, depth, directivity):
    arr = _probe(probe)
    lam = C / arr.f0
    est = lam * depth / arr.aperture
    sep = 2 * est
    pts = np.stack([_point(arr, depth, -sep / 2), _point(arr, depth, sep / 2)])
    data = full_matrix(arr, pts, window=ReceiveWindow(C, FS, _n_samples(arr, pts)), directivity=directivity)
    step = lam / 20
    lat = np.arange(-int(2 * sep / step), int(2 * sep / step) + 1) * step + step / 3
    dep = depth + np.arange(-10, 11) * step
    img = tfm(data, arr, arr.plane_grid(lat, dep), c=C, fs=FS, envelope=True)
    row = img.max(axis=0)  # the best depth for each lateral position
    left = row[lat < 0].max()
    right = row[lat > 0].max()
    assert abs(lat[lat < 0][np.argmax(row[lat < 0])] + sep / 2) <= lam / 4
    assert abs(lat[lat > 0][np.argmax(row[lat > 0])] - sep / 2) <= lam / 4
    mid = row[np.abs(lat) <= step].min()
    assert mid < 0.5 * min(left, right), f"no dip between the scatterers: {mid / min(left, right):.2f} of the peaks"


def test_sector_scan_finds_a_steered_point():
    """A half-wavelength-pitch array: the B-scan peak lies at the scatterer's angle and range."""
    arr = LinearArray(32, 0.148e-3, 5e6)
    lam = C / arr.f0
    theta, r = np.radians(20.0), 12e-3
    truth = np.asarray(arr.origin) + r * np.array([np.cos(theta), np.sin(theta), 0.0])
    data = full_matrix(arr, truth[None], window=ReceiveWindow(C, FS, _n_samples(arr, truth)))
    angles = np.radians(np.arange(0.0, 40.01, 0.25))
    ranges = r + np.arange(-40, 41) * lam / 20
    for focus in (None, r):
        img, pts = sector_scan(data, arr, angles, ranges, c=C, fs=FS, tx_focus=focus, envelope=True)
        ia, ir = np.unravel_index(int(np.argmax(img)), img.shape)
        assert abs(ranges[ir] - r) <= lam / 4
        assert abs(angles[ia] - theta) <= 0.5 * lam / arr.aperture  # half the beam width
        assert np.linalg.norm(pts[ia, ir] - truth) <= lam / 2


def test_coherence_factor_is_one_at_a_focus_and_one_over_n_for_noise():
    arr = LinearArray(16, 0.3e-3, 5e6)
    truth = _point(arr, 10e-3, 0.5e-3)
    data = full_matrix(arr, truth[None], window=ReceiveWindow(C, FS, _n_samples(arr, truth)))
    from ultrasound.signal import analytic
    z = analytic(data)
    cf = coherence_factor(z, arr, truth[None], c=C, fs=FS)
    # all pairs are in phase at the focus; CF = (sum a)^2 / (N sum a^2) for the amplitudes a
    assert cf[0] > 0.95
    rng = np.random.default_rng(0)
    noise = (rng.standard_normal(data.shape) + 1j * rng.standard_normal(data.shape)).astype(np.complex64)
    grid = arr.plane_grid(np.linspace(-3e-3, 3e-3, 20), np.linspace(5e-3, 12e-3, 20))
    cf_noise = coherence_factor(noise, arr, grid, c=C, fs=FS)
    n = 16 * 16
    assert 0.7 / n < cf_noise.mean() < 1.4 / n
    # coherence weighting multiplies the image by the factor
    img = tfm(z, arr, grid, c=C, fs=FS)
    img_cf = tfm(z, arr, grid, c=C, fs=FS, coherence=True)
    assert np.allclose(img_cf, img * coherence_factor(z, arr, grid, c=C, fs=FS), rtol=1e-4, atol=1e-6)


def test_f_number_aperture_counts_the_elements_in_the_cone():
    """On constant data every contributing pair adds 1: the image is the pair count m^2."""
    arr = LinearArray(16, 0.5e-3, 5e6)
    grid = arr.plane_grid(np.linspace(-6e-3, 6e-3, 13), np.linspace(1e-3, 10e-3, 10))
    ones = np.ones((16, 16, 2000), np.float32)
    for f_number in (0.7, 1.5, 3.0):
        img = tfm(ones, arr, grid, c=C, fs=FS, f_number=f_number)
        el = (arr.positions - np.asarray(arr.origin)) @ np.asarray(arr.axis)
        lat = (grid - np.asarray(arr.origin)) @ np.asarray(arr.axis)
        dep = (grid - np.asarray(arr.origin)) @ np.asarray(arr.normal)
        m = (np.abs(lat[..., None] - el) <= dep[..., None] / (2 * f_number)).sum(axis=-1)
        assert np.array_equal(np.rint(img), m ** 2)
        assert np.array_equal(np.rint(saft(ones[0], arr, grid, c=C, fs=FS, f_number=f_number)), m)
    assert np.allclose(tfm(ones, arr, grid, c=C, fs=FS), 256.0)


def test_envelope_is_the_magnitude_of_the_analytic_image():
    arr = LinearArray(8, 0.3e-3, 5e6)
    truth = _point(arr, 8e-3, 0.0)
    data = full_matrix(arr, truth[None], window=ReceiveWindow(C, FS, _n_samples(arr, truth)))
    grid = arr.plane_grid(np.linspace(-2e-3, 2e-3, 30), np.linspace(6e-3, 10e-3, 30))
    from ultrasound.signal import analytic
    env = tfm(data, arr, grid, c=C, fs=FS, envelope=True)
    cplx = tfm(analytic(data), arr, grid, c=C, fs=FS)
    assert cplx.dtype == np.complex64 and env.dtype == np.float32
    assert np.allclose(env, np.abs(cplx), rtol=1e-5, atol=1e-6 * env.max())
    assert np.allclose(tfm(data, arr, grid, c=C, fs=FS), cplx.real, atol=1e-4 * env.max())
    db = to_db(env, 40.0)
    assert db.max() == 0.0 and db.min() >= -40.0


def test_dual_plane_sensor_images_a_3d_point_set():
    """All 14 elements of the sensor focus on a point in 3-D (the cross-shaped aperture)."""
    sensor = load_probe("rhinous-dual-8mhz")
    lam = C / sensor.upper.f0
    truth = np.array([25e-3, 1.0e-3, 2.0e-3])
    from ultrasound.simulate import full_matrix as fm
    data = fm(sensor, truth[None], window=ReceiveWindow(C, FS, 2400), directivity=False)
    step = lam / 8
    ax = np.arange(-12, 13) * step
    grid = truth + np.stack(np.meshgrid(ax, ax, ax, indexing="ij"), axis=-1)
    img = tfm(data, sensor, grid, c=C, fs=FS, envelope=True)
    peak = grid[np.unravel_index(int(np.argmax(img)), img.shape)]
    assert np.linalg.norm(peak - truth) <= lam / 4


# -- acceptance: extended reflectors -------------------------------------------------------
def _plate(center, normal, length, height, cell):
    """A rectangle meshed in square cells (two triangles each), normal ``normal``."""
    n = np.asarray(normal, float) / np.linalg.norm(normal)
    up = np.array([0.0, 0.0, 1.0])
    s = np.cross(up, n)
    s /= np.linalg.norm(s)
    ns, nu = int(round(length / cell)), max(1, int(round(height / cell)))
    a, b = np.meshgrid(np.linspace(-length / 2, length / 2, ns + 1),
                       np.linspace(-height / 2, height / 2, nu + 1), indexing="ij")
    v = np.asarray(center, float)[None] + a.reshape(-1, 1) * s + b.reshape(-1, 1) * up
    idx = np.arange(v.shape[0]).reshape(ns + 1, nu + 1)
    f = []
    for i in range(ns):
        for j in range(nu):
            f += [[idx[i, j], idx[i + 1, j], idx[i + 1, j + 1]], [idx[i, j], idx[i + 1, j + 1], idx[i, j + 1]]]
    f = np.asarray(f, dtype=np.int64)
    cr = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    f[cr @ n < 0] = f[cr @ n < 0][:, ::-1]
    return v, f


@pytest.mark.parametrize("tilt_deg", [0.0, 10.0])
def test_saft_recovers_a_flat_reflectors_line(tilt_deg):
    """64-element array, a 26 mm plate at 20 mm, flat and tilted in the image plane.

    The ridge of the SAFT image (the brightest depth of each column lit above -6 dB) lies on
    the plate's line x = x0 + tan(tilt) y to a small fraction of a wavelength, and a line
    fit to it returns the plate's slope and offset.
    """
    arr = _probe("64")
    lam = C / arr.f0
    t = np.radians(tilt_deg)
    x0 = 20e-3
    v, f = _plate(np.asarray(arr.origin) + [x0, 0, 0], [-np.cos(t), np.sin(t), 0.0], 26e-3, 1.5e-3, 1.5e-3)
    data = full_matrix(arr, mesh_scatterers(v, f, spacing=lam / 2), window=ReceiveWindow(C, FS, 1800))
    lat = np.arange(-arr.aperture / 2, arr.aperture / 2, 0.2e-3)
    dep = np.arange(14e-3, 26e-3, lam / 8)
    img = saft(data, arr, arr.plane_grid(lat, dep), c=C, fs=FS, envelope=True)
    lit = img.max(axis=0) >= 0.5 * img.max()
    assert lit.sum() >= 40  # the reflector is seen over most of the aperture
    ridge = dep[np.argmax(img, axis=0)][lit]
    line = x0 + np.tan(t) * lat[lit]
    assert np.abs(ridge - line).max() <= lam / 4
    slope, offset = np.polyfit(lat[lit], ridge, 1)
    assert abs(slope - np.tan(t)) <= 0.005
    assert abs(offset - x0) <= lam / 8


def test_debris_surface_is_imaged_where_the_mesh_is():
    """A rugged debris slug (1 mm RMS relief) in front of a 32-element, 5 MHz array.

    Every image point above -6 dB, in TFM and SAFT, lies within a wavelength of the mesh's
    section in the image plane. The simulated surface is a 1.2 mm strip of the slug around
    the image plane (the simulator has no elevation directivity, so the strip stands in for
    the element's elevation beam); the truth is the mesh sampled at lambda / 8 within
    lambda / 4 of the plane.
    """
    arr = LinearArray(32, 0.3e-3, 5e6, element_width=0.27e-3)
    lam = C / arr.f0
    o = np.asarray(arr.origin)
    v, f = debris_slug(size=(0.03, 0.024, 0.02), position=o + [0.033, 0.0, 0.0], roughness=1e-3,
                       correlation=6e-3, seed=2)
    cen = v[f].mean(axis=1)
    front = f[(np.abs(cen[:, 2] - o[2]) < 0.6e-3) & (cen[:, 0] < o[0] + 0.033)]
    data = full_matrix(arr, mesh_scatterers(v, front, spacing=lam / 2, visible_from=arr.positions),
                       window=ReceiveWindow(C, FS, 2200))
    truth = mesh_scatterers(v, front, spacing=lam / 8).positions
    tree = cKDTree(truth[np.abs(truth[:, 2] - o[2]) <= lam / 4])
    grid = arr.plane_grid(np.arange(-12e-3, 12e-3, 0.1e-3), np.arange(12e-3, 30e-3, lam / 8))
    for fn in (tfm, saft):
        img = fn(data, arr, grid, c=C, fs=FS, envelope=True)
        bright = grid[img >= 0.5 * img.max()]
        assert len(bright) >= 20
        dist, _ = tree.query(bright)
        assert dist.max() <= lam, f"{fn.__name__}: a bright point is {dist.max() / lam:.2f} lambda off the mesh"


# -- bad input -------------------------------------------------------------------------------
@pytest.fixture()
def small():
    arr = LinearArray(4, 0.3e-3, 5e6)
    return arr, np.zeros((4, 4, 100), np.float32), arr.plane_grid([0.0, 1e-3], [2e-3, 3e-3])


def test_wrong_shapes_raise_shape_error(small):
    arr, data, grid = small
    with pytest.raises(ShapeError, match=r"\(4, 4, n_samples\).*\(3, 4, 100\)"):
        tfm(data[:3], arr, grid, c=C, fs=FS)
    with pytest.raises(ShapeError, match=r"\(4, n_samples\)"):
        saft(data[:, 0, :][:2], arr, grid, c=C, fs=FS)
    with pytest.raises(ShapeError, match=r"\(\.\.\., 3\)"):
        tfm(data, arr, grid[..., :2], c=C, fs=FS)
    with pytest.raises(ShapeError, match="at least 2 samples"):
        tfm(data[..., :1], arr, grid, c=C, fs=FS)
    with pytest.raises(ShapeError, match="angles"):
        sector_scan(data, arr, np.zeros((2, 2)), [2e-3], c=C, fs=FS)


def test_sampling_below_nyquist_raises_parameter_error(small):
    arr, data, grid = small
    with pytest.raises(ParameterError, match=r"fs = 1e\+07 Hz must be > 2 \* f0 = 1e\+07 Hz"):
        tfm(data, arr, grid, c=C, fs=10e6)


def test_bad_scalars_raise_parameter_error(small):
    arr, data, grid = small
    with pytest.raises(ParameterError, match=r"c = 50.*\[100, 10000\]"):
        tfm(data, arr, grid, c=50.0, fs=FS)
    with pytest.raises(ParameterError, match="c = nan"):
        tfm(data, arr, grid, c=float("nan"), fs=FS)
    with pytest.raises(ParameterError, match="t0"):
        tfm(data, arr, grid, c=C, fs=FS, t0=float("inf"))
    with pytest.raises(ParameterError, match="f_number = -1"):
        tfm(data, arr, grid, c=C, fs=FS, f_number=-1)
    with pytest.raises(ParameterError, match="steering angle"):
        sector_scan(data, arr, [2.0], [2e-3], c=C, fs=FS)


def test_points_behind_the_array_raise_geometry_error(small):
    arr, data, grid = small
    with pytest.raises(GeometryError, match=r"at depth -0.001 m.*depth > 0"):
        tfm(data, arr, arr.plane_grid([0.0], [2e-3, -1e-3]), c=C, fs=FS)
    with pytest.raises(GeometryError, match="depth 0 m"):
        saft(data[:, 0], arr, arr.plane_grid([0.0], [0.0]), c=C, fs=FS)
    with pytest.raises(GeometryError, match="ranges must be > 0"):
        sector_scan(data, arr, [0.0], [-1e-3, 2e-3], c=C, fs=FS)


def test_nan_or_inf_data_raise_data_error(small):
    arr, data, grid = small
    bad = data.copy()
    bad[1, 2, 3] = np.nan
    with pytest.raises(DataError, match="1 NaN or inf"):
        tfm(bad, arr, grid, c=C, fs=FS)
    with pytest.raises(DataError, match="2 NaN or inf"):
        bad[0, 0, 0] = np.inf
        tfm(bad, arr, grid, c=C, fs=FS)
    # saft of a full matrix uses (and checks) only its diagonal
    with pytest.raises(DataError, match="1 NaN or inf value\\(s\\) out of 400"):
        saft(bad, arr, grid, c=C, fs=FS)


def test_grating_lobe_steering_request_raises(small):
    arr, data, _ = small  # pitch 0.3 mm = 1.01 lambda at 5 MHz: grating lobes at any angle
    with pytest.raises(GratingLobeError, match="allow_grating_lobes"):
        sector_scan(data, arr, np.radians([10.0]), [2e-3], c=C, fs=FS)
    img, _ = sector_scan(data, arr, np.radians([10.0]), [2e-3], c=C, fs=FS, allow_grating_lobes=True)
    assert img.shape == (1, 1)


def test_all_errors_are_rhinous_errors(small):
    arr, data, grid = small
    for call in (lambda: tfm(data, arr, grid, c=C, fs=1.0),
                 lambda: tfm(data, arr, grid, c=C, fs=FS, backend="gpu"),
                 lambda: tfm(data[:1], arr, grid, c=C, fs=FS),
                 lambda: sector_scan(data, arr.positions, [0.0], [1e-3], c=C, fs=FS)):
        with pytest.raises(RhinousError):
            call()
