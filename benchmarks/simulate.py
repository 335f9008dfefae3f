"""Cost of the pulse-echo simulator (not a test).

Workloads (the simulator is the engine of the simulated pulser-receiver and of every physics test):

fmc7      7-element sub-array (rhinous-dual-4mhz upper), 5000 point scatterers, fs 40 MHz, 3000 samples
fmc64     64 elements (linear-64-5mhz), 5 point scatterers, fs 40 MHz, 2000 samples
uvp       batched shots for a UVP ensemble: 64 shots x 5000 moving particles, 7 receivers, 3000 samples

Each workload is timed with the numba kernels and with a plain numpy implementation of the same
point model (element-centre directivity, spherical spreading, attenuation at f0 for the numpy
version, Gaussian tone burst evaluated analytically) run in the same process; the figure is
echoes (transmit x receive x scatterer) per second and the ratio to numpy. The numpy version
also checks the numba output (relative error printed).

Usage::

    python benchmarks/simulate.py [--out benchmarks/results/simulate.json] [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from pathlib import Path

import numpy as np

from acquisition.progress import QUIET_HELP, Progress
from ultrasound.array import load_probe
from ultrasound.medium import Medium
from ultrasound.simulate import ReceiveWindow, full_matrix, pulse_sigma_f, transmit

C = 1480.0
FS = 40e6
NO_ATTENUATION = Medium(C, 0.0)


def numpy_fmc(array, pos, *, n_samples, tx_delays=None, n_sigma=4.0):
    """The point-scatterer model in plain numpy: (n_tx, n_rx, n_samples), or one shot if tx_delays."""
    el = array.positions
    d = pos[None, :, :] - el[:, None, :]                       # (n_el, n_sc, 3)
    r = np.linalg.norm(d, axis=-1)
    lam = C / array.f0
    sin_t = (d @ np.asarray(array.axis)) / r
    cos_t = (d @ np.asarray(array.normal)) / r
    D = np.sinc(array.element_width * sin_t / lam) * np.clip(cos_t, 0, None)
    sig_t = 1.0 / (2 * np.pi * pulse_sigma_f(array.f0, array.bandwidth))
    t = np.arange(n_samples) / FS
    n = array.n_elements
    out = np.zeros((n, n, n_samples))
    for i in range(n):
        tau = (r[i][None, :] + r) / C + (0.0 if tx_delays is None else tx_delays[i])   # (n_rx, n_sc)
        amp = D[i][None, :] * D / (r[i][None, :] * r)
        for j in range(n):
            for k in range(pos.shape[0]):
                lo = max(int((tau[j, k] - n_sigma * sig_t) * FS), 0)
                hi = min(int((tau[j, k] + n_sigma * sig_t) * FS) + 2, n_samples)
                if lo >= hi:
                    continue
                x = t[lo:hi] - tau[j, k]
                out[i, j, lo:hi] += amp[j, k] * np.exp(-0.5 * (x / sig_t) ** 2) * np.cos(2 * np.pi * array.f0 * x)
    return out if tx_delays is None else out.sum(axis=0)


def _median_time(fn, repeats, progress, name):
    ts = []
    for _ in progress.iter(range(repeats), name, unit="repeat"):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="benchmarks/results/simulate.json")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--quiet", action="store_true", help=QUIET_HELP)
    args = ap.parse_args(argv)
    prog = Progress(quiet=args.quiet)
    rng = np.random.default_rng(0)
    sub = load_probe("rhinous-dual-4mhz").upper
    a64 = load_probe("linear-64-5mhz")
    o = np.asarray(sub.origin)

    def cloud(n, centre, half):
        return centre + rng.uniform(-1, 1, (n, 3)) * half

    pts7 = cloud(5000, o + [0.05, 0.0, 0.0], [0.02, 0.01, 0.002])
    pts64 = cloud(5, np.array([0.02, 0.0, 0.0]), [0.01, 0.008, 0.0])
    shots = np.stack([pts7 + [0.0, 1e-5 * s, 0.0] for s in range(64)])
    zero = np.zeros(sub.n_elements)
    w3000, w2000 = ReceiveWindow(C, FS, 3000), ReceiveWindow(C, FS, 2000)
    cases = {
        "fmc7": (lambda: full_matrix(sub, pts7, window=w3000, medium=NO_ATTENUATION),
                 lambda: numpy_fmc(sub, pts7, n_samples=3000), 49 * 5000, 1),
        "fmc64": (lambda: full_matrix(a64, pts64, window=w2000, medium=NO_ATTENUATION),
                  lambda: numpy_fmc(a64, pts64, n_samples=2000), 64 * 64 * 5, 1),
        "uvp": (lambda: transmit(sub, zero, shots, window=w3000, medium=NO_ATTENUATION),
                lambda: numpy_fmc(sub, shots[0], n_samples=3000, tx_delays=zero), 49 * 5000 * 64, 64),
    }
    results = {}
    for name, (fast, ref, echoes, ref_fraction) in cases.items():
        y = fast()                                   # JIT warm-up outside the timing
        t_fast = _median_time(fast, args.repeats, prog, f"{name} numba")
        t0 = time.perf_counter()
        y_ref = ref()                                # numpy: one run (one shot for "uvp")
        t_ref = (time.perf_counter() - t0) * ref_fraction
        first = y if name != "uvp" else y[0]
        err = float(np.max(np.abs(first - y_ref)) / np.max(np.abs(y_ref)))
        results[name] = {"time_s": t_fast, "numpy_time_s": t_ref, "echoes": echoes,
                         "echoes_per_s": echoes / t_fast, "ratio_to_numpy": t_ref / t_fast,
                         "max_rel_diff_vs_numpy": err}
        print(f"{name:6s} numba {t_fast * 1e3:9.1f} ms  {echoes / t_fast / 1e6:8.2f} M echoes/s   "
              f"numpy {t_ref:8.2f} s{' (64 x one shot)' if ref_fraction > 1 else ''}   ratio {t_ref / t_fast:7.1f}x   "
              f"max rel diff {err:.1e}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"machine": platform.machine(), "processor": platform.processor(),
                               "results": results}, indent=2) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
