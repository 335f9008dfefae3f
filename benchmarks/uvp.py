"""Real-time factor of the UVP chain: 7 channels x 256 gates x 64-pulse ensembles at PRF 4 kHz.

Chain per ensemble (what :func:`ultrasound.uvp.process_line` runs): gated quadrature
demodulation of the RF, regression wall filter, Loupas 2D autocorrelation, validity and
the weighted least-squares vector fit. The measurement-volume sensitivities
(:func:`ultrasound.uvp.effective_rows`) depend only on the geometry; they are computed once
per line and timed separately.

Real time = n_pulses / PRF (16 ms for 64 pulses at 4 kHz). Prints the real-time factor of
the numba chain and of the plain numpy chain measured in the same run and their ratio, and
writes ``benchmarks/results/uvp.json``.

Run: ``.venv/bin/python benchmarks/uvp.py [--repeat N]``
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np

from ultrasound.array import load_probe
from ultrasound.uvp import MeasurementLine, effective_rows, gate_iq, max_depth, process_line

C, FS, PRF, N_PULSES, N_GATES = 1480.0, 16e6, 4e3, 64, 256


def timed(fn, repeat):
    best = np.inf
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        dt = time.perf_counter() - t
        times.append(dt)
        best = min(best, dt)
    return best, float(np.median(times))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=20)
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "uvp.json"))
    args = ap.parse_args(argv)

    arr = load_probe("rhinous-dual-4mhz").upper
    spacing = 0.6e-3
    line = MeasurementLine(arr, first_gate=0.01, gate_spacing=spacing, gate_length=0.6e-3, n_gates=N_GATES)
    assert line.ranges[-1] < max_depth(PRF, C)
    n_samples = int(2 * (line.ranges[-1] + 0.01) / C * FS)
    rng = np.random.default_rng(0)
    rf = rng.standard_normal((N_PULSES, arr.n_elements, n_samples)).astype(np.float32)
    t = time.perf_counter()
    rows = effective_rows(line, C)
    t_rows = time.perf_counter() - t
    kw = dict(prf=PRF, c=C, fs=FS, clutter="regression", clutter_order=2, estimator="loupas", rows=rows)
    process_line(rf, line, backend="numba", **kw)                 # JIT warm-up / cache load
    realtime = N_PULSES / PRF
    best_nb, med_nb = timed(lambda: process_line(rf, line, backend="numba", **kw), args.repeat)
    _, med_demod = timed(lambda: gate_iq(rf, line, c=C, fs=FS, backend="numba"), args.repeat)
    best_np, med_np = timed(lambda: process_line(rf, line, backend="numpy", **kw), max(3, args.repeat // 4))
    res = {
        "benchmark": "uvp chain: gated demodulation + regression wall filter + Loupas + WLS vector fit",
        "channels": arr.n_elements, "gates": N_GATES, "pulses": N_PULSES, "prf_hz": PRF, "fs_hz": FS,
        "rf_samples_per_pulse": n_samples, "real_time_s": realtime,
        "numba_best_s": best_nb, "numba_median_s": med_nb,
        "numpy_best_s": best_np, "numpy_median_s": med_np,
        "real_time_factor_numba": realtime / med_nb, "real_time_factor_numpy": realtime / med_np,
        "speedup_numba_vs_numpy": med_np / med_nb,
        "numba_demodulation_median_s": med_demod,
        "real_time_factor_after_demodulation": realtime / max(med_nb - med_demod, 1e-9),
        "rf_input_rate_samples_per_s": arr.n_elements * n_samples * PRF,
        "effective_rows_once_s": t_rows,
        "target_real_time_factor": 50.0,
        "cpus": os.cpu_count(), "machine": platform.processor() or platform.machine(),
        "numba_threads": int(os.environ.get("NUMBA_NUM_THREADS", os.cpu_count() or 1)),
    }
    print(f"UVP chain, {arr.n_elements} ch x {N_GATES} gates x {N_PULSES} pulses at {PRF:g} Hz "
          f"(real time {realtime * 1e3:.1f} ms, {n_samples} RF samples/pulse)")
    print(f"  numba : {med_nb * 1e3:8.2f} ms  -> {realtime / med_nb:7.1f} x real time")
    print(f"  numpy : {med_np * 1e3:8.2f} ms  -> {realtime / med_np:7.1f} x real time")
    print(f"  numba demodulation alone {med_demod * 1e3:.2f} ms; the rest of the chain "
          f"{(med_nb - med_demod) * 1e3:.2f} ms -> {realtime / max(med_nb - med_demod, 1e-9):.1f} x real time")
    print(f"  numba / numpy speed-up {med_np / med_nb:.1f} x; geometry (effective_rows, once) {t_rows * 1e3:.0f} ms")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=2) + "\n")
    print(f"  wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
