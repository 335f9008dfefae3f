"""``rhinous uvp``: UVP flow maps from simulated ensembles (HDF5, quiver PNG, error summary).

``rhinous uvp --simulate uniform|rotation|pipe|sink --out DIR`` simulates tracer-particle
ensembles for a known flow field, runs the UVP chain (:mod:`ultrasound.uvp`) and writes

* ``DIR/flow_map.h5``: datasets ``positions`` (nominal gates, m), ``centroids``
  (measurement-volume centres, m; the truth is evaluated there), ``velocity`` (m/s), ``covariance``
  ((m/s)^2), ``axial``/``axial_std`` (m/s, along each line, + away from the probe),
  ``principal``/``principal_std`` (m/s) with ``principal_direction`` (the component the
  channels determine best), ``valid``, ``flagged``, ``condition``, ``line_index``,
  ``theta`` (rad), and ``truth/velocity``, ``truth/principal``; every dataset has a
  ``unit`` attribute; the root holds the scenario and acquisition parameters.
* ``DIR/flow_map.png``: quiver plot of the measured (and true) best-determined components.
* ``DIR/summary.json``: error figures against the known field.

Scenarios: ``uniform`` and ``rotation`` use the seed sensor's upper sub-array
(``rhinous-dual-4mhz``) with a sweep of steered lines; ``pipe`` (Poiseuille, 60 deg Doppler
angle) and ``sink`` (wall outlet, Q = 14 L/min, 50-150 mm from it) use a narrow-beam
single-element UVP transducer (5 mm, 4 MHz), since their truth varies across the beam.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from ultrasound import ParameterError
from ultrasound.array import LinearArray, load_probe
from ultrasound.simulate import PoiseuillePipe, SolidBodyRotation, Uniform, WallSink, ensemble
from ultrasound.uvp import MeasurementLine, flow_map, nyquist_velocity

SCENARIOS = ("uniform", "rotation", "pipe", "sink")
C, FS = 1480.0, 16e6


def _scenario(name: str, n_pulses: int | None):
    """Probe, field, lines, acquisition and processing settings of a named scenario."""
    if name in ("uniform", "rotation"):
        arr = load_probe("rhinous-dual-4mhz").upper
        z = arr.origin[2]
        prf = 2e3
        vny = nyquist_velocity(prf, arr.f0, C)
        if name == "uniform":
            field = Uniform(0.6 * vny * np.array([math.cos(0.5), math.sin(0.5), 0.0]))
        else:
            field = SolidBodyRotation(0.5 * vny / 0.03, center=(0.05, 0.03, z))
        lines = [MeasurementLine(arr, theta=t, first_gate=0.035, gate_spacing=3e-3, gate_length=3e-3, n_gates=11)
                 for t in np.deg2rad([-10.0, -5.0, 0.0, 5.0, 10.0])]
        region = ([0.015, -0.045, z - 0.0015], [0.085, 0.045, z + 0.0015])
        return dict(array=arr, field=field, lines=lines, prf=prf, n_pulses=n_pulses or 128, n_samples=1600,
                    region=region, density=2e8, process=dict())
    arr = LinearArray(1, 1e-3, 4e6, element_width=5e-3, name="uvp-5mm")
    if name == "pipe":
        alpha = math.radians(60.0)
        r_pipe = 0.015
        field = PoiseuillePipe(0.25, r_pipe, center=(0.06, 0.0, 0.0), axis=(math.cos(alpha), math.sin(alpha), 0.0))
        chord = r_pipe / math.sin(alpha)
        lines = [MeasurementLine(arr, first_gate=0.06 - chord, gate_spacing=0.75e-3, gate_length=1e-3,
                                 n_gates=int(2 * chord / 0.75e-3) + 1)]
        return dict(array=arr, field=field, lines=lines, prf=2e3, n_pulses=n_pulses or 512, n_samples=1700,
                    region=([0.035, -0.025, -0.00075], [0.085, 0.025, 0.00075]), density=2e9, process=dict())
    if name == "sink":
        field = WallSink(14e-3 / 60.0, outlet=(0.2, 0.0, 0.0), wall_normal=(-1.0, 0.0, 0.0))
        lines = [MeasurementLine(arr, first_gate=0.05, gate_spacing=5e-3, gate_length=1.5e-3, n_gates=21)]
        n = n_pulses or 512
        # the 1 Hz wall filter the slow far field needs, or the lowest the ensemble allows
        cutoff = max(1.0, 0.45 * 1e3 / n)
        return dict(array=arr, field=field, lines=lines, prf=1e3, n_pulses=n, n_samples=3400,
                    region=([0.02, -0.025, -0.001], [0.2, 0.025, 0.001]), density=5e8, process=dict(cutoff=cutoff))
    raise ParameterError(f"--simulate {name!r}; choose one of {', '.join(SCENARIOS)}")


def run_simulation(name: str, *, snr_db: float = 20.0, seed: int = 0, n_pulses: int | None = None):
    """Simulate and process one scenario; returns ``(flow_map, truth, meta)``."""
    sc = _scenario(name, n_pulses)
    rfs = []
    for i, line in enumerate(sc["lines"]):
        ens = ensemble(sc["array"], sc["field"], n_pulses=sc["n_pulses"], prf=sc["prf"], c=C, fs=FS,
                       n_samples=sc["n_samples"], region=sc["region"], density=sc["density"], theta=line.theta,
                       snr_db=snr_db, rng=seed + i)
        rfs.append(ens.rf)
    fm = flow_map(rfs, sc["lines"], prf=sc["prf"], c=C, fs=FS, **sc["process"])
    v_true = sc["field"](fm.centroids)              # the field where each gate's volume is
    truth = {"velocity": v_true, "principal": np.einsum("gk,gk->g", v_true, fm.principal_direction),
             "axial": np.array([v_true[i] @ sc["lines"][fm.line_index[i]].direction for i in range(len(v_true))])}
    meta = {"scenario": name, "probe": sc["array"].name, "n_elements": sc["array"].n_elements,
            "f0_hz": float(sc["array"].f0), "prf_hz": sc["prf"], "fs_hz": FS, "c_m_s": C,
            "n_pulses": sc["n_pulses"], "snr_db": snr_db, "seed": seed, "n_lines": len(sc["lines"]),
            "nyquist_velocity_m_s": nyquist_velocity(sc["prf"], sc["array"].f0, C)}
    return fm, truth, meta


def summary(fm, truth, meta) -> dict:
    """Error figures of a simulated flow map against its known field."""
    ok = fm.valid
    out = dict(meta)
    out["n_gates"] = int(fm.valid.size)
    out["n_valid"] = int(ok.sum())
    out["fraction_flagged"] = float(np.mean(fm.flagged))
    t = truth["principal"][ok]
    m = fm.principal[ok]
    if ok.any():
        scale = float(np.sqrt(np.mean(t**2))) or 1.0
        out["principal_rms_error_rel"] = float(np.sqrt(np.mean((m - t) ** 2)) / scale)
        out["principal_max_error_rel"] = float(np.max(np.abs(m - t)) / scale)
        out["principal_std_predicted_rel"] = float(np.median(fm.principal_std[ok]) / scale)
        line0 = fm.theta[ok] == 0.0
        if line0.any():
            ta, ma = truth["axial"][ok][line0], fm.axial[ok][line0]
            out["along_beam_rms_error_rel_theta0"] = float(np.sqrt(np.mean((ma - ta) ** 2)) /
                                                          (float(np.sqrt(np.mean(ta**2))) or 1.0))
    good = ok & ~fm.flagged
    out["n_vector_gates_well_conditioned"] = int(good.sum())
    if good.any():
        vt, vm = truth["velocity"][good], fm.velocity[good]
        mag_t = np.linalg.norm(vt, axis=1)
        out["vector_magnitude_error_rel_rms"] = float(np.sqrt(np.mean((np.linalg.norm(vm, axis=1) / mag_t - 1) ** 2)))
        cosang = np.sum(vm * vt, axis=1) / (np.linalg.norm(vm, axis=1) * mag_t)
        out["vector_direction_error_deg_rms"] = float(np.degrees(np.sqrt(np.mean(np.arccos(np.clip(cosang, -1, 1)) ** 2))))
    else:
        out["vector_note"] = ("no gate has a usable vector fit (one receive channel, or a single-plane fit with "
                              "condition > 100): the lateral component is not reported as measured; see "
                              "principal_* for the component that is")
    out["median_condition"] = float(np.median(fm.condition[np.isfinite(fm.condition)])) if np.isfinite(fm.condition).any() else None
    return out


def write_hdf5(path: Path, fm, truth, meta) -> None:
    """Write the flow map with units as attributes (atomically: temp file, then rename)."""
    import h5py

    tmp = path.with_suffix(".h5.tmp")
    units = {"positions": "m", "centroids": "m", "velocity": "m/s", "covariance": "(m/s)^2", "axial": "m/s", "axial_std": "m/s",
             "principal": "m/s", "principal_std": "m/s", "principal_direction": "1", "valid": "bool",
             "flagged": "bool", "condition": "1", "line_index": "1", "theta": "rad"}
    with h5py.File(tmp, "w") as f:
        for k, v in meta.items():
            f.attrs[k] = v
        f.attrs["frame"] = "sensor frame: x range, upper sub-array along y (x-y plane)"
        f.attrs["axial_sign"] = "positive away from the probe"
        for name, unit in units.items():
            d = f.create_dataset(name, data=np.asarray(getattr(fm, name)))
            d.attrs["units"] = unit
        g = f.create_group("truth")
        for name, unit in (("velocity", "m/s"), ("principal", "m/s"), ("axial", "m/s")):
            g.create_dataset(name, data=truth[name]).attrs["units"] = unit
    tmp.replace(path)


def quiver_png(path: Path, fm, truth, meta) -> None:
    """Quiver plot (x-y plane, mm) of the measured and true best-determined components."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    p = fm.centroids * 1e3
    d = fm.principal_direction
    meas = fm.principal[:, None] * d * 1e3
    true = truth["principal"][:, None] * d * 1e3
    ok = fm.valid
    fig, ax = plt.subplots(figsize=(7, 5), dpi=110)
    vmax = float(np.max(np.abs(truth["principal"]))) * 1e3 or 1.0
    spacing = float(np.median(np.linalg.norm(np.diff(p, axis=0), axis=1))) if len(p) > 1 else 1.0
    scale = vmax / (0.8 * spacing) * 40.0          # the longest arrow spans 0.8 gate spacing
    ax.quiver(p[:, 0], p[:, 1], true[:, 0], true[:, 1], color="0.7", angles="xy", scale_units="xy",
              scale=scale / 40.0, width=0.006, label="truth (component)")
    ax.quiver(p[ok, 0], p[ok, 1], meas[ok, 0], meas[ok, 1], color="C0", angles="xy", scale_units="xy",
              scale=scale / 40.0, width=0.003, label="measured")
    if (~ok).any():
        ax.plot(p[~ok, 0], p[~ok, 1], "x", color="C3", label="invalid gate")
    ax.set_xlabel("x (range) / mm")
    ax.set_ylabel("y / mm")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title(f"UVP {meta['scenario']}: best-determined velocity component (mm/s)")
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp)
    plt.close(fig)
    tmp.replace(path)


