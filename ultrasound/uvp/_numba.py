"""The numba back end of :func:`ultrasound.uvp.process_line` (internal).

Two parallel kernels (``cache=True``, fast-math): the gated demodulation, one task per RF row
(pulse, receiver), and the regression wall filter with all the correlations, one task per
(gate, receiver), in complex128 from the complex64 IQ. The IIR filter and the dealiasing
estimators run the numpy code of :mod:`._reference` / :mod:`._common` on this demodulation.
The fast-math reductions are not bit-reproducible between compilations: the results equal the
numpy reference to float32 rounding (docs/install.md, the compiled-vs-cached tolerance).
"""

from __future__ import annotations

import numba as nb
import numpy as np

from ..jit import njit
from . import _reference
from ._common import Correlations, Demodulation, Job, chain, window


@njit(parallel=True, cache=True, fastmath=True)
def gate_iq_kernel(rf, start, length, cos_t, sin_t, win, out):
    # one task per RF row (pulse, receiver): the row stays in L1 while all its gates are
    # summed, and the results go out contiguously as (receiver, pulse, gate, sub-sample)
    n_p = rf.shape[0]
    g_n, i_n, m_n = start.shape
    for ni in nb.prange(n_p * i_n):
        n = ni // i_n
        i = ni % i_n
        for g in range(g_n):
            for m in range(m_n):
                s0 = start[g, i, m]
                re = 0.0
                im = 0.0
                for s in range(length):
                    x = rf[n, i, s0 + s] * win[s]
                    re += x * cos_t[s0 + s]
                    im += x * sin_t[s0 + s]
                out[i, n, g, m] = complex(re, im)

@njit(parallel=True, cache=True, fastmath=True)
def regress_corr_kernel(iq, q, lag, r0, rk, r10, rkm, r0m):
    # iq: (G, I, M, N) complex64; q: (N, P) orthonormal basis (P may be 0)
    g_n, i_n, m_n, n_p = iq.shape
    p_n = q.shape[1]
    for gi in nb.prange(g_n * i_n):
        g = gi // i_n
        i = gi % i_n
        buf = np.empty((m_n, n_p), dtype=np.complex128)
        for m in range(m_n):
            for n in range(n_p):
                buf[m, n] = iq[g, i, m, n]
            for p in range(p_n):
                acc = 0.0 + 0.0j
                for n in range(n_p):
                    acc += q[n, p] * buf[m, n]
                for n in range(n_p):
                    buf[m, n] -= acc * q[n, p]
        s0 = 0.0
        sk = 0.0 + 0.0j
        s10 = 0.0 + 0.0j
        for m in range(m_n):
            p0 = 0.0
            pk = 0.0 + 0.0j
            for n in range(n_p):
                v = buf[m, n]
                p0 += v.real * v.real + v.imag * v.imag
                if n + lag < n_p:
                    pk += v.conjugate() * buf[m, n + lag]
                if m + 1 < m_n:
                    s10 += v.conjugate() * buf[m + 1, n]
            s0 += p0
            sk += pk
            rkm[g, i, m] = pk / (n_p - lag)
            r0m[g, i, m] = p0 / n_p
        r0[g, i] = s0 / (m_n * n_p)
        rk[g, i] = sk / (m_n * (n_p - lag))
        r10[g, i] = s10 / (max(m_n - 1, 1) * n_p)


def gate_iq(rf: np.ndarray, demod: Demodulation) -> np.ndarray:
    """IQ cube ``(G, I, M, N)`` complex64 of the float32 RF ``(N, I, S)``."""
    start, length, cos_t, sin_t = demod
    tmp = np.empty((start.shape[1], rf.shape[0], start.shape[0], start.shape[2]), dtype=np.complex64)
    gate_iq_kernel(rf, np.ascontiguousarray(start), int(length), cos_t, sin_t, window(length), tmp)
    return np.ascontiguousarray(tmp.transpose(2, 0, 3, 1))          # (gate, receiver, sub, pulse)


def correlations(job: Job, iq: np.ndarray) -> Correlations:
    """Regression (or no) wall filter and the correlations in one kernel; IIR: the numpy reference."""
    if job.settings.clutter == "iir":
        return _reference.correlations(job, iq)
    G, I, M, _ = iq.shape
    r0 = np.empty((G, I))
    rk = np.empty((G, I), dtype=np.complex128)
    r10 = np.empty((G, I), dtype=np.complex128)
    rkm = np.empty((G, I, M), dtype=np.complex128)
    r0m = np.empty((G, I, M))
    regress_corr_kernel(np.ascontiguousarray(iq), np.ascontiguousarray(job.q, dtype=np.float64), job.settings.lag,
                        r0, rk, r10, rkm, r0m)
    return Correlations(r0=r0, rk=rk, r10=r10, rkm=rkm, r0m=r0m)


def run(job: Job):
    """The :class:`~ultrasound.uvp.LineResult` of ``job``."""
    return chain(job, gate_iq(job.rf, job.demod), correlations)
