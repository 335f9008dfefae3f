"""Delay-and-sum imaging: total focusing (TFM), monostatic SAFT and phased-array sector scans.

All imaging functions take sample arrays with time on the last axis, an array geometry
(:class:`~ultrasound.array.LinearArray`, :class:`~ultrasound.array.DualPlaneArray` or an
``(n, 3)`` array of element positions in m) and image points in the sensor frame (m).
Samples are linearly interpolated in time; samples outside the record contribute 0.

Back ends (``backend=``):

``"numpy"``
    The readable float64 reference; sums every (tx, rx) pair explicitly.
``"numba"`` (default)
    Parallel, pixel-blocked, branch-free float32 kernel with delay tables in samples and
    FMC reciprocity (the traces ``x_ij + x_ji`` are pre-added once, halving the work).
``"opencl"``
    pyopencl; PoCL runs it on the CPU here, a GPU where one is present. The context and
    the compiled programs are cached per process.

The three agree to 1e-4 of the image peak.

Examples
--------
>>> import numpy as np
>>> from ultrasound.array import LinearArray
>>> from ultrasound.imaging import tfm
>>> a = LinearArray(8, 0.5e-3, 5e6)
>>> data = np.zeros((8, 8, 1000), np.float32)
>>> grid = a.plane_grid(np.linspace(-2e-3, 2e-3, 5), np.linspace(5e-3, 10e-3, 4))
>>> tfm(data, a, grid, c=1480.0, fs=40e6, backend="numpy").shape
(4, 5)
"""

from __future__ import annotations

import math

import numpy as np

from ..validate import finite_array, in_range
from ..array import LinearArray
from ..errors import BackendError, GeometryError, ShapeError
from ..limits import check_allocation
from ..signal import analytic, log_compress
from ._common import (aperture_mask, check_data, check_f_number, check_grid, check_in_front,
                      check_scalars, geometry, n_contributing)
from ._job import Job

__all__ = ["tfm", "saft", "sector_scan", "coherence_factor", "to_db", "BACKENDS"]

#: Names accepted by ``backend=``.
BACKENDS = ("numpy", "numba", "opencl")


def _runner(backend):
    if backend == "numba":
        from ._numba import run
    elif backend == "numpy":
        from ._reference import run
    elif backend == "opencl":
        from ._opencl import run
    else:
        raise BackendError(f"backend = {backend!r} is unknown; choose one of {', '.join(BACKENDS)}")
    return run


def _finish(job: Job, runner, shape, *, coherence: bool, envelope: bool, cf_only: bool = False):
    total, energy = runner(job)
    total = np.asarray(total)
    if coherence:
        n = n_contributing(job.mask_tx, job.mask_rx, job.geom.n, job.geom.n, job.n_pix, job.pairs)
        e = np.asarray(energy, dtype=np.float64)
        with np.errstate(divide="ignore", invalid="ignore"):
            cf = np.where((e > 0) & (n > 0), np.abs(total.astype(np.complex128)) ** 2 / (n * e), 0.0)
        cf = np.clip(cf, 0.0, 1.0)
        if cf_only:
            return cf.astype(np.float32).reshape(shape)
        total = total * cf
    out = total.reshape(shape)
    if envelope:
        return np.abs(out).astype(np.float32)
    return out.astype(np.complex64 if out.dtype.kind == "c" else np.float32)


#: Working memory of a beamformer per image point and element (the two aperture masks, depth and
#: lateral offset in float64), and per image point (points, output, contributing pairs), bytes.
_BYTES_PER_PIXEL_ELEMENT = 2 + 2 * 8
_BYTES_PER_PIXEL = 3 * 8 + 8 + 8 + 8


def _setup(data, array, grid, c, fs, t0, f_number, pairs, envelope):
    geom = geometry(array)
    c, fs, t0 = check_scalars(geom, c, fs, t0)
    fn = check_f_number(f_number)
    d = check_data(data, geom.n, pairs)
    g = check_grid(grid)
    n_pix = int(np.prod(g.shape[:-1]))
    check_allocation(n_pix * (geom.n * _BYTES_PER_PIXEL_ELEMENT + _BYTES_PER_PIXEL),
                     f"image working memory ({n_pix} points x {geom.n} elements)")
    pts = np.ascontiguousarray(g.reshape(-1, 3))
    check_in_front(geom, pts)
    if envelope and d.dtype.kind != "c":
        d = analytic(d)
    return geom, c, fs, t0, fn, d, g.shape[:-1], pts