def _run(args) -> int:
    if args.recording:
        raise ParameterError("rhinous uvp RECORDING needs the acquisition readers (issue pending); "
                             "use --simulate for now")
    if not args.simulate:
        raise ParameterError("give --simulate uniform|rotation|pipe|sink")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    fm, truth, meta = run_simulation(args.simulate, snr_db=args.snr, seed=args.seed, n_pulses=args.pulses)
    summ = summary(fm, truth, meta)
    write_hdf5(out / "flow_map.h5", fm, truth, meta)
    quiver_png(out / "flow_map.png", fm, truth, meta)
    (out / "summary.json").write_text(json.dumps(summ, indent=2) + "\n")
    err = summ.get("principal_rms_error_rel")
    print(f"rhinous uvp: {args.simulate}: {summ['n_valid']}/{summ['n_gates']} valid gates, "
          f"RMS error of the measured component {100 * err:.2f} %" if err is not None else
          f"rhinous uvp: {args.simulate}: no valid gate")
    print(f"wrote {out / 'flow_map.h5'}, {out / 'flow_map.png'}, {out / 'summary.json'}")
    return 0


def register(subparsers) -> None:
    """Add ``rhinous uvp`` to the command line."""
    p = subparsers.add_parser("uvp", help="UVP flow map from simulated ensembles (HDF5, PNG, summary.json)")
    p.add_argument("recording", nargs="?", help="a recording (once the acquisition readers land)")
    p.add_argument("--simulate", choices=SCENARIOS, help="simulate a known flow field")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--snr", type=float, default=20.0, help="SNR in dB (default 20)")
    p.add_argument("--seed", type=int, default=0, help="random seed")
    p.add_argument("--pulses", type=int, default=None, help="ensemble length (default per scenario)")
    p.set_defaults(func=_run)
