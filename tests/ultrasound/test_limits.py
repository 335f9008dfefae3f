"""Sizes from the user are checked against the allocation limit before anything is allocated
(issue 17: ``uvp --pulses 100000000`` tried 8.25 TiB, a large ``tfm`` grid ended in MemoryError)."""

from __future__ import annotations

import numpy as np
import pytest

from ultrasound.array import LinearArray, load_probe
from ultrasound.errors import ParameterError
from ultrasound.imaging import tfm
from ultrasound.limits import MAX_ALLOCATION_BYTES, check_allocation, format_bytes, max_allocation_bytes
from ultrasound.simulate import Firing, PulseTrain, ReceiveWindow, Seeding, Uniform, ensemble


def test_limit_and_its_override(monkeypatch):
    monkeypatch.delenv("RHINOUS_MAX_ALLOCATION_GIB", raising=False)
    assert max_allocation_bytes() == MAX_ALLOCATION_BYTES == 16 * 1024**3
    assert check_allocation(MAX_ALLOCATION_BYTES, "x") == MAX_ALLOCATION_BYTES
    with pytest.raises(ParameterError, match=r"x needs 16 GiB, above the limit of 16 GiB"):
        check_allocation(MAX_ALLOCATION_BYTES + 1, "x")
    monkeypatch.setenv("RHINOUS_MAX_ALLOCATION_GIB", "0.5")
    with pytest.raises(ParameterError, match=r"needs 1 GiB, above the limit of 512 MiB"):
        check_allocation(1024**3, "y")
    for bad in ("-1", "nan", "lots"):
        monkeypatch.setenv("RHINOUS_MAX_ALLOCATION_GIB", bad)
        with pytest.raises(ParameterError, match="RHINOUS_MAX_ALLOCATION_GIB"):
            check_allocation(1, "z")
    monkeypatch.delenv("RHINOUS_MAX_ALLOCATION_GIB")
    for bad in (float("nan"), float("inf"), -1):
        with pytest.raises(ParameterError, match="must be finite and >= 0"):
            check_allocation(bad, "w")
    assert format_bytes(1536) == "1.5 KiB" and format_bytes(10**8 * 3780 * 3 * 8) == "8.25 TiB"


def test_ensemble_of_1e8_pulses_is_refused_before_allocating():
    arr = load_probe("rhinous-dual-4mhz").upper
    seeding = Seeding(([0.04, -0.01, 0.0075], [0.06, 0.01, 0.0095]), density=2e7)
    with pytest.raises(ParameterError, match=r"particle positions \(100000000 pulses x \d+ particles x 3 float64\) "
                                             r"needs [\d.]+ [GT]iB, above the limit"):
        ensemble(arr, Uniform([0.05, 0.0, 0.0]), window=ReceiveWindow(1480.0, 16e6, 1500),
                 pulses=PulseTrain(100_000_000, prf=2e3), seeding=seeding, firing=Firing(), rng=1)
    with pytest.raises(ParameterError, match=r"RF ensemble \(1000 pulses x 7 channels x 65000000 samples"):
        ensemble(arr, Uniform([0.05, 0.0, 0.0]), window=ReceiveWindow(1480.0, 16e6, 65_000_000),
                 pulses=PulseTrain(1000, prf=2e3), seeding=seeding, rng=1)


def test_tfm_grid_sizes_are_checked_first():
    a = LinearArray(16, 0.5e-3, 5e6)
    with pytest.raises(ParameterError, match=r"plane grid \(1000000 depths x 1000000 lateral positions x 3 float64\) "
                                             r"needs 43.7 TiB"):
        a.plane_grid(np.linspace(-1, 1, 10**6), np.linspace(0.01, 1, 10**6))
    huge = np.broadcast_to(a.plane_grid([0.0], [5e-3]), (20000, 20000, 3))      # a view: no memory yet
    with pytest.raises(ParameterError, match=r"image working memory \(400000000 points x 16 elements\) needs"):
        tfm(np.ones((16, 16, 400), np.float32), a, huge, c=1500.0, fs=40e6)
    small = a.plane_grid([0.0], [5e-3])
    assert tfm(np.ones((16, 16, 400), np.float32), a, small, c=1500.0, fs=40e6).tolist() == [[256.0]]