def tfm(data, array, grid, *, c, fs, t0=0.0, backend="numba", f_number=None, coherence=False,
        envelope=False):
    """Total focusing method: delay-and-sum of full-matrix capture data at every point.

    ``image(p) = sum_i sum_j w_i(p) w_j(p) x_ij((|p - e_i| + |p - e_j|) / c - t0)``

    Parameters
    ----------
    data : (n_tx, n_rx, n_samples) array_like
        Full-matrix capture, real RF (float32/float64) or complex analytic signal; time last.
    array : LinearArray, DualPlaneArray or (n, 3) array_like
        The elements (tx and rx are the same n elements). Bare positions get normals +X.
    grid : (..., 3) array_like
        Image points in the sensor frame, m (e.g. ``array.plane_grid(lateral, depth)``).
    c : float
        Speed of sound, m/s, in [100, 10000].
    fs : float
        Sampling rate, Hz; must exceed 2 * array.f0.
    t0 : float, optional
        Time of sample 0 relative to the firing, s.
    backend : {"numba", "numpy", "opencl"}
        Compute back end.
    f_number : float, optional
        Receive and transmit aperture: element e contributes to point p only if
        ``|lateral offset| <= depth / (2 F)`` (boxcar), both measured from the element in
        the array plane along its axis and normal. ``None``: full aperture.
    coherence : bool, optional
        Multiply by the coherence factor over the contributing pairs (see
        :func:`coherence_factor`).
    envelope : bool, optional
        Beamform the analytic signal (:func:`ultrasound.signal.analytic`) and return its
        magnitude.

    Returns
    -------
    image : ndarray, shape ``grid.shape[:-1]``
        float32 for real data, complex64 for complex data, float32 magnitude with
        ``envelope=True``. Units of the data (summed over pairs).

    Raises
    ------
    ShapeError, DataError, ParameterError, GeometryError, BackendError
        Wrong shapes, NaN/inf, fs <= 2 f0 or c out of range, points at or behind the
        array face, unknown back end; a grid whose working memory would exceed the
        allocation limit (:func:`ultrasound.limits.check_allocation`), checked first.

    Examples
    --------
    >>> import numpy as np
    >>> from ultrasound.array import LinearArray
    >>> a = LinearArray(4, 0.5e-3, 5e6)
    >>> grid = a.plane_grid([0.0], [5e-3])
    >>> tfm(np.ones((4, 4, 400), np.float32), a, grid, c=1500.0, fs=40e6).tolist()
    [[16.0]]
    """
    runner = _runner(backend)
    geom, c, fs, t0, fn, d, shape, pts = _setup(data, array, grid, c, fs, t0, f_number, "fmc", envelope)
    mask = aperture_mask(geom, pts, fn)
    job = Job(d, "fmc", geom, pts, c, fs, t0, mask, mask, coherence=bool(coherence))
    return _finish(job, runner, shape, coherence=bool(coherence), envelope=bool(envelope))


def coherence_factor(data, array, grid, *, c, fs, t0=0.0, backend="numba", f_number=None):
    """Coherence factor of full-matrix data at every point (Mallart & Fink 1994).

    ``CF(p) = |sum s|^2 / (N sum |s|^2)`` over the N contributing (tx, rx) pairs, where
    ``s`` are the delayed samples; 1 for a perfectly coherent (focused) point, about 1/N
    for incoherent noise. Pass the analytic signal for a CF free of the RF oscillation.

    Parameters are those of :func:`tfm`.

    Returns
    -------
    cf : float32 ndarray, shape ``grid.shape[:-1]``
        Values in [0, 1] (0 where no sample contributes).

    Examples
    --------
    >>> import numpy as np
    >>> from ultrasound.array import LinearArray
    >>> a = LinearArray(4, 0.5e-3, 5e6)
    >>> cf = coherence_factor(np.ones((4, 4, 400), np.float32), a, a.plane_grid([0.0], [5e-3]),
    ...                       c=1500.0, fs=40e6)
    >>> round(float(cf[0, 0]), 6)
    1.0
    """
    runner = _runner(backend)
    geom, c, fs, t0, fn, d, shape, pts = _setup(data, array, grid, c, fs, t0, f_number, "fmc", False)
    mask = aperture_mask(geom, pts, fn)
    job = Job(d, "fmc", geom, pts, c, fs, t0, mask, mask, coherence=True)
    return _finish(job, runner, shape, coherence=True, envelope=False, cf_only=True)


