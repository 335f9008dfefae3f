"""The numpy back end of :func:`ultrasound.uvp.process_line`: the readable reference (internal).

Demodulation as one gather and two ``einsum`` over the windows, the wall filter in float32
(:func:`._common.wall_filter`), the correlations with :func:`ultrasound.doppler.lag_correlation`.
The compiled back ends (:mod:`._numba`, the fused :mod:`._fused`) are tested against it.
"""

from __future__ import annotations

import numpy as np

from .. import doppler as _doppler
from ._common import Correlations, Demodulation, Job, chain, wall_filter, window


def gate_iq(rf: np.ndarray, demod: Demodulation) -> np.ndarray:
    """IQ cube ``(G, I, M, N)`` complex64 of the float32 RF ``(N, I, S)``."""
    start, length, cos_t, sin_t = demod
    idx = start[..., None] + np.arange(length)               # (G, I, M, L)
    g, i_, m, _ = idx.shape
    ch = np.arange(i_)[None, :, None, None]
    seg = rf[:, ch, idx] * window(length)                     # (N, G, I, M, L)
    re = np.einsum("ngiml,giml->gimn", seg, cos_t[idx], optimize=True)
    im = np.einsum("ngiml,giml->gimn", seg, sin_t[idx], optimize=True)
    return (re + 1j * im).astype(np.complex64)


def correlations(job: Job, iq: np.ndarray) -> Correlations:
    """Wall filter, then the lag-``k`` and fast-time correlations of every (gate, receiver)."""
    core = wall_filter(job, iq)
    r0m, rkm = _doppler.lag_correlation(core, job.settings.lag, axis=-1)
    r10 = np.mean(np.conj(core[:, :, :-1, :]) * core[:, :, 1:, :], axis=(-2, -1))
    return Correlations(r0=r0m.mean(axis=-1), rk=rkm.mean(axis=-1), r10=r10, rkm=rkm, r0m=r0m)


def run(job: Job):
    """The :class:`~ultrasound.uvp.LineResult` of ``job``."""
    return chain(job, gate_iq(job.rf, job.demod), correlations)
