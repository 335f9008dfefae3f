"""Float32 delay tables and padded traces shared by the numba and OpenCL back ends (internal).

The kernels evaluate, for pair k = (a, b) and point p,

    s = dtx[a, p] + drx[b, p] + off,   s = clip(s, 0, hi),   i = int(s),   f = s - i
    value = tr[k, i] + f * (tr[k, i + 1] - tr[k, i])

on traces padded with one zero in front and two behind (``tr[k, 1 + m] = x[m]``), with
``off = 1 - t0 * fs`` and ``hi = n_samples + 1``. The clip sends every sample outside the
record onto the zero padding, so the loop has no branches and reproduces the
zero-extended linear interpolation of the numpy reference. An element outside the
F-number aperture of a point gets the table entry ``BIG``, which clips to the padding
too: boxcar apodisation at no cost.

FMC reciprocity: when transmit and receive use the same table (TFM), the pairs (i, j)
and (j, i) have the same delay, so the traces are pre-added once, ``x_ij + x_ji`` for
i < j, and only the ``n (n + 1) / 2`` pairs with i <= j are summed. The result is the
same sum over all ``n^2`` pairs.
"""

from __future__ import annotations

import types
from dataclasses import dataclass

import numpy as np
from numba import prange

from ..jit import njit

from ._job import Job

BIG = np.float32(1e30)


def _distance_table(pos, x, y, z, scale, out):  # pragma: no cover - compiled
    n = pos.shape[0]
    n_pix = x.shape[0]
    block = 2048
    for bi in prange((n_pix + block - 1) // block):
        p0 = bi * block
        p1 = min(p0 + block, n_pix)
        for e in range(n):
            ex = pos[e, 0]
            ey = pos[e, 1]
            ez = pos[e, 2]
            row = out[e]
            for p in range(p0, p1):
                dx = x[p] - ex
                dy = y[p] - ey
                dz = z[p] - ez
                row[p] = np.float32(np.sqrt(dx * dx + dy * dy + dz * dz) * scale)


def _pack_reciprocal(data, ptx, prx, out):  # pragma: no cover - compiled
    n_s = data.shape[2]
    for k in prange(out.shape[0]):
        a = ptx[k]
        b = prx[k]
        out[k, 0] = 0
        out[k, n_s + 1] = 0
        out[k, n_s + 2] = 0
        if a == b:
            for m in range(n_s):
                out[k, m + 1] = data[a, a, m]
        else:
            for m in range(n_s):
                out[k, m + 1] = data[a, b, m] + data[b, a, m]


def _pack_rows(rows, out):  # pragma: no cover - compiled
    n_s = rows.shape[1]
    for k in prange(out.shape[0]):
        out[k, 0] = 0
        out[k, n_s + 1] = 0
        out[k, n_s + 2] = 0
        for m in range(n_s):
            out[k, m + 1] = rows[k, m]


def twin(fn, **flags):
    """A parallel and a serial numba build of ``fn``, cached on disk under distinct names.

    Small jobs (the 7-element sensor) run faster on one thread: a parallel region's start
    and barrier cost tens of microseconds, and on a loaded machine a barrier can wait a
    whole scheduler slice (milliseconds) for a descheduled worker.
    """
    out = []
    for parallel in (True, False):
        name = f"{fn.__name__}_{'parallel' if parallel else 'serial'}"
        copy = types.FunctionType(fn.__code__, fn.__globals__, name)
        copy.__qualname__ = name
        copy.__doc__ = fn.__doc__
        out.append(njit(parallel=parallel, cache=True, **flags)(copy))
    return tuple(out)


_DIST = twin(_distance_table, fastmath=True)
_PACK_RECIPROCAL = twin(_pack_reciprocal)
_PACK_ROWS = twin(_pack_rows)
#: Arrays with fewer elements than this are built on one thread.
SERIAL_BELOW = 1 << 20


@dataclass
class Prepared:
    """Kernel inputs: padded traces (n_pairs, n_samples + 3), pair indices, tables."""

    traces: np.ndarray
    ptx: np.ndarray
    prx: np.ndarray
    dtx: np.ndarray
    drx: np.ndarray
    off: np.float32
    hi: np.float32
    reciprocal: bool


def distance_samples(job: Job) -> np.ndarray:
    """``|p - e| * fs / c`` as float32 ``(n, P)``."""
    pos = np.ascontiguousarray(job.geom.positions, dtype=np.float64)
    xyz = np.ascontiguousarray(np.asarray(job.pts, dtype=np.float64).T)
    out = np.empty((pos.shape[0], xyz.shape[1]), dtype=np.float32)
    if xyz.shape[1]:
        _DIST[out.size < SERIAL_BELOW](pos, xyz[0], xyz[1], xyz[2], job.fs / job.c, out)
    return out


def prepare(job: Job) -> Prepared:
    """Build the float32 tables and the padded (optionally pre-added) traces."""
    n = job.geom.n
    n_s = job.n_samples
    drx = distance_samples(job)
    if job.mask_rx is not None:
        drx = np.where(job.mask_rx, drx, BIG)
    symmetric = job.tx_times is None and job.mask_tx is job.mask_rx
    if symmetric:
        dtx = drx
    elif job.tx_times is None:
        dtx = distance_samples(job)
        if job.mask_tx is not None:
            dtx = np.where(job.mask_tx, dtx, BIG)
    else:
        dtx = (np.asarray(job.tx_times, np.float64) * job.fs).astype(np.float32)
        if job.mask_tx is not None:
            dtx = np.where(job.mask_tx, dtx, BIG)
    dtx = np.ascontiguousarray(dtx, dtype=np.float32)
    drx = np.ascontiguousarray(drx, dtype=np.float32)
    dtype = job.data.dtype
    reciprocal = False
    if job.pairs == "diag":
        ptx = np.arange(n, dtype=np.int64)
        prx = ptx.copy()
        traces = np.empty((n, n_s + 3), dtype=dtype)
        _PACK_ROWS[traces.size < SERIAL_BELOW](job.data, traces)
    elif symmetric and not job.coherence:
        reciprocal = True
        ptx, prx = (a.astype(np.int64) for a in np.triu_indices(n))
        traces = np.empty((ptx.size, n_s + 3), dtype=dtype)
        _PACK_RECIPROCAL[traces.size < SERIAL_BELOW](job.data, ptx, prx, traces)
    else:
        ptx = np.repeat(np.arange(n, dtype=np.int64), n)
        prx = np.tile(np.arange(n, dtype=np.int64), n)
        traces = np.empty((n * n, n_s + 3), dtype=dtype)
        _PACK_ROWS[traces.size < SERIAL_BELOW](job.data.reshape(n * n, n_s), traces)
    off = np.float32(1.0 - job.t0 * job.fs)
    return Prepared(traces, ptx, prx, dtx, drx, off, np.float32(n_s + 1), reciprocal)