def saft(data, array, grid, *, c, fs, t0=0.0, backend="numba", f_number=None, coherence=False,
         envelope=False):
    """Monostatic synthetic aperture focusing: delay-and-sum of pulse-echo A-scans.

    ``image(p) = sum_i w_i(p) x_ii(2 |p - e_i| / c - t0)``

    Parameters
    ----------
    data : (n_el, n_samples) or (n_el, n_el, n_samples) array_like
        Pulse-echo A-scans (tx == rx), or a full matrix of which the diagonal is used.
    array, grid, c, fs, t0, backend, f_number, coherence, envelope
        As in :func:`tfm`.

    Returns
    -------
    image : ndarray, shape ``grid.shape[:-1]``

    Examples
    --------
    >>> import numpy as np
    >>> from ultrasound.array import LinearArray
    >>> a = LinearArray(4, 0.5e-3, 5e6)
    >>> saft(np.ones((4, 400), np.float32), a, a.plane_grid([0.0], [5e-3]), c=1500.0,
    ...      fs=40e6).tolist()
    [[4.0]]
    """
    runner = _runner(backend)
    geom = geometry(array)
    arr = np.asarray(data)
    if arr.ndim == 3:
        if arr.shape[0] != geom.n or arr.shape[1] != geom.n:
            raise ShapeError(f"full-matrix data for saft must have shape ({geom.n}, {geom.n}, "
                             f"n_samples), got {arr.shape}")
        arr = np.ascontiguousarray(np.diagonal(arr, axis1=0, axis2=1).T)
    geom, c, fs, t0, fn, d, shape, pts = _setup(arr, array, grid, c, fs, t0, f_number, "diag", envelope)
    mask = aperture_mask(geom, pts, fn)
    job = Job(d, "diag", geom, pts, c, fs, t0, mask, None, coherence=bool(coherence))
    return _finish(job, runner, shape, coherence=bool(coherence), envelope=bool(envelope))


