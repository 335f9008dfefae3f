"""The numba back end: parallel, pixel-blocked, branch-free delay-and-sum (internal).

Each thread takes a block of ``BLOCK`` consecutive image points and keeps their partial
sums in a small local accumulator. For every (tx, rx) pair it makes two passes over the
block: the first adds the two delay-table rows (contiguous float32), clips onto the zero
padding and splits the sample position into index and fraction (this loop vectorises);
the second gathers two samples of the pair's trace, which stays in L1/L2 while the block
is processed, and interpolates. See :mod:`._prep` for the table and trace layout (zero
padding instead of bounds branches, apodisation folded into the tables, FMC reciprocity).
Small jobs run a single-threaded build of the same kernel."""

from __future__ import annotations

import numpy as np
from numba import prange

from ._job import Job
from ._prep import prepare, twin

#: Image points per work block (tuned on the 2-core benchmark machine).
BLOCK = 512
#: Jobs with fewer pair x point evaluations than this run on one thread (see
#: :func:`._prep.twin`); the 7-element sensor's 128 x 128 image is below it.
SERIAL_BELOW = 1 << 20


def _das(traces, ptx, prx, dtx, drx, off, hi, block, energy, out, en_out):  # pragma: no cover
    """Delay-and-sum kernel; adds ``sum |v|^2`` into ``en_out`` too if ``energy``."""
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
        sa = np.empty(block, dtype=np.float32)
        ff = np.empty(block, dtype=np.float32)
        ii = np.empty(block, dtype=np.int32)
        last = -1
        for k in range(n_pairs):
            tr = traces[k]
            a = ptx[k]
            if a != last:  # pairs come sorted by transmit element
                ta = dtx[a, p0:p1]
                for q in range(nb):
                    sa[q] = ta[q] + off
                last = a
            tb = drx[prx[k], p0:p1]
            # pass 1 (vectorises): sample position, clip onto the padding, split
            for q in range(nb):
                s = min(max(sa[q] + tb[q], zero), hi)
                i = np.int32(s)
                ii[q] = i
                ff[q] = s - np.float32(i)
            # pass 2: two gathers and the linear interpolation
            if energy:
                for q in range(nb):
                    i = ii[q]
                    v0 = tr[i]
                    v = v0 + ff[q] * (tr[i + 1] - v0)
                    acc[q] += v
                    en[q] += (v * np.conj(v)).real
            else:
                for q in range(nb):
                    i = ii[q]
                    v0 = tr[i]
                    acc[q] += v0 + ff[q] * (tr[i + 1] - v0)
        for q in range(nb):
            out[p0 + q] = acc[q]
        if energy:
            for q in range(nb):
                en_out[p0 + q] = en[q]


_KERNELS = twin(_das, fastmath=True, boundscheck=False)  # (parallel, serial)


def run(job: Job):
    """Delay-and-sum; returns ``(sum, energy or None)``, both ``(P,)``."""
    prep = prepare(job)
    out = np.zeros(job.n_pix, dtype=job.data.dtype)
    if job.n_pix == 0:
        return out, (np.zeros(0, np.float32) if job.coherence else None)
    energy = np.zeros(job.n_pix if job.coherence else 1, dtype=np.float32)
    serial = prep.traces.shape[0] * job.n_pix < SERIAL_BELOW
    _KERNELS[serial](prep.traces, prep.ptx, prep.prx, prep.dtx, prep.drx, prep.off, prep.hi,
                       BLOCK, bool(job.coherence), out, energy)
    return out, (energy if job.coherence else None)
