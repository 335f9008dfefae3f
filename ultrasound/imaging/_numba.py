"""The numba back end: parallel, pixel-blocked, branch-free delay-and-sum (internal).

Each thread takes a block of ``BLOCK`` consecutive image points and keeps their partial
sums in a small local accumulator; for every (tx, rx) pair it streams the two delay-table
rows of the block (contiguous float32) and gathers two samples of one trace, which stays
in L1/L2 while the block is processed. See :mod:`._prep` for the table and trace layout
(zero padding instead of bounds branches, apodisation folded into the tables, FMC
reciprocity).
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from ._job import Job
from ._prep import prepare

#: Image points per work block (tuned on the 2-core benchmark machine).
BLOCK = 256


@njit(parallel=True, cache=True, fastmath=True, boundscheck=False)
def _das(traces, ptx, prx, dtx, drx, off, hi, block, out):  # pragma: no cover - compiled
    n_pairs = traces.shape[0]
    n_pix = out.shape[0]
    n_blocks = (n_pix + block - 1) // block
    zero = np.float32(0.0)
    for bi in prange(n_blocks):
        p0 = bi * block
        p1 = min(p0 + block, n_pix)
        nb = p1 - p0
        acc = np.zeros(block, dtype=out.dtype)
        for k in range(n_pairs):
            tr = traces[k]
            ta = dtx[ptx[k]]
            tb = drx[prx[k]]
            for q in range(nb):
                s = ta[p0 + q] + tb[p0 + q] + off
                s = min(max(s, zero), hi)
                i = np.int32(s)
                f = s - np.float32(i)
                v0 = tr[i]
                acc[q] += v0 + f * (tr[i + 1] - v0)
        for q in range(nb):
            out[p0 + q] = acc[q]


@njit(parallel=True, cache=True, fastmath=True, boundscheck=False)
def _das_cf(traces, ptx, prx, dtx, drx, off, hi, block, out, energy):  # pragma: no cover
    n_pairs = traces.shape[0]
    n_pix = out.shape[0]
    n_blocks = (n_pix + block - 1) // block
    zero = np.float32(0.0)
    for bi in prange(n_blocks):
        p0 = bi * block
        p1 = min(p0 + block, n_pix)
        nb = p1 - p0
        acc = np.zeros(block, dtype=out.dtype)
        en = np.zeros(block, dtype=np.float32)
        for k in range(n_pairs):
            tr = traces[k]
            ta = dtx[ptx[k]]
            tb = drx[prx[k]]
            for q in range(nb):
                s = ta[p0 + q] + tb[p0 + q] + off
                s = min(max(s, zero), hi)
                i = np.int32(s)
                f = s - np.float32(i)
                v0 = tr[i]
                v = v0 + f * (tr[i + 1] - v0)
                acc[q] += v
                en[q] += (v * np.conj(v)).real
        for q in range(nb):
            out[p0 + q] = acc[q]
            energy[p0 + q] = en[q]


def run(job: Job):
    """Delay-and-sum; returns ``(sum, energy or None)``, both ``(P,)``."""
    prep = prepare(job)
    out = np.zeros(job.n_pix, dtype=job.data.dtype)
    if job.n_pix == 0:
        return out, (np.zeros(0, np.float32) if job.coherence else None)
    args = (prep.traces, prep.ptx, prep.prx, prep.dtx, prep.drx, prep.off, prep.hi, BLOCK, out)
    if job.coherence:
        energy = np.zeros(job.n_pix, dtype=np.float32)
        _das_cf(*args, energy)
        return out, energy
    _das(*args)
    return out, None
