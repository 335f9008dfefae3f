"""Pulse-echo forward model of the phased-array sensor (linear acoustics, numba-accelerated).

The ground truth of the imaging, Doppler and fusion tests and the engine of the simulated
pulser-receiver. See ``docs/simulator.md`` for the physics and its sources.

Public API
----------
tone_burst(f0, bandwidth, fs, *, n_sigma=4.0) -> (t, p)
time_axis(n_samples, fs, t0=0.0) -> t
ReceiveWindow(c, fs, n_samples, t0=0.0): sound speed, sampling and time window of every A-scan
full_matrix(array, scatterers, amplitudes=None, *, window, ...) -> (n_tx, n_rx, n_samples)
transmit(array, delays, scatterers, amplitudes=None, *, window, apodization=None, ...) -> (..., n_rx, n_samples)
add_noise(data, snr_db, *, rng=None), signal_level(data)
mesh_scatterers(vertices, faces, *, spacing, ...) -> SurfaceScatterers
plane_mesh(center, normal, size), debris_slug(size, *, position, roughness, seed)
ensemble(array, field, *, window, pulses, seeding, firing=Firing(), ...) -> Ensemble, with
PulseTrain(n_pulses, prf=None, stagger=None), Seeding(region, density=None, n_particles=None),
Firing(theta=0.0, focus_range=None, apodization=None, element=None) and the flow fields

Examples
--------
>>> from ultrasound.array import load_probe
>>> from ultrasound.simulate import ReceiveWindow, full_matrix
>>> sensor = load_probe("rhinous-dual-4mhz")
>>> data = full_matrix(sensor.upper, [[0.04, 0.002, 0.0085]], window=ReceiveWindow(1482.0, 40e6, 3000))
>>> data.shape
(7, 7, 3000)
"""

from .forward import ReceiveWindow, add_noise, full_matrix, signal_level, transmit
from .pulse import attenuated_pulse, pulse_sigma_f, pulse_sigma_t, time_axis, tone_burst
from .scene import (SurfaceScatterers, debris_slug, mesh_scatterers, plane_mesh,
                    reflection_coefficient)

__all__ = ["tone_burst", "time_axis", "ReceiveWindow", "full_matrix", "transmit", "add_noise", "signal_level",
           "attenuated_pulse", "pulse_sigma_f", "pulse_sigma_t", "SurfaceScatterers",
           "mesh_scatterers", "plane_mesh", "debris_slug", "reflection_coefficient"]

# UVP flow ensembles (issue 3, ultrasound/simulate/flow.py)
from .flow import (Ensemble, Firing, FlowField, PoiseuillePipe, PulseTrain, RoundJet, Seeding,  # noqa: E402
                   SolidBodyRotation, Uniform, WallSink, WallSinks, advect, ensemble, pulse_times)

__all__ += ["ensemble", "Ensemble", "PulseTrain", "Seeding", "Firing", "FlowField", "Uniform",
            "SolidBodyRotation", "PoiseuillePipe", "WallSink", "WallSinks", "RoundJet", "advect", "pulse_times"]
