"""The numpy back end: the readable reference for delay-and-sum (internal).

Plain float64 arithmetic, every (tx, rx) pair summed explicitly (no reciprocity
trick), vectorised over receive elements and image points. The accelerated back ends
are tested against this one.
"""

from __future__ import annotations

import numpy as np

from ._job import Job


def _interp(traces: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Zero-extended linear interpolation of ``traces`` (m, S) at samples ``s`` (m, P)."""
    n_s = traces.shape[-1]
    k = np.floor(s)
    f = s - k
    k = k.astype(np.int64)
    out = np.zeros(s.shape, dtype=np.result_type(traces.dtype, np.float64))
    for shift, w in ((0, 1.0 - f), (1, f)):
        kk = k + shift
        ok = (kk >= 0) & (kk < n_s)
        vals = np.take_along_axis(traces, np.clip(kk, 0, n_s - 1), axis=-1)
        out += np.where(ok, vals, 0.0) * w
    return out


def _times(job: Job) -> tuple[np.ndarray, np.ndarray]:
    """Transmit and receive times (s), each ``(n, P)``."""
    dist = np.linalg.norm(job.pts[None, :, :] - job.geom.positions[:, None, :], axis=-1)
    rx = dist / job.c
    tx = rx if job.tx_times is None else np.asarray(job.tx_times, np.float64)
    return tx, rx


def run(job: Job):
    """Delay-and-sum; returns ``(sum, energy or None)``, both ``(P,)``."""
    tx, rx = _times(job)
    n, n_pix = rx.shape
    data = job.data.astype(np.complex128 if job.data.dtype.kind == "c" else np.float64)
    w_tx = np.ones((n, n_pix)) if job.mask_tx is None else job.mask_tx.astype(np.float64)
    w_rx = np.ones((n, n_pix)) if job.mask_rx is None else job.mask_rx.astype(np.float64)
    total = np.zeros(n_pix, dtype=data.dtype)
    energy = np.zeros(n_pix) if job.coherence else None
    if job.pairs == "diag":
        s = (tx + rx - job.t0) * job.fs
        v = _interp(data, s) * (w_tx * w_rx)
        total += v.sum(axis=0)
        if energy is not None:
            energy += (np.abs(v) ** 2).sum(axis=0)
        return total, energy
    for i in range(n):  # transmit element i; all receivers at once
        s = (tx[i][None, :] + rx - job.t0) * job.fs
        v = _interp(data[i], s) * (w_tx[i][None, :] * w_rx)
        total += v.sum(axis=0)
        if energy is not None:
            energy += (np.abs(v) ** 2).sum(axis=0)
    return total, energy
