"""UVP flow mapping with the rhinous API: simulate tracer ensembles, run the chain, compare to truth.

1. A sweep of measurement lines of the seed sensor's upper sub-array (7 elements, 2.5 mm
   pitch, 4 MHz) through a solid-body rotation: along-beam profiles and the flow map.
2. A single-element UVP transducer looking at a wall outlet (Q = 14 L/min): the slow
   converging flow 50-150 mm from it, with a 1 Hz wall filter.

Run: ``.venv/bin/python examples/flow_map.py`` (about 20 s on 2 cores).
"""


import numpy as np

from ultrasound.array import LinearArray, load_probe
from ultrasound.simulate import Firing, PulseTrain, ReceiveWindow, Seeding, SolidBodyRotation, WallSink, ensemble
from ultrasound.uvp import MeasurementLine, UVPSettings, flow_map, max_depth, nyquist_velocity, process_line

c, fs = 1480.0, 16e6

# -- 1. rotation seen by the upper sub-array ------------------------------------------------
upper = load_probe("rhinous-dual-4mhz").upper
prf = 2e3
v_ny = nyquist_velocity(prf, upper.f0, c)
print(f"PRF {prf:g} Hz: Nyquist velocity {v_ny * 1e3:.0f} mm/s, max depth {max_depth(prf, c) * 1e3:.0f} mm")
z = upper.origin[2]
field = SolidBodyRotation(omega=0.5 * v_ny / 0.03, center=(0.05, 0.03, z))   # along-beam 0.5 v_Ny on axis
lines = [MeasurementLine(upper, theta=t, first_gate=0.035, gate_spacing=3e-3, gate_length=3e-3, n_gates=11)
         for t in np.deg2rad([-5.0, 0.0, 5.0])]
rfs = [ensemble(upper, field, window=ReceiveWindow(c, fs, 1600), pulses=PulseTrain(128, prf=prf),
                seeding=Seeding(([0.015, -0.045, z - 0.0015], [0.085, 0.045, z + 0.0015]), density=2e8),
                firing=Firing(theta=ln.theta), snr_db=20.0, rng=i).rf for i, ln in enumerate(lines)]
fm = flow_map(rfs, lines, UVPSettings(prf=prf, c=c, fs=fs))
truth = np.einsum("gk,gk->g", field(fm.centroids), fm.principal_direction)   # where the volumes are
err = np.sqrt(np.mean((fm.principal - truth) ** 2)) / np.sqrt(np.mean(truth**2))
print(f"rotation: {fm.valid.sum()}/{fm.valid.size} valid gates, RMS error of the measured component "
      f"{100 * err:.2f} %, predicted std {100 * np.median(fm.principal_std) / np.sqrt(np.mean(truth**2)):.2f} %")
print(f"  vector fit conditioning (lateral/axial noise ratio): median {np.median(fm.condition):.0f} "
      f"-> {fm.flagged.mean():.0%} of the gates flagged (a 7 x 1 mm sparse aperture cannot resolve lateral flow)")

# -- 2. wall outlet, narrow-beam transducer ----------------------------------------------------
probe = LinearArray(1, 1e-3, 4e6, element_width=5e-3, name="uvp-5mm")
q = 14e-3 / 60.0                                                # 14 L/min in m^3/s
sink = WallSink(q, outlet=(0.2, 0.0, 0.0), wall_normal=(-1.0, 0.0, 0.0))
line = MeasurementLine(probe, first_gate=0.05, gate_spacing=10e-3, gate_length=1.5e-3, n_gates=11)
ens = ensemble(probe, sink, window=ReceiveWindow(c, fs, 3400), pulses=PulseTrain(512, prf=1e3),
               seeding=Seeding(([0.02, -0.025, -0.001], [0.2, 0.025, 0.001]), density=5e8), snr_db=20.0, rng=7)
res = process_line(ens.rf, line, UVPSettings(prf=1e3, c=c, fs=fs, clutter="regression", cutoff=1.0))
print("sink, Q = 14 L/min: distance from outlet (mm), measured / true speed toward it (mm/s)")
for d, v, t in zip(0.2 - line.ranges, res.axial, WallSink.speed(q, 0.2 - line.ranges)):
    print(f"  {d * 1e3:5.0f}   {v * 1e3:6.2f} / {t * 1e3:6.2f}   ({100 * (v / t - 1):+.1f} %)")
