"""Throughput of the TFM back ends (not a test).

Two workloads (issue 2):

A  64 elements, pitch 0.3 mm, 5 MHz, fs 40 MHz, 2000 samples, 200 x 200 grid
   (lateral -9.6..9.6 mm, depth 5..35 mm)
B  the seed sensor's 7-element sub-array (rhinous-dual-8mhz upper, pitch 2.5 mm), fs 40 MHz,
   1500 samples, 128 x 128 grid (lateral -8..8 mm, depth 3..25 mm)

Data: simulated full-matrix capture of 5 point scatterers (``ultrasound.simulate``), real
float32 RF, full aperture, linear interpolation, no envelope inside the timed call. Each
back end is called once outside the timing (JIT compile, OpenCL build), then the back ends
are timed in interleaved rounds (this machine's speed drifts over minutes) and the median
over all calls is reported. Throughput = pixels x transmits x receives / time.

Usage::

    python benchmarks/imaging.py [--out benchmarks/results/imaging.json] [--rounds 5]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path

import numpy as np

from acquisition.progress import QUIET_HELP, Progress
from ultrasound.array import LinearArray, load_probe
from ultrasound.imaging import BACKENDS, tfm
from ultrasound.simulate import ReceiveWindow, full_matrix

C = 1480.0
FS = 40e6


def workload(name: str):
    """(array, data, grid) of workload ``A`` or ``B``."""
    if name == "A":
        arr = LinearArray(64, 0.3e-3, 5e6, element_width=0.27e-3, name="A64")
        grid = arr.plane_grid(np.linspace(-9.6e-3, 9.6e-3, 200), np.linspace(5e-3, 35e-3, 200))
        n_s = 2000
        scat = [[0.010, -0.004, 0.0], [0.015, 0.002, 0.0], [0.020, 0.0, 0.0],
                [0.025, 0.005, 0.0], [0.030, -0.006, 0.0]]
    else:
        arr = load_probe("rhinous-dual-8mhz").upper
        grid = arr.plane_grid(np.linspace(-8e-3, 8e-3, 128), np.linspace(3e-3, 25e-3, 128))
        n_s = 1500
        o = np.asarray(arr.origin)
        scat = [o + [x, y, 0.0] for x, y in ((0.006, -0.003), (0.010, 0.002), (0.014, 0.0),
                                             (0.018, 0.004), (0.022, -0.005))]
    data = full_matrix(arr, np.asarray(scat, float), window=ReceiveWindow(C, FS, n_s), snr_db=40.0, rng=1)
    return arr, data, grid


def _time(fn) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def bench(name: str, backends, rounds: int, budget_s: float, progress: Progress | None = None) -> dict:
    arr, data, grid = workload(name)
    n_pix = grid.shape[0] * grid.shape[1]
    pairs = n_pix * arr.n_elements ** 2
    calls = {b: (lambda b=b: tfm(data, arr, grid, c=C, fs=FS, backend=b)) for b in backends}
    first, images = {}, {}
    for b, fn in calls.items():
        t = time.perf_counter()
        images[b] = fn()
        first[b] = time.perf_counter() - t
    # repeats per round so that one round of the fastest back end takes ~budget / rounds
    reps = {b: max(1, min(200, int(budget_s / rounds / max(first[b], 1e-4)))) for b in backends}
    for b in backends:  # a second timed call gives a better repeat estimate than the JIT call
        reps[b] = max(1, min(200, int(budget_s / rounds / max(_time(calls[b]), 1e-4) / len(backends))))
    times = {b: [] for b in backends}
    for _ in (progress or Progress(quiet=True)).iter(range(rounds), f"workload {name}: rounds", unit="round"):
        for b in backends:
            times[b].extend(_time(calls[b]) for _ in range(reps[b]))
    ref = images.get("numpy")
    out = {"workload": name, "n_elements": arr.n_elements, "pitch_m": float(arr.pitch),
           "n_samples": int(data.shape[-1]), "grid": list(grid.shape[:-1]), "fs_hz": FS,
           "pixel_pairs": int(pairs), "backends": {}}
    t_np = statistics.median(times["numpy"]) if "numpy" in times else None
    for b in backends:
        med = statistics.median(times[b])
        rec = {"median_s": med, "min_s": min(times[b]), "max_s": max(times[b]), "calls": len(times[b]),
               "first_call_s": first[b], "gpairs_per_s": pairs / med / 1e9,
               "speedup_vs_numpy": (t_np / med) if t_np else None}
        if ref is not None:
            rec["max_abs_diff_vs_numpy_rel_peak"] = float(np.abs(images[b] - ref).max() / np.abs(ref).max())
        out["backends"][b] = rec
        print(f"{name}  {b:7s} median {med * 1e3:9.3f} ms  {rec['gpairs_per_s']:7.3f} G pairs/s  "
              f"x{rec['speedup_vs_numpy'] or float('nan'):7.1f} vs numpy  "
              f"({len(times[b])} calls, first {first[b]:.2f} s, "
              f"diff {rec.get('max_abs_diff_vs_numpy_rel_peak', float('nan')):.1e} of peak)")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="benchmarks/results/imaging.json")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--budget-s", type=float, default=20.0, help="approximate timed seconds per workload")
    ap.add_argument("--workloads", nargs="+", default=["A", "B"], choices=["A", "B"])
    ap.add_argument("--backends", nargs="+", default=list(BACKENDS), choices=list(BACKENDS))
    ap.add_argument("--quiet", action="store_true", help=QUIET_HELP)
    args = ap.parse_args(argv)
    if "numpy" not in args.backends:
        args.backends = ["numpy"] + args.backends
    import numba

    from ultrasound.imaging._opencl import device_name
    meta = {"python": platform.python_version(), "numpy": np.__version__, "numba": numba.__version__,
            "numba_threads": numba.get_num_threads(), "cpus": os.cpu_count(),
            "machine": platform.processor() or platform.machine(),
            "opencl_device": device_name() if "opencl" in args.backends else None,
            "loadavg_start": os.getloadavg()}
    print(json.dumps(meta))
    results = {"meta": meta, "workloads": [bench(w, args.backends, args.rounds, args.budget_s,
                                                 Progress(quiet=args.quiet))
                                           for w in args.workloads]}
    meta["loadavg_end"] = os.getloadavg()
    print(f"load average at start {meta['loadavg_start'][0]:.2f}, at end {meta['loadavg_end'][0]:.2f} "
          f"(other processes share the {os.cpu_count()} cores)")
    path = Path(args.out)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(results, indent=2))
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