def sector_scan(data, array, angles, ranges, *, c, fs, t0=0.0, tx_focus=None, f_number=None,
                allow_grating_lobes=False, backend="numba", coherence=False, envelope=False):
    """Phased-array B-scan synthesised from full-matrix data.

    For each steering angle theta the shot fired with the delay law
    ``tau = ultrasound.steering.delay_law(array, c=c, theta=theta, focus_range=tx_focus)``
    is synthesised from the full matrix (``y_j(t) = sum_i x_ij(t - tau_i)``) and
    dynamically focused on receive along the beam line ``p(r) = origin + r u(theta)``.
    The transmit wave reaches ``p(r)`` at ``tau_c + r / c``, ``tau_c`` being the law's
    delay at the array centre (linear interpolation between the elements; exact for
    plane-wave steering and for focusing with an odd element count).

    Parameters
    ----------
    data : (n, n, n_samples) array_like
        Full-matrix capture (time last).
    array : LinearArray
        The array that recorded it.
    angles : 1-D array_like
        Steering angles in rad, from the normal toward ``array.axis``, in (-pi/2, pi/2).
    ranges : 1-D array_like
        Distances from the array centre along each beam, m (> 0).
    c, fs, t0 : float
        Sound speed (m/s), sampling rate (Hz), time of sample 0 (s).
    tx_focus : float, optional
        Transmit focal range along the beam, m; plane-wave steering if omitted.
    f_number : float, optional
        Receive aperture (boxcar ``|lateral| <= depth / (2 F)``); the whole aperture
        transmits.
    allow_grating_lobes : bool, optional
        Accept transmit laws with a grating lobe in the visible region (sparse arrays).
    backend, coherence, envelope
        As in :func:`tfm`.

    Returns
    -------
    image : (n_angles, n_ranges) ndarray
    points : (n_angles, n_ranges, 3) float64 ndarray
        The sensor-frame position of every image sample, m.

    Raises
    ------
    GratingLobeError
        If a steering angle puts a grating lobe in the visible region and
        ``allow_grating_lobes`` is False.

    Examples
    --------
    >>> import numpy as np
    >>> from ultrasound.array import LinearArray
    >>> a = LinearArray(8, 0.15e-3, 5e6)
    >>> img, pts = sector_scan(np.zeros((8, 8, 800), np.float32), a, np.radians([-20, 0, 20]),
    ...                        np.linspace(2e-3, 8e-3, 50), c=1480.0, fs=40e6)
    >>> img.shape, pts.shape
    ((3, 50), (3, 50, 3))
    """
    from ..steering import beam_direction, delay_law

    runner = _runner(backend)
    if not isinstance(array, LinearArray):
        raise GeometryError(f"sector_scan needs a LinearArray (steering is along its axis), "
                            f"got {type(array).__name__}; pass a sub-array such as sensor.upper")
    th = finite_array("angles", angles, dtype=np.float64)
    rr = finite_array("ranges", ranges, dtype=np.float64)
    if th.ndim != 1 or th.size < 1:
        raise ShapeError(f"angles must be a non-empty 1-D array of rad, got shape {th.shape}")
    if rr.ndim != 1 or rr.size < 1:
        raise ShapeError(f"ranges must be a non-empty 1-D array of m, got shape {rr.shape}")
    for t in th:
        in_range("steering angle", t, -math.pi / 2, math.pi / 2, "rad", lo_open=True, hi_open=True)
    if np.any(rr <= 0):
        raise GeometryError(f"ranges must be > 0 m (in front of the array), got min {rr.min():g} m")
    geom = geometry(array)
    c, fs, t0 = check_scalars(geom, c, fs, t0)
    fn = check_f_number(f_number)
    d = check_data(data, geom.n, "fmc")
    origin = np.asarray(array.origin, dtype=np.float64)
    lateral = (geom.positions - origin) @ np.asarray(array.axis, dtype=np.float64)
    dirs = np.stack([beam_direction(array, float(t)) for t in th])
    pts3 = origin[None, None, :] + rr[None, :, None] * dirs[:, None, :]
    pts = np.ascontiguousarray(pts3.reshape(-1, 3))
    check_in_front(geom, pts)
    tx_times = np.empty((geom.n, th.size, rr.size))
    for a_i, t in enumerate(th):
        tau = np.asarray(delay_law(array, c=c, theta=float(t), focus_range=tx_focus,
                                   allow_grating_lobes=allow_grating_lobes), dtype=np.float64)
        tau_c = float(np.interp(0.0, lateral, tau)) if geom.n > 1 else float(tau[0])
        tx_times[:, a_i, :] = (tau_c + rr / c)[None, :] - tau[:, None]
    if envelope and d.dtype.kind != "c":
        d = analytic(d)
    mask = aperture_mask(geom, pts, fn)
    job = Job(d, "fmc", geom, pts, c, fs, t0, None, mask, tx_times=tx_times.reshape(geom.n, -1),
              coherence=bool(coherence))
    img = _finish(job, runner, (th.size, rr.size), coherence=bool(coherence), envelope=bool(envelope))
    return img, pts3


def to_db(image, dynamic_range=60.0, reference=None):
    """Image magnitude in dB relative to its peak (or ``reference``), clipped at ``-dynamic_range``.

    A thin wrapper of :func:`ultrasound.signal.log_compress` applied to ``|image|``.

    Examples
    --------
    >>> to_db([1.0, -0.1, 0.0], 40.0).tolist()
    [0.0, -20.0, -40.0]
    """
    return log_compress(np.abs(np.asarray(image)), dynamic_range=dynamic_range, reference=reference)
