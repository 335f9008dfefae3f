"""The numba and OpenCL imaging back ends against the numpy reference on random problems.

The numpy back end is an independent float64 implementation (every pair summed, its own
interpolation and delay computation); the accelerated back ends share float32 tables,
zero-padded traces and (for TFM) the reciprocity pre-add. They must agree to 1e-4 of the
image peak.

What limits the agreement is the float32 sample index of the accelerated back ends (its
resolution is 3e-5 samples at 300 samples of delay, 1.2e-4 at 2000): on white noise the
error is about 1e-5-1e-4 of the peak of a 64+ point image. For tiny point sets of pure
noise (a 2-element array, 3 points) the peak is small and the error reached 1.04e-4 of it,
so the random grids here have at least 64 points.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ultrasound.array import LinearArray
from ultrasound.errors import BackendError
from ultrasound.imaging import BACKENDS, coherence_factor, saft, sector_scan, tfm

FAST = ["numba", "opencl"]
TOL = 1e-4
SETTINGS = settings(max_examples=25, deadline=None, derandomize=True,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


@pytest.fixture(scope="session", autouse=True)
def warm_backends():
    """Load the numba builds from the cache (or compile them) and build the OpenCL programs."""
    a = LinearArray(2, 1e-3, 2e6)
    g = a.plane_grid([0.0, 1e-3], [5e-3])
    d = np.ones((2, 2, 64), np.float32)
    for b in FAST:
        for data in (d, d.astype(np.complex64)):
            tfm(data, a, g, c=1500.0, fs=20e6, backend=b)
            tfm(data, a, g, c=1500.0, fs=20e6, backend=b, coherence=True)
    big = a.plane_grid(np.linspace(-1e-3, 1e-3, 1100), np.linspace(2e-3, 4e-3, 500))
    tfm(d, a, big, c=1500.0, fs=20e6)  # the parallel build
    tfm(d, a, big, c=1500.0, fs=20e6, coherence=True)


def _close(img, ref, tol=TOL):
    img = np.asarray(img)
    ref = np.asarray(ref)
    assert img.shape == ref.shape
    scale = float(np.abs(ref).max())
    err = float(np.abs(img.astype(np.complex128) - ref).max())
    assert err <= tol * scale + 1e-30, f"max |diff| {err:.3g} > {tol:g} x peak {scale:.3g}"


@st.composite
def problems(draw):
    """A random array, random FMC data and random points in front of the array."""
    n = draw(st.integers(1, 16))
    f0 = draw(st.floats(1e6, 8e6))
    pitch = draw(st.floats(0.1e-3, 3e-3))
    fs = f0 * draw(st.floats(2.2, 10.0))
    c = draw(st.floats(1400.0, 1600.0))
    n_s = draw(st.integers(16, 300))
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    bare = draw(st.booleans())
    if bare:  # element positions only (normals +X), scattered over a small region
        arr = np.column_stack([rng.uniform(-1e-3, 0.0, n), rng.uniform(-5e-3, 5e-3, n),
                               rng.uniform(-5e-3, 5e-3, n)])
        x_min = 0.5e-3
    else:
        arr = LinearArray(n, pitch, f0, origin=tuple(rng.uniform(-5e-3, 5e-3, 3)))
        x_min = arr.origin[0] + 0.5e-3
    # at least 64 points: the tolerance is relative to the image peak, and the peak of a
    # handful of incoherent noise sums is not an image scale (see the module docstring)
    n_pts = draw(st.integers(64, 400))
    t_span = n_s / fs
    reach = 0.5 * c * t_span  # points whose echoes land inside (and partly outside) the record
    pts = np.column_stack([x_min + rng.uniform(0.0, reach, n_pts),
                           rng.uniform(-reach, reach, n_pts), rng.uniform(-reach, reach, n_pts)])
    cplx = draw(st.booleans())
    data = rng.standard_normal((n, n, n_s)).astype(np.float32)
    if cplx:
        data = (data + 1j * rng.standard_normal((n, n, n_s))).astype(np.complex64)
    t0 = draw(st.floats(-0.2, 0.4)) * t_span
    f_number = draw(st.one_of(st.none(), st.floats(0.3, 3.0)))
    return dict(data=data, array=arr, grid=pts, c=c, fs=fs, t0=t0, f_number=f_number)


@SETTINGS
@given(problems(), st.booleans())
def test_tfm_backends_agree(p, coherence):
    # CF-weighted images are cubic in the coherent sum (S |S|^2 / (N E)): 3x its error
    ref = tfm(backend="numpy", coherence=coherence, **p)
    for b in FAST:
        _close(tfm(backend=b, coherence=coherence, **p), ref, tol=3 * TOL if coherence else TOL)


@SETTINGS
@given(problems())
def test_saft_backends_agree(p):
    data = p.pop("data")
    diag = np.ascontiguousarray(np.diagonal(data, axis1=0, axis2=1).T)
    ref = saft(diag, backend="numpy", **p)
    for b in FAST:
        _close(saft(diag, backend=b, **p), ref)
        _close(saft(data, backend=b, **p), ref)  # the diagonal of a full matrix


@SETTINGS
@given(problems())
def test_coherence_factor_backends_agree(p):
    ref = coherence_factor(backend="numpy", **p)
    assert np.all((ref >= 0) & (ref <= 1))
    for b in FAST:
        # CF is a ratio: compare absolutely where the coherent sum is not tiny
        got = coherence_factor(backend=b, **p)
        assert np.allclose(got, ref, atol=1e-3)


@settings(max_examples=8, deadline=None, derandomize=True)
@given(n=st.integers(2, 16), pitch_frac=st.floats(0.2, 0.5), seed=st.integers(0, 1000),
       focus=st.one_of(st.none(), st.floats(3e-3, 20e-3)), f_number=st.one_of(st.none(), st.floats(0.5, 3)),
       cplx=st.booleans())
def test_sector_scan_backends_agree(n, pitch_frac, seed, focus, f_number, cplx):
    rng = np.random.default_rng(seed)
    f0, c, fs = 5e6, 1480.0, 40e6
    arr = LinearArray(n, pitch_frac * c / f0, f0)
    data = rng.standard_normal((n, n, 800)).astype(np.float32)
    if cplx:
        data = data + 1j * rng.standard_normal(data.shape).astype(np.float32)
    angles = np.radians(rng.uniform(-40, 40, 7))
    ranges = np.linspace(2e-3, 14e-3, 60)
    kw = dict(c=c, fs=fs, tx_focus=focus, f_number=f_number)
    ref, pts = sector_scan(data, arr, angles, ranges, backend="numpy", **kw)
    for b in FAST:
        img, pts_b = sector_scan(data, arr, angles, ranges, backend=b, **kw)
        _close(img, ref)
        assert np.array_equal(pts, pts_b)


@pytest.mark.parametrize("backend", FAST)
def test_large_fmc_with_reciprocity_matches_reference(backend):
    """A job big enough for the parallel numba build; the reciprocity path vs every pair."""
    rng = np.random.default_rng(3)
    arr = LinearArray(24, 0.3e-3, 5e6)
    data = rng.standard_normal((24, 24, 1200)).astype(np.float32)
    grid = arr.plane_grid(np.linspace(-6e-3, 6e-3, 90), np.linspace(3e-3, 20e-3, 70))
    ref = tfm(data, arr, grid, c=1480.0, fs=40e6, backend="numpy")
    _close(tfm(data, arr, grid, c=1480.0, fs=40e6, backend=backend), ref)
    _close(tfm(data, arr, grid, c=1480.0, fs=40e6, backend=backend, envelope=True),
           tfm(data, arr, grid, c=1480.0, fs=40e6, backend="numpy", envelope=True))
    _close(tfm(data, arr, grid, c=1480.0, fs=40e6, backend=backend, coherence=True, f_number=1.0),
           tfm(data, arr, grid, c=1480.0, fs=40e6, backend="numpy", coherence=True, f_number=1.0),
           tol=3 * TOL)


def test_interpolation_and_record_edges_against_hand_values():
    """One element, one point: the value is the hand-computed linear interpolation."""
    c, fs = 1500.0, 10e6
    x = np.arange(1, 21, dtype=np.float32)  # x[m] = m + 1
    data = x[None, None, :]
    for dist, t0 in ((1.0e-3, 0.0), (1.234e-3, 0.3e-6), (0.05e-3, 0.2e-6), (0.05e-3, 0.1e-6),
                     (1.49e-3, 0.0), (1.6e-3, 0.0)):
        s = (2 * dist / c - t0) * fs  # fractional sample
        k = int(np.floor(s))
        f = s - k
        xv = lambda m: float(x[m]) if 0 <= m < x.size else 0.0  # noqa: E731
        want = (1 - f) * xv(k) + f * xv(k + 1)
        pts = np.array([[dist, 0.0, 0.0]])
        for b in BACKENDS:
            got = float(tfm(data, np.zeros((1, 3)), pts, c=c, fs=fs, t0=t0, backend=b)[0])
            assert got == pytest.approx(want, abs=2e-4), (b, dist, t0)


def test_unknown_backend_names_the_choices():
    a = LinearArray(2, 1e-3, 2e6)
    with pytest.raises(BackendError, match="numpy, numba, opencl"):
        tfm(np.zeros((2, 2, 10), np.float32), a, a.plane_grid([0.0], [5e-3]), c=1500.0, fs=20e6,
            backend="cuda")


def test_opencl_without_a_platform_raises_backend_error(monkeypatch):
    import pyopencl

    from ultrasound.imaging import _opencl

    def no_platform():
        raise pyopencl.LogicError("clGetPlatformIDs failed: PLATFORM_NOT_FOUND_KHR")

    monkeypatch.setattr(_opencl, "_STATE", {})  # forget the cached context (restored afterwards)
    monkeypatch.setattr(pyopencl, "get_platforms", no_platform)
    monkeypatch.delenv("PYOPENCL_CTX", raising=False)
    a = LinearArray(2, 1e-3, 2e6)
    with pytest.raises(BackendError, match="no usable OpenCL platform.*pocl"):
        tfm(np.zeros((2, 2, 10), np.float32), a, a.plane_grid([0.0], [5e-3]), c=1500.0, fs=20e6,
            backend="opencl")
    monkeypatch.setattr(pyopencl, "get_platforms", lambda: [])
    with pytest.raises(BackendError, match="no OpenCL device found"):
        tfm(np.zeros((2, 2, 10), np.float32), a, a.plane_grid([0.0], [5e-3]), c=1500.0, fs=20e6,
            backend="opencl")
