"""The description of one delay-and-sum job handed to a back end (internal)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ._common import Geometry


@dataclass
class Job:
    """One delay-and-sum problem.

    Attributes
    ----------
    data : ndarray
        float32 or complex64; ``(n, n, n_samples)`` if ``pairs == "fmc"`` (every tx x rx
        pair), ``(n, n_samples)`` if ``pairs == "diag"`` (tx == rx).
    pairs : {"fmc", "diag"}
    geom : Geometry
        Element positions (the transmit and receive elements are the same).
    pts : (P, 3) float64 ndarray
        Image points in m.
    c, fs, t0 : float
        Sound speed (m/s), sampling rate (Hz), time of sample 0 (s).
    mask_tx, mask_rx : (n, P) bool ndarray or None
        Which transmit / receive elements contribute to each point (None: all).
    tx_times : (n, P) float64 ndarray or None
        Synthetic-transmit mode (sector scans): the time (s) at which the echo of point p
        in the trace fired by element i is taken on transmit, i.e. the arrival time of the
        synthesised wave at p minus element i's firing delay. ``None``: element-wise
        transmit, the transmit time of flight is ``|p - e_i| / c``.
    coherence : bool
        Also return the incoherent energy ``sum |s|^2`` for the coherence factor.
    """

    data: np.ndarray
    pairs: str
    geom: Geometry
    pts: np.ndarray
    c: float
    fs: float
    t0: float
    mask_tx: np.ndarray | None = None
    mask_rx: np.ndarray | None = None
    tx_times: np.ndarray | None = None
    coherence: bool = False

    @property
    def n_samples(self) -> int:
        return self.data.shape[-1]

    @property
    def n_pix(self) -> int:
        return self.pts.shape[0]
