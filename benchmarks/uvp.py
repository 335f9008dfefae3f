"""Real-time factor of the UVP chain: 7 channels x 256 gates x 64-pulse ensembles at PRF 4 kHz.

Chain per ensemble: gated quadrature demodulation of the RF, regression wall filter
(order 2), Loupas 2D autocorrelation, validity and the weighted least-squares vector fit
with covariance, recalibrated per gate (``covariance="calibrated"``, the default; also
timed with ``"model"``, the uncalibrated ``(A^T W A)^+``). Input: echoes of tracer
particles in a uniform flow simulated at SNR 20 dB and quantised to int16, so every gate is
valid and fitted. Three implementations, timed in the same run on the same data:

* ``fused``: :class:`ultrasound.uvp.LineProcessor` (numba), set up once per line, called
  on int16 RF as the acquisition device delivers it (and on float32), on all numba
  threads and on one (the one-thread figure is the steadier one on a shared machine: a
  parallel call waits for its slowest thread, and a thread that loses its core to another
  process costs a scheduler time slice, several ms);
* ``process_line`` numba: the general chain (demodulated IQ cube, then the filter and
  estimators; accepts every option);
* ``numpy``: the same chain in plain numpy (``process_line(..., backend="numpy")``), the
  reference the speed-ups are quoted against.

The measurement-volume sensitivities (:func:`ultrasound.uvp.effective_rows`) depend only on
the geometry; they are computed once per line and timed separately. Real time = n_pulses /
PRF (16 ms for 64 pulses at 4 kHz). Writes ``benchmarks/results/uvp.json`` with the
median and best times, the real-time factors, the ratios to numpy, the agreement of the
fused chain with numpy and the load average during the run.

Run: ``.venv/bin/python benchmarks/uvp.py [--repeat N]``
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numba
import numpy as np

from acquisition.progress import QUIET_HELP, Progress
from ultrasound.array import load_probe
from ultrasound.simulate import PulseTrain, ReceiveWindow, Seeding, ensemble
from ultrasound.simulate.flow import Uniform
from ultrasound.uvp import LineProcessor, MeasurementLine, UVPSettings, effective_rows, max_depth, process_line

C, FS, PRF, N_PULSES, N_GATES = 1480.0, 16e6, 4e3, 64, 256


def timed(fn, repeat, progress=None, name="repeats"):
    times = []
    for _ in (progress or Progress(quiet=True)).iter(range(repeat), name, unit="call"):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return float(np.min(times)), float(np.median(times))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=200)
    ap.add_argument("--quiet", action="store_true", help=QUIET_HELP)
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "uvp.json"))
    args = ap.parse_args(argv)

    arr = load_probe("rhinous-dual-4mhz").upper
    spacing = 0.6e-3
    line = MeasurementLine(arr, first_gate=0.01, gate_spacing=spacing, gate_length=0.6e-3, n_gates=N_GATES)
    assert line.ranges[-1] < max_depth(PRF, C)
    n_samples = int(2 * (line.ranges[-1] + 0.01) / C * FS)
    # echoes of tracer particles in a uniform flow (SNR 20 dB), quantised as a 16-bit front end delivers
    # them: every gate is valid, so the timing includes the vector fit of every gate (white noise would
    # be invalid everywhere and skip most of it)
    zu = float(arr.origin[2])
    ens = ensemble(arr, Uniform((0.05, 0.02, 0.0)), window=ReceiveWindow(C, FS, n_samples),
                   pulses=PulseTrain(N_PULSES, prf=PRF),
                   seeding=Seeding(([0.005, -0.06, zu - 0.0015], [0.18, 0.06, zu + 0.0015]), density=1e8), rng=0,
                   snr_db=20)
    rf16 = np.round(ens.rf * (20000.0 / np.abs(ens.rf).max())).astype(np.int16)
    rf32 = rf16.astype(np.float32)
    load0 = os.getloadavg()
    t = time.perf_counter()
    rows = effective_rows(line, C, return_centroids=True)
    t_rows = time.perf_counter() - t
    settings = UVPSettings(prf=PRF, c=C, fs=FS, clutter="regression", clutter_order=2, estimator="loupas")
    t = time.perf_counter()
    fused = LineProcessor(line, settings, n_samples=n_samples, n_pulses=N_PULSES, rows=rows)
    t_setup = time.perf_counter() - t
    ref = LineProcessor(line, settings.replace(backend="numpy"), n_samples=n_samples, n_pulses=N_PULSES, rows=rows)
    model = LineProcessor(line, settings.replace(covariance="model"), n_samples=n_samples, n_pulses=N_PULSES,
                          rows=rows)
    model(rf16)
    a, b = fused(rf16), ref(rf16)                                   # JIT warm-up / cache load + agreement
    fused(rf32)
    process_line(rf32, line, settings, rows=rows)
    agree = {
        "f_doppler_max_abs_hz": float(np.max(np.abs(a.f_doppler - b.f_doppler))),
        "velocity_max_abs_m_s": float(np.max(np.abs(a.velocity - b.velocity))),
        "channel_valid_equal": bool(np.array_equal(a.channel_valid, b.channel_valid)),
        "gates_valid_fraction": float(np.mean(a.valid)),
    }
    realtime = N_PULSES / PRF
    prog = Progress(quiet=args.quiet)
    best_f16, med_f16 = timed(lambda: fused(rf16), args.repeat, prog, "fused int16")
    best_f32, med_f32 = timed(lambda: fused(rf32), args.repeat, prog, "fused float32")
    best_m16, med_m16 = timed(lambda: model(rf16), args.repeat, prog, "fused int16, model covariance")
    n_threads = numba.get_num_threads()
    numba.set_num_threads(1)
    best_f1, med_f1 = timed(lambda: fused(rf16), args.repeat, prog, "fused int16, 1 thread")
    numba.set_num_threads(n_threads)
    best_pl, med_pl = timed(lambda: process_line(rf32, line, settings, rows=rows),
                            max(5, args.repeat // 20), prog, "process_line numba")
    best_np, med_np = timed(lambda: ref(rf16), max(3, args.repeat // 40), prog, "numpy reference")
    load1 = os.getloadavg()
    rf_rate = arr.n_elements * n_samples * PRF
    lo, hi = fused.samples_used
    res = {
        "benchmark": "uvp chain: gated demodulation + regression wall filter (order 2) + Loupas + WLS vector fit",
        "channels": arr.n_elements, "gates": N_GATES, "pulses": N_PULSES, "prf_hz": PRF, "fs_hz": FS,
        "rf_samples_per_pulse": n_samples, "rf_samples_read_per_pulse": hi - lo, "real_time_s": realtime,
        "fused_int16_best_s": best_f16, "fused_int16_median_s": med_f16,
        "fused_float32_best_s": best_f32, "fused_float32_median_s": med_f32,
        "fused_int16_model_covariance_best_s": best_m16, "fused_int16_model_covariance_median_s": med_m16,
        "real_time_factor_fused_int16_model_covariance": realtime / med_m16,
        "fused_int16_1thread_best_s": best_f1, "fused_int16_1thread_median_s": med_f1,
        "process_line_numba_best_s": best_pl, "process_line_numba_median_s": med_pl,
        "numpy_best_s": best_np, "numpy_median_s": med_np,
        "real_time_factor_fused_int16": realtime / med_f16,
        "real_time_factor_fused_float32": realtime / med_f32,
        "real_time_factor_fused_int16_1thread": realtime / med_f1,
        "real_time_factor_process_line_numba": realtime / med_pl,
        "real_time_factor_numpy": realtime / med_np,
        "speedup_fused_int16_vs_numpy": med_np / med_f16,
        "speedup_process_line_numba_vs_numpy": med_np / med_pl,
        "agreement_fused_vs_numpy": agree,
        "rf_input_rate_samples_per_s": rf_rate,
        "effective_rows_once_s": t_rows, "line_processor_setup_once_s": t_setup,
        "target_real_time_factor": 50.0,
        "load_average_before_after": [load0[0], load1[0]],
        "cpus": os.cpu_count(), "machine": platform.processor() or platform.machine(),
        "numba_threads": n_threads, "numba_threading_layer": numba.threading_layer(),
    }
    print(f"UVP chain, {arr.n_elements} ch x {N_GATES} gates x {N_PULSES} pulses at {PRF:g} Hz "
          f"(real time {realtime * 1e3:.1f} ms, {n_samples} RF samples/pulse, {rf_rate / 1e6:.0f} M samples/s)")
    print(f"  fused int16   : {med_f16 * 1e3:8.3f} ms  -> {realtime / med_f16:7.1f} x real time "
          f"(best {realtime / best_f16:.1f} x; {n_threads} numba threads, {numba.threading_layer()})")
    print(f"  fused float32 : {med_f32 * 1e3:8.3f} ms  -> {realtime / med_f32:7.1f} x real time")
    print(f"  fused int16, covariance='model' (no calibration): {med_m16 * 1e3:8.3f} ms  -> "
          f"{realtime / med_m16:7.1f} x real time (best {realtime / best_m16:.1f} x)")
    print(f"  fused int16, 1 thread: {med_f1 * 1e3:8.3f} ms  -> {realtime / med_f1:7.1f} x real time "
          f"(best {realtime / best_f1:.1f} x)")
    print(f"  process_line  : {med_pl * 1e3:8.3f} ms  -> {realtime / med_pl:7.1f} x real time (numba)")
    print(f"  numpy         : {med_np * 1e3:8.3f} ms  -> {realtime / med_np:7.1f} x real time")
    print(f"  fused / numpy speed-up {med_np / med_f16:.0f} x; agreement {agree}")
    print(f"  once per line: geometry {t_rows * 1e3:.0f} ms, tables {t_setup * 1e3:.0f} ms; "
          f"load average {load0[0]:.1f} -> {load1[0]:.1f} on {os.cpu_count()} CPUs")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=2) + "\n")
    print(f"  wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
