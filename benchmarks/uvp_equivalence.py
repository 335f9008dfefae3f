"""Behaviour check for refactors of the UVP chain: save its outputs on fixed ensembles, compare later.

Runs :func:`ultrasound.uvp.process_line` (numpy and numba back ends) and
:class:`ultrasound.uvp.LineProcessor` (fused numba kernel, int16 and float32 RF; and its numpy
back end) on a few seeded simulated ensembles (:func:`ultrasound.simulate.ensemble`, as
tests/ultrasound/test_uvp.py) covering the options: Loupas / Kasai, regression orders, the model and the
calibrated covariance, 14 receivers (3-D), another sampling rate with lag 2 and two gate blocks,
staggered PRT, extended autocorrelation, IIR and no wall filter.

``save PATH`` writes every :class:`~ultrasound.uvp.LineResult` field to an ``.npz``;
``compare PATH`` recomputes and reports, per case, the largest difference of each field: the
numpy chain must be bit-identical, the compiled kernels (``process_line`` numba, whose fast-math
reductions are not bit-reproducible between runs, and the fused kernel) within the compiled-vs-cached tolerance of docs/install.md (float32 rounding, ~1e-6 relative; the seed
probe's ill-conditioned lateral velocity within 1e-3 of its stated std). Exit status 1 if not.

Run: ``python benchmarks/uvp_equivalence.py save /tmp/uvp_before.npz`` (then ``compare``).
"""

from __future__ import annotations

import sys

import numpy as np

from ultrasound.array import load_probe
from ultrasound.simulate import PulseTrain, ReceiveWindow, Seeding, Uniform, ensemble
from ultrasound.uvp import LineProcessor, MeasurementLine, UVPSettings, effective_rows, process_line

C, FS, PRF = 1480.0, 16e6, 2e3
SENSOR = load_probe("rhinous-dual-4mhz")
UPPER = SENSOR.upper
ZU = UPPER.origin[2]
BOX = ([0.015, -0.045, ZU - 0.0015], [0.085, 0.045, ZU + 0.0015])
FIELDS = ("positions", "f_doppler", "var_doppler", "power", "coherence", "channel_valid", "velocity",
          "covariance", "condition", "flagged", "valid", "axial", "axial_std", "direction", "f_mean",
          "principal_direction", "principal", "principal_std", "centroids")


def _ens(line_kw, *, n_pulses=32, fs=FS, n_samples=1600, rng=10, receivers=None, stagger=None):
    pulses = PulseTrain(n_pulses, prf=PRF) if stagger is None else PulseTrain(n_pulses, stagger=stagger)
    ens = ensemble(UPPER, Uniform((0.05, 0.02, 0.0)), window=ReceiveWindow(C, fs, n_samples), pulses=pulses,
                   seeding=Seeding(BOX, density=1e8), rng=rng, snr_db=20, receivers=receivers)
    base = dict(first_gate=0.035, gate_spacing=2e-3, gate_length=1.5e-3, n_gates=16)
    base.update(line_kw)
    return ens, MeasurementLine(UPPER, receivers=receivers, **base)


