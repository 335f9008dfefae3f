"""The UVP chain's component in a wall-sink flow against the simulator: measurement volume and wall filter.

Issue 13: the leak map's gates did not read the point sink's component (whole lines across a
strong horizontal flow 1.2-2.1 x it). Independent truth: :func:`ultrasound.simulate.ensemble`
with a :class:`~ultrasound.simulate.WallSink` (14 L/min, floor 100 mm below the face, the
survey's UVP settings and seeding box) through the pipeline's :class:`LineProcessor`.
"""

import numpy as np
import pytest

from ultrasound.array import load_probe
from ultrasound.errors import ParameterError
from ultrasound.simulate import Firing, PulseTrain, ReceiveWindow, Seeding, Uniform, WallSink, ensemble
from ultrasound.uvp import LineProcessor, MeasurementLine, UVPSettings, expected_principal

C, FS, PRF, N = 1482.3, 16e6, 1000.0, 32
Q = 14e-3 / 60.0


def _measure(field, line, proc, seeds):
    sub = line.array
    o, ax, nr = np.asarray(sub.origin), np.asarray(sub.axis), np.asarray(sub.normal)
    el = np.cross(nr, ax)
    far = line.ranges[-1] + 0.012
    corners = [o + r * nr + lat * ax + e * el for r in (0.015, far) for lat in (-0.035, 0.035) for e in (-0.0015, 0.0015)]
    region = (np.min(corners, axis=0), np.max(corners, axis=0))
    vals, stds = [], []
    for seed in range(seeds):
        ens = ensemble(sub, field, window=ReceiveWindow(C, FS, 1900, 0.0), pulses=PulseTrain(N, prf=PRF),
                       seeding=Seeding(region, density=1.5e8), firing=Firing(theta=0.0), snr_db=20.0, rng=seed)
        res = proc(ens.rf)
        vals.append(np.where(res.valid, res.principal, np.nan))
        stds.append(np.where(res.valid, res.principal_std, np.nan))
    return res, np.array(vals), np.array(stds)


@pytest.mark.parametrize("dy", [0.0, 0.05, 0.09])
def test_expected_principal_matches_the_simulated_chain_in_a_wall_sink(dy):
    # the outlet on the floor 100 mm below the face, dy along the array axis: below the line, 50 mm
    # aside, and 90 mm aside (gates in 3-4 mm/s along the array, 1-2 mm/s along the beam)
    sub = load_probe("rhinous-dual-4mhz").upper
    line = MeasurementLine(sub, first_gate=0.03, gate_spacing=0.004, gate_length=0.003, n_gates=14)
    s = UVPSettings(prf=PRF, c=C, fs=FS, cutoff=0.45 * PRF / N)               # the pipeline's settings
    proc = LineProcessor(line, s, n_samples=1900, n_pulses=N)
    field = WallSink(Q, outlet=(0.1, dy, 0.0), wall_normal=(-1.0, 0.0, 0.0), r_min=0.01)
    res, vals, stds = _measure(field, line, proc, seeds=3)
    n = np.sum(np.isfinite(vals), axis=0)
    assert np.all(n == 3)
    mean = np.nanmean(vals, axis=0)
    sem = np.nanmean(stds, axis=0) / np.sqrt(n)                # the chain's stated std of the mean
    exp, pdir = expected_principal(line, field, s, n_pulses=N)
    assert np.allclose(pdir, res.principal_direction, atol=1e-6)
    z = (mean - exp) / sem
    # within the stated std (it is about 1.2-1.7 x optimistic, docs/leak_map.md) and 6 % of the value
    assert np.sqrt(np.mean(z**2)) < 2.5, z
    assert np.all(np.abs(mean - exp) < np.maximum(4.0 * sem, 0.06 * np.abs(exp))), (mean / exp)
    point = np.einsum("gk,gk->g", res.principal_direction, field(res.centroids))
    zp = (mean - point) / sem
    if dy > 0.07:             # across the strong horizontal flow the point model is far off (issue 13)
        assert np.sqrt(np.mean(zp**2)) > 4.0 and np.max(mean / point) > 1.4
    if dy == 0.0:             # below the outlet the volume average reads the near gates low
        assert np.min(mean[-3:] / point[-3:]) < 0.92

def test_expected_principal_without_wall_filter_is_the_volume_average():
    sub = load_probe("rhinous-dual-4mhz").upper
    line = MeasurementLine(sub, first_gate=0.03, gate_spacing=0.004, gate_length=0.003, n_gates=14)
    field = WallSink(Q, outlet=(0.1, 0.09, 0.0), wall_normal=(-1.0, 0.0, 0.0), r_min=0.01)
    s = UVPSettings(prf=PRF, c=C, fs=FS, cutoff=0.45 * PRF / N)
    with_filter, _ = expected_principal(line, field, s, n_pulses=N)
    without, _ = expected_principal(line, field, s.replace(clutter="none", cutoff=None), n_pulses=N)
    longer, _ = expected_principal(line, field, s.replace(cutoff=0.45 * PRF / 256), n_pulses=256)
    assert np.max(with_filter / without) > 1.4                 # the filter's bias, 32 pulses
    assert np.max(np.abs(longer / without - 1.0)) < np.max(np.abs(with_filter / without - 1.0)) / 3
    # uniform flow, no filter: the chain's rows are exact
    u, e = expected_principal(line, Uniform((0.002, 0.001, 0.0)), s.replace(clutter="none", cutoff=None), n_pulses=N)
    assert np.allclose(u, e @ np.array([0.002, 0.001, 0.0]), rtol=1e-3)


def test_expected_principal_refuses_what_it_does_not_model():
    sensor = load_probe("rhinous-dual-4mhz")
    s = UVPSettings(prf=PRF, c=C, fs=FS, cutoff=14.0)
    line = MeasurementLine(sensor.upper, first_gate=0.03, n_gates=2)
    with pytest.raises(ParameterError, match="bistatic"):
        expected_principal(MeasurementLine(sensor.upper, first_gate=0.03, n_gates=2, receivers=sensor),
                           Uniform((0.0, 0.0, 0.0)), s, n_pulses=N)
    with pytest.raises(ParameterError, match="iir"):
        expected_principal(line, Uniform((0.0, 0.0, 0.0)), s.replace(clutter="iir"), n_pulses=N)
    with pytest.raises(ParameterError, match="n_pulses"):
        expected_principal(line, Uniform((0.0, 0.0, 0.0)), s, n_pulses=1)
