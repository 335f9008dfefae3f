"""Vector-velocity accuracy study (issue 3): which probe and transmit can meet 5 % / 3 deg.

Simulated ensembles at SNR 20 dB, PRF 2 kHz, 0.6 v_Ny uniform flow at 29 deg or a solid-body
rotation (omega = 3.1 rad/s, along-beam 0.5 v_Ny), gates at 29-46 mm where the channel-angle
spread is 20-30 deg. For each configuration prints and writes (``benchmarks/results/uvp_vector.json``)
the RMS magnitude and direction errors of the vector fit over the gates and seeds, the median
conditioning figure and the stated lateral standard deviation. Not a test (minutes of simulation);
the tests pin single-seed cases of the same configurations (``tests/ultrasound/test_vector.py``).

Run: ``.venv/bin/python benchmarks/uvp_vector.py [--quick]``
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np

from acquisition.progress import QUIET_HELP, Progress
from ultrasound.array import LinearArray, load_probe
from ultrasound.simulate import Firing, PulseTrain, ReceiveWindow, Seeding, SolidBodyRotation, Uniform, ensemble
from ultrasound.simulate.flow import FlowField
from ultrasound.uvp import MeasurementLine, UVPSettings, effective_rows, nyquist_velocity, process_line
from ultrasound.vector import angle_spread, design_matrix

C, FS, PRF = 1480.0, 16e6, 2e3
SEED = load_probe("rhinous-dual-4mhz").upper
Z = SEED.origin[2]


class Shear(FlowField):
    """Along-beam flow with a lateral gradient, ``V = (v0 - omega y, 0, 0)``: no lateral velocity at all."""

    def __init__(self, v0, omega):
        self.v0, self.omega = float(v0), float(omega)

    def velocity(self, p):
        out = np.zeros(p.shape)
        out[..., 0] = self.v0 - self.omega * p[..., 1]
        return out


def case(progress, name, array, field, n_pulses, seeds, *, focus=0.037, apod=None, geometry="volume",
         first=0.029, n_gates=6, spacing=3e-3, length=3e-3):
    line = MeasurementLine(array, first_gate=first, gate_spacing=spacing, gate_length=length, n_gates=n_gates,
                           focus_range=focus, apodization=None if apod is None else tuple(apod))
    box = ([first - 0.008, -0.03, Z - 0.0015], [first + n_gates * spacing + 0.008, 0.03, Z + 0.0015])
    rows = (effective_rows(line, C, return_centroids=True) if geometry == "volume"
            else design_matrix(line.e_tx(), line.e_rx(), f0=array.f0, c=C))
    n_s = int(2 * (first + n_gates * spacing + 0.01) / C * FS)
    mag, ang, cond, lat_std, lat_err = [], [], [], [], []
    t = time.perf_counter()
    for s in progress.iter(list(seeds), f"{name}, N={n_pulses}", unit="seed"):
        ens = ensemble(array, field, window=ReceiveWindow(C, FS, n_s), pulses=PulseTrain(n_pulses, prf=PRF),
                       seeding=Seeding(box, density=2e8), firing=Firing(focus_range=focus, apodization=apod), rng=s,
                       snr_db=20)
        res = process_line(ens.rf, line, UVPSettings(prf=PRF, c=C, fs=FS), rows=rows)
        vt, vm = field(res.positions), res.velocity
        nt, nm = np.linalg.norm(vt, axis=1), np.linalg.norm(vm, axis=1)
        mag.append(nm / nt - 1)
        ang.append(np.degrees(np.arccos(np.clip(np.sum(vm * vt, 1) / nm / nt, -1, 1))))
        cond.append(res.condition)
        lat_std.append(np.sqrt(res.covariance[:, 1, 1]))
        lat_err.append(vm[:, 1] - vt[:, 1])
    mag, ang = np.concatenate(mag), np.concatenate(ang)
    out = {"case": name, "probe": array.name, "n_elements": array.n_elements, "pitch_m": array.pitch,
           "bandwidth": array.bandwidth, "taper": apod is not None, "focus_m": focus, "geometry": geometry,
           "pulses": n_pulses, "seeds": list(seeds), "gates_per_seed": n_gates,
           "spread_deg": [float(np.degrees(angle_spread(line.e_rx())).min()),
                          float(np.degrees(angle_spread(line.e_rx())).max())],
           "magnitude_rms": float(np.sqrt(np.mean(mag**2))), "magnitude_mean": float(mag.mean()),
           "direction_rms_deg": float(np.sqrt(np.mean(ang**2))),
           "condition_median": float(np.median(np.concatenate(cond))),
           "lateral_std_stated_m_s": float(np.median(np.concatenate(lat_std))),
           "lateral_error_rms_m_s": float(np.sqrt(np.mean(np.concatenate(lat_err) ** 2))),
           "seconds": time.perf_counter() - t}
    print(f"{name:44s} N={n_pulses:3d} cond {out['condition_median']:6.0f}  "
          f"magnitude {100 * out['magnitude_rms']:6.1f} %"
          f"  direction {out['direction_rms_deg']:5.1f} deg  lateral err/std "
          f"{1e3 * out['lateral_error_rms_m_s']:.1f}/{1e3 * out['lateral_std_stated_m_s']:.1f} mm/s", flush=True)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="one seed per case")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "uvp_vector.json"))
    ap.add_argument("--quiet", action="store_true", help=QUIET_HELP)
    args = ap.parse_args(argv)
    s1, s3 = ((1,), (3,)) if args.quick else ((1, 2), (3, 4))
    prog = Progress(quiet=args.quiet)
    vny = nyquist_velocity(PRF, 4e6, C)
    uni = Uniform(0.6 * vny * np.array([math.cos(0.5), math.sin(0.5), 0.0]))
    rot = SolidBodyRotation(0.5 * vny / 0.03, center=(0.038, 0.03, Z))
    dense = LinearArray(32, 0.5e-3, 4e6, element_width=0.45e-3, origin=tuple(SEED.origin), name="dense-32")
    burst = LinearArray(32, 0.5e-3, 4e6, element_width=0.45e-3, bandwidth=0.2, origin=tuple(SEED.origin),
                        name="dense-32-burst")
    seed_burst = LinearArray(7, 2.5e-3, 4e6, element_width=1e-3, bandwidth=0.2, origin=tuple(SEED.origin),
                             name="seed-burst")
    hann32, hann7 = np.hanning(34)[1:-1], np.hanning(9)[1:-1]
    seed_kw = dict(first=0.03, n_gates=8, spacing=2e-3, length=1.5e-3)
    rows = [
        case(prog, "seed, plane wave, volume rows", SEED, uni, 64, s1, focus=None, **seed_kw),
        case(prog, "seed, plane wave, point rows (Eq. A.2)", SEED, uni, 64, s1, focus=None, geometry="point", **seed_kw),
        case(prog, "seed, focused, volume rows", SEED, uni, 64, s1, **seed_kw),
        case(prog, "seed, focused burst + Hann", seed_burst, uni, 64, s1, apod=hann7),
        case(prog, "dense, plane wave, uniform", dense, uni, 64, s1, focus=None),
        case(prog, "dense, focused short pulse, uniform", dense, uni, 64, s1),
        case(prog, "dense, focused short pulse, uniform", dense, uni, 128, s1),
        case(prog, "dense, focused short pulse, rotation", dense, rot, 64, s3),
        case(prog, "dense, focused short pulse, shear +omega", dense, Shear(0.5 * vny, 3.08), 64, s3[:1]),
        case(prog, "dense, focused short pulse, shear -omega", dense, Shear(0.5 * vny, -3.08), 64, s3[:1]),
        case(prog, "dense, focused burst + Hann, uniform", burst, uni, 64, s1, apod=hann32),
        case(prog, "dense, focused burst + Hann, rotation", burst, rot, 64, s3, apod=hann32),
    ]
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"benchmark": "uvp vector accuracy study", "snr_db": 20, "prf_hz": PRF,
                               "cases": rows}, indent=2) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