def cases():
    """``{name: LineResult}`` of every case (deterministic)."""
    out = {}
    ens, line = _ens({})
    rf16 = np.round(ens.rf * (8000.0 / np.abs(ens.rf).max())).astype(np.int16)
    rows = effective_rows(line, C, return_centroids=True)
    for est, order, cov in (("loupas", 2, "calibrated"), ("kasai", 0, "model")):
        s = UVPSettings(prf=PRF, c=C, fs=FS, estimator=est, clutter_order=order, covariance=cov)
        tag = f"{est}{order}{cov}"
        for be in ("numpy", "numba"):
            out[f"pl_{be}_{tag}"] = process_line(ens.rf, line, s.replace(backend=be))
        out[f"pl_numpy16_{tag}"] = process_line(rf16.astype(np.float32), line, s.replace(backend="numpy"),
                                                rows=rows)
        proc = LineProcessor(line, s, n_samples=1600, n_pulses=32, rows=rows)
        out[f"lp_int16_{tag}"] = proc(rf16)
        out[f"lp_f32_{tag}"] = proc(rf16.astype(np.float32))
        out[f"lp_numpy_{tag}"] = LineProcessor(line, s.replace(backend="numpy"), n_samples=1600, n_pulses=32,
                                               rows=rows)(rf16)
    # cut-off chosen wall filter, t0, volume rows computed inside (as fusion.pipeline.process_uvp)
    s = UVPSettings(prf=PRF, c=C, fs=FS, cutoff=max(1.0, 0.45 * PRF / 32))
    out["pl_numba_cutoff"] = process_line(ens.rf, line, s)
    out["lp_cutoff"] = LineProcessor(line, s, n_samples=1600, n_pulses=32)(ens.rf)
    # 14 receivers: the 3-D fit
    ens3, line3 = _ens({}, n_samples=2100, rng=11, receivers=SENSOR)
    s = UVPSettings(prf=PRF, c=C, fs=FS, clutter_order=2)
    rows3 = effective_rows(line3, C, return_centroids=True)
    for be in ("numpy", "numba"):
        out[f"pl_{be}_3d"] = process_line(ens3.rf, line3, s.replace(backend=be), rows=rows3)
    out["lp_3d"] = LineProcessor(line3, s, n_samples=2100, n_pulses=32, rows=rows3)(ens3.rf)
    # fs = 4.5 f0, lag 2, odd ensemble, order 1, 70 gates (two blocks), point geometry
    ens4, line4 = _ens(dict(n_gates=70, gate_spacing=0.6e-3), n_pulses=33, fs=18e6, n_samples=1900, rng=12)
    s = UVPSettings(prf=PRF, c=C, fs=18e6, clutter_order=1, lag=2, geometry="point")
    for be in ("numpy", "numba"):
        out[f"pl_{be}_fs18"] = process_line(ens4.rf, line4, s.replace(backend=be))
    out["lp_fs18"] = LineProcessor(line4, s, n_samples=1900, n_pulses=33)(ens4.rf)
    # the general chain's other options (process_line only)
    ens5, line5 = _ens(dict(gate_length=3e-3, gate_spacing=3e-3, n_gates=11), n_pulses=64, rng=4)
    for name, kw in (("eam", dict(dealias="eam", estimator="kasai")), ("iir", dict(clutter="iir", cutoff=40.0)),
                     ("none", dict(clutter="none"))):
        for be in ("numpy", "numba"):
            out[f"pl_{be}_{name}"] = process_line(ens5.rf, line5, UVPSettings(prf=PRF, c=C, fs=FS, backend=be, **kw))
    ens6, line6 = _ens(dict(gate_length=3e-3, gate_spacing=3e-3, n_gates=11), n_pulses=64, rng=3,
                       stagger=(1 / PRF, 4 / (3 * PRF)))
    for be in ("numpy", "numba"):
        out[f"pl_{be}_staggered"] = process_line(ens6.rf, line6, UVPSettings(c=C, fs=FS, dealias="staggered",
                                                                             backend=be),
                                                 pulse_times=ens6.pulse_times)
    return out


def save(path):
    res = cases()
    np.savez(path, **{f"{k}.{f}": np.asarray(getattr(r, f)) for k, r in res.items() for f in FIELDS})
    print(f"saved {len(res)} cases to {path}")


def _lateral_ok(got, ref, cov, k=1e-3):
    """Largest |got - ref| / stated std over the velocity components (0 where both agree exactly)."""
    std = np.sqrt(np.maximum(np.einsum("...ii->...i", cov), 0.0))
    d = np.abs(got - ref)
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.where(d == 0, 0.0, d / std)
    return float(np.nanmax(r)) if r.size else 0.0


def compare(path):
    ref = np.load(path)
    res = cases()
    ok = True
    for name, r in res.items():
        exact = name.startswith(("pl_numpy", "lp_numpy"))
        worst = []
        for f in FIELDS:
            a, b = np.asarray(getattr(r, f)), ref[f"{name}.{f}"]
            if a.shape != b.shape or a.dtype != b.dtype:
                worst.append(f"{f}: shape/dtype {a.shape} {a.dtype} != {b.shape} {b.dtype}")
                ok = False
                continue
            if exact or a.dtype == bool:
                same = np.array_equal(a, b, equal_nan=True)
                if not same:
                    ok = False
                    worst.append(f"{f}: not identical (max |d| {np.nanmax(np.abs(a.astype(float) - b)):.3g})")
                continue
            scale = np.nanmax(np.abs(b)) if b.size else 0.0
            rel = float(np.nanmax(np.abs(a - b)) / scale) if scale > 0 else 0.0
            if f == "velocity":
                k = _lateral_ok(a, b, ref[f"{name}.covariance"])
                worst.append(f"velocity {k:.2g} std")
                ok &= k <= 1e-3
            else:
                worst.append(f"{f} {rel:.2g}")
                ok &= rel <= 1e-6 if f not in ("covariance", "axial_std", "principal_std", "var_doppler") else rel <= 1e-3
        print(f"{name:28s} {'identical' if exact and not any(':' in w for w in worst) else '; '.join(worst)}")
    print("EQUIVALENT" if ok else "DIFFERENT")
    return 0 if ok else 1


if __name__ == "__main__":
    cmd, p = sys.argv[1], sys.argv[2]
    sys.exit(save(p) if cmd == "save" else compare(p))
