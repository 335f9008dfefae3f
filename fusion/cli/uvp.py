"""``rhinous uvp``: UVP flow maps from simulated ensembles (HDF5, quiver PNG, error summary).

``rhinous uvp RECORDING --out DIR`` processes a recording of ``rhinous acquire`` (one line per
shot of the device's sequence); ``rhinous uvp --simulate uniform|rotation|pipe|sink --out DIR``
simulates tracer-particle ensembles for a known flow field. Both run the UVP chain
(:mod:`ultrasound.uvp`) and write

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
``--receive both`` (uniform, rotation) receives each upper-array line on all 14 elements of the
sensor: 3-D vectors, still flagged with the seed probe (docs/uvp.md).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from acquisition.files import claim_output_dir, write_json
from acquisition.progress import QUIET_HELP, Progress, as_progress
from ultrasound import ParameterError
from ultrasound.array import LinearArray, load_probe, load_recorded_probe
from ultrasound.simulate import (Firing, PoiseuillePipe, PulseTrain, ReceiveWindow, Seeding, SolidBodyRotation,
                                 Uniform, WallSink, ensemble)
from ultrasound.uvp import MeasurementLine, UVPSettings, flow_map, nyquist_velocity

from ..products.uvp import quiver_png, write_hdf5
from ._paths import usable_out

SCENARIOS = ("uniform", "rotation", "pipe", "sink")
RECEIVE = ("own", "both")
C, FS = 1480.0, 16e6


def _scenario(name: str, n_pulses: int | None, receive: str = "own"):
    """Probe, field, lines, acquisition and processing settings of a named scenario."""
    if receive not in RECEIVE:
        raise ParameterError(f"--receive {receive!r}; choose one of {', '.join(RECEIVE)}")
    if receive == "both" and name not in ("uniform", "rotation"):
        raise ParameterError(f"--receive both needs the dual-plane sensor: scenarios uniform or rotation, "
                             f"not {name!r} (a single-element transducer)")
    if name in ("uniform", "rotation"):
        sensor = load_probe("rhinous-dual-4mhz")
        arr = sensor.upper
        rx = sensor if receive == "both" else None
        z = arr.origin[2]
        prf = 2e3
        vny = nyquist_velocity(prf, arr.f0, C)
        if name == "uniform":
            field = Uniform(0.6 * vny * np.array([math.cos(0.5), math.sin(0.5), 0.0]))
        else:
            field = SolidBodyRotation(0.5 * vny / 0.03, center=(0.05, 0.03, z))
        lines = [MeasurementLine(arr, theta=t, first_gate=0.035, gate_spacing=3e-3, gate_length=3e-3, n_gates=11,
                                 receivers=rx) for t in np.deg2rad([-10.0, -5.0, 0.0, 5.0, 10.0])]
        region = ([0.015, -0.045, z - 0.0015], [0.085, 0.045, z + 0.0015])
        return dict(array=arr, field=field, lines=lines, prf=prf, n_pulses=128 if n_pulses is None else n_pulses, n_samples=1600,
                    region=region, density=2e8, process=dict(), receivers=rx)
    arr = LinearArray(1, 1e-3, 4e6, element_width=5e-3, name="uvp-5mm")
    if name == "pipe":
        alpha = math.radians(60.0)
        r_pipe = 0.015
        field = PoiseuillePipe(0.25, r_pipe, center=(0.06, 0.0, 0.0), axis=(math.cos(alpha), math.sin(alpha), 0.0))
        chord = r_pipe / math.sin(alpha)
        lines = [MeasurementLine(arr, first_gate=0.06 - chord, gate_spacing=0.75e-3, gate_length=1e-3,
                                 n_gates=int(2 * chord / 0.75e-3) + 1)]
        return dict(array=arr, field=field, lines=lines, prf=2e3, n_pulses=512 if n_pulses is None else n_pulses, n_samples=1700,
                    region=([0.035, -0.025, -0.00075], [0.085, 0.025, 0.00075]), density=2e9, process=dict())
    if name == "sink":
        field = WallSink(14e-3 / 60.0, outlet=(0.2, 0.0, 0.0), wall_normal=(-1.0, 0.0, 0.0))
        lines = [MeasurementLine(arr, first_gate=0.05, gate_spacing=5e-3, gate_length=1.5e-3, n_gates=21)]
        n = 512 if n_pulses is None else n_pulses
        # the 1 Hz wall filter the slow far field needs, or the lowest the ensemble allows
        cutoff = max(1.0, 0.45 * 1e3 / n)
        return dict(array=arr, field=field, lines=lines, prf=1e3, n_pulses=n, n_samples=3400,
                    region=([0.02, -0.025, -0.001], [0.2, 0.025, 0.001]), density=5e8, process=dict(cutoff=cutoff))
    raise ParameterError(f"--simulate {name!r}; choose one of {', '.join(SCENARIOS)}")


def run_simulation(name: str, *, snr_db: float = 20.0, seed: int = 0, n_pulses: int | None = None,
                   receive: str = "own", progress=None):
    """Simulate and process one scenario; returns ``(flow_map, truth, meta)``.

    ``receive="both"`` (uniform, rotation): the upper sub-array transmits and all 14 elements of
    the sensor receive, so the vector fit is 3-D (:class:`ultrasound.uvp.MeasurementLine`
    ``receivers``). ``progress`` (:class:`acquisition.progress.Progress`, a
    ``callback(message)`` or None) counts the simulated lines.
    """
    sc = _scenario(name, n_pulses, receive)
    prog = as_progress(progress)
    rfs = []
    for i, line in prog.iter(list(enumerate(sc["lines"])), f"simulate {name}", unit="line"):
        ens = ensemble(sc["array"], sc["field"], window=ReceiveWindow(C, FS, sc["n_samples"]),
                       pulses=PulseTrain(sc["n_pulses"], prf=sc["prf"]),
                       seeding=Seeding(sc["region"], density=sc["density"]), firing=Firing(theta=line.theta),
                       snr_db=snr_db, rng=seed + i, receivers=sc.get("receivers"))
        rfs.append(ens.rf)
    prog.log(f"UVP flow map of {len(rfs)} lines")
    fm = flow_map(rfs, sc["lines"], UVPSettings(prf=sc["prf"], c=C, fs=FS, **sc["process"]))
    v_true = sc["field"](fm.centroids)              # the field where each gate's volume is
    truth = {"velocity": v_true, "principal": np.einsum("gk,gk->g", v_true, fm.principal_direction),
             "axial": np.array([v_true[i] @ sc["lines"][fm.line_index[i]].direction for i in range(len(v_true))])}
    meta = {"scenario": name, "probe": sc["array"].name, "n_elements": sc["array"].n_elements,
            "f0_hz": float(sc["array"].f0), "prf_hz": sc["prf"], "fs_hz": FS, "c_m_s": C,
            "n_pulses": sc["n_pulses"], "snr_db": snr_db, "seed": seed, "n_lines": len(sc["lines"]),
            "receive": receive, "n_rx": sc["lines"][0].n_rx,
            "nyquist_velocity_m_s": nyquist_velocity(sc["prf"], sc["array"].f0, C)}
    return fm, truth, meta


def process_recording(path, *, stream: str = "rf", gate_length: float = 1.5e-3, min_pulses: int = 16,
                      cutoff=None, receive: str = "own", progress=None, probe=None) -> tuple:
    """Flow map of a recording made by ``rhinous acquire`` (the simulated or a real array device).

    Each shot of the device's transmit sequence fires every ``n_shots``-th pulse, so the records of
    one shot form that line's ensemble (PRF = device PRF / n_shots); the firing sub-array's seven
    channels (``receive="own"``, 2-D vectors in its plane) or all 14 channels of the sensor
    (``receive="both"``: :class:`ultrasound.uvp.MeasurementLine` ``receivers``, 3-D vectors) are
    processed with :func:`ultrasound.uvp.flow_map`. Gates of ``gate_length`` m tile the
    recorded range, minus half the aperture and a pulse length at each end. Shots firing both
    sub-arrays at once are skipped (no single-plane line model) and listed in ``meta["skipped"]``.
    ``progress`` (as :func:`run_simulation`) counts the shots.

    Returns ``(flow_map, truth, meta)``; ``truth`` holds NaN unless the recording's scene states a
    uniform particle velocity, which then is the truth at every gate.

    The probe the recording names resolves only to a shipped probe
    (:func:`ultrasound.array.load_recorded_probe`); ``probe`` (a TOML path or shipped name, the
    ``--probe`` option) replaces it. The stream's sampling rate, first-sample time, speed of sound
    and probe come from its RF stream schema (:meth:`acquisition.runfile.StreamView.rf_info`), in recordings written with
    the schema or before it (``settings.fs`` / ``settings.t0``); a recording that lacks one of
    them raises :class:`acquisition.FormatError` naming it.
    """
    from acquisition import open_run

    from ultrasound.array import DualPlaneArray

    if receive not in RECEIVE:
        raise ParameterError(f"receive = {receive!r}; choose one of {', '.join(RECEIVE)}")
    run = open_run(path)
    if stream not in run.streams:
        raise ParameterError(f"{path}: no stream {stream!r}; the recording holds {', '.join(run.streams) or 'none'}")
    view = run[stream]
    attrs = view.attrs
    info = view.rf_info("c_m_s", "probe")
    probe_arg = probe
    probe = load_recorded_probe(info.probe, probe_arg)
    if not isinstance(probe, DualPlaneArray):
        raise ParameterError(f"{path}: probe {str(probe_arg or info.probe)!r} is not a dual-plane probe")
    fs, t0, c = info.fs_hz, info.t0_s, info.c_m_s
    n = len(view)
    shots = attrs.get("scene", {}).get("shots") or [{"subarray": "upper", "theta": 0.0, "focus_range": None}]
    data = view.read()
    t_dev = view.read("t_device")
    meta_rows = [view.metadata(i) for i in range(n)]
    shot_of = np.array([m.get("shot_index", 0) for m in meta_rows])
    scale = np.array([m.get("scale", 1.0) for m in meta_rows], dtype=np.float64)
    ens, lines, prfs, skipped = [], [], [], []
    prog = as_progress(progress)
    for k, shot in prog.iter(list(enumerate(shots)), f"{Path(path).name}: shots", unit="shot"):
        idx = np.flatnonzero(shot_of == k)
        sub = shot.get("subarray", "upper")
        if sub == "both":
            skipped.append({"shot": k, "reason": "fires both sub-arrays"})
            continue
        if idx.size < min_pulses:
            skipped.append({"shot": k, "reason": f"{idx.size} pulses < min_pulses = {min_pulses}"})
            continue
        dt = np.diff(t_dev[idx])
        if not np.all(np.isfinite(dt)) or np.ptp(dt) > 0.01 * np.median(dt):
            skipped.append({"shot": k, "reason": "pulse intervals are not uniform (gap or stagger)"})
            continue
        arr = probe.subarray(sub)
        if receive == "both":
            ch = slice(0, probe.n_channels)
        else:
            ch = slice(0, 7) if sub == "upper" else slice(probe.upper.n_elements, probe.n_channels)
        rf = data[idx][:, ch, :].astype(np.float64) * scale[idx, None, None]
        r_lo = c * t0 / 2 + arr.aperture / 2 + 4 * c / arr.f0
        r_hi = c * (t0 + data.shape[-1] / fs) / 2 - arr.aperture / 2 - 4 * c / arr.f0
        n_gates = int((r_hi - r_lo) // gate_length)
        if n_gates < 1:
            skipped.append({"shot": k, "reason": "the recorded range holds no gate"})
            continue
        lines.append(MeasurementLine(arr, theta=float(shot.get("theta", 0.0)),
                                     focus_range=shot.get("focus_range"), first_gate=r_lo + gate_length / 2,
                                     gate_spacing=gate_length, gate_length=gate_length, n_gates=n_gates,
                                     receivers=probe if receive == "both" else None))
        ens.append(rf)
        prfs.append(1.0 / float(np.median(dt)))
    if not lines:
        raise ParameterError(f"{path}: no shot gives a usable ensemble: {skipped}")
    if np.ptp(prfs) > 1e-6 * max(prfs):
        raise ParameterError(f"{path}: the shots' ensembles have different PRFs {prfs}; process them separately")
    prog.log(f"UVP flow map of {len(lines)} lines")
    fm = flow_map(ens, lines, UVPSettings(prf=prfs[0], c=c, fs=fs, t0=t0, cutoff=cutoff))
    v = (attrs.get("scene", {}).get("particles") or {}).get("velocity")
    v_true = (np.broadcast_to(np.asarray(v, dtype=np.float64), fm.positions.shape) if v is not None
              else np.full(fm.positions.shape, np.nan))
    truth = {"velocity": np.array(v_true), "principal": np.einsum("gk,gk->g", v_true, fm.principal_direction),
             "axial": np.array([v_true[i] @ lines[fm.line_index[i]].direction for i in range(len(v_true))])}
    meta = {"scenario": f"recording {Path(path).name}", "stream": stream, "probe": probe.name,
            "f0_hz": float(probe.upper.f0), "prf_hz": prfs[0], "fs_hz": fs, "c_m_s": c,
            "n_pulses": int(min(e.shape[0] for e in ens)), "n_lines": len(lines),
            "receive": receive, "n_rx": lines[0].n_rx,
            "nyquist_velocity_m_s": nyquist_velocity(prfs[0], probe.upper.f0, c),
            "skipped": json.dumps(skipped)}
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
    if ok.any() and np.all(np.isfinite(t)):
        out["principal_rms_error_m_s"] = float(np.sqrt(np.mean((m - t) ** 2)))
        ta = truth["axial"][ok]
        out["along_beam_rms_error_m_s"] = float(np.sqrt(np.mean((fm.axial[ok] - ta) ** 2)))
        scale = float(np.sqrt(np.mean(t**2)))
        if scale > 1e-9:                      # relative figures only against a moving truth
            out["principal_rms_error_rel"] = float(np.sqrt(np.mean((m - t) ** 2)) / scale)
            out["principal_max_error_rel"] = float(np.max(np.abs(m - t)) / scale)
            out["principal_std_predicted_rel"] = float(np.median(fm.principal_std[ok]) / scale)
        line0 = fm.theta[ok] == 0.0
        if line0.any():
            ta, ma = truth["axial"][ok][line0], fm.axial[ok][line0]
            ref = float(np.sqrt(np.mean(ta**2)))
            if ref > 1e-9:
                out["along_beam_rms_error_rel_theta0"] = float(np.sqrt(np.mean((ma - ta) ** 2)) / ref)
    good = ok & ~fm.flagged
    out["n_vector_gates_well_conditioned"] = int(good.sum())
    if good.any() and np.all(np.isfinite(truth["velocity"][good])):
        vt, vm = truth["velocity"][good], fm.velocity[good]
        mag_t = np.linalg.norm(vt, axis=1)
        out["vector_magnitude_error_rel_rms"] = float(np.sqrt(np.mean((np.linalg.norm(vm, axis=1) / mag_t - 1) ** 2)))
        cosang = np.sum(vm * vt, axis=1) / (np.linalg.norm(vm, axis=1) * mag_t)
        out["vector_direction_error_deg_rms"] = float(np.degrees(np.sqrt(np.mean(np.arccos(np.clip(cosang, -1, 1)) ** 2))))
    else:
        out["vector_note"] = ("no gate has a usable vector fit (one receive channel, or a conditioning figure "
                              "> 100 in every gate): the lateral component is not reported as measured; see "
                              "principal_* for the component that is")
    out["median_condition"] = float(np.median(fm.condition[np.isfinite(fm.condition)])) if np.isfinite(fm.condition).any() else None
    return out


def run(args) -> int:
    if bool(args.recording) == bool(args.simulate):
        raise ParameterError("give a RECORDING (run.h5 from rhinous acquire) or --simulate "
                             "uniform|rotation|pipe|sink, not both")
    if args.pulses is not None and args.pulses < 1:
        raise ParameterError(f"--pulses {args.pulses} must be >= 1 (leave it out for the scenario's default)")
    usable_out(args.out, "dir")
    od = claim_output_dir(args.out, command="uvp", force=args.force)
    out = od.path
    names = {n: od.file(n) for n in ("flow_map.h5", "flow_map.png", "summary.json")}
    progress = Progress(quiet=args.quiet)
    if args.recording:
        path = Path(args.recording)
        fm, truth, meta = process_recording(path / "run.h5" if path.is_dir() else path, stream=args.stream,
                                            receive=args.receive, progress=progress, probe=args.probe)
    else:
        fm, truth, meta = run_simulation(args.simulate, snr_db=args.snr, seed=args.seed, n_pulses=args.pulses,
                                         receive=args.receive, progress=progress)
    summ = summary(fm, truth, meta)
    write_hdf5(names["flow_map.h5"], fm, truth, meta)
    quiver_png(names["flow_map.png"], fm, truth, meta)
    write_json(names["summary.json"], summ)
    err = summ.get("principal_rms_error_rel")
    what = args.simulate or meta["scenario"]
    if err is not None and args.simulate:
        print(f"rhinous uvp: {what}: {summ['n_valid']}/{summ['n_gates']} valid gates, "
              f"RMS error of the measured component {100 * err:.2f} %")
    elif "along_beam_rms_error_m_s" in summ:
        print(f"rhinous uvp: {what}: {summ['n_valid']}/{summ['n_gates']} valid gates, RMS error along the beams "
              f"{summ['along_beam_rms_error_m_s'] * 1e3:.2f} mm/s against the scene's particle velocity")
    else:
        print(f"rhinous uvp: {what}: {summ['n_valid']}/{summ['n_gates']} valid gates")
    print(f"wrote {out / 'flow_map.h5'}, {out / 'flow_map.png'}, {out / 'summary.json'}")
    return 0


def register(subparsers) -> None:
    """Add ``rhinous uvp`` to the command line."""
    p = subparsers.add_parser("uvp", help="UVP flow map of a recording or of simulated ensembles (HDF5, PNG, summary.json)")
    p.add_argument("recording", nargs="?", help="a recording: run.h5 or its run directory (rhinous acquire)")
    p.add_argument("--stream", default="rf", help="RF stream of the recording (default rf)")
    p.add_argument("--simulate", choices=SCENARIOS, help="simulate a known flow field")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--force", action="store_true", help="replace files in an --out folder rhinous uvp did not create")
    p.add_argument("--probe", default=None, help="a RECORDING: probe TOML file or shipped name instead of the "
                                                 "shipped probe the recording names")
    p.add_argument("--snr", type=float, default=20.0, help="SNR in dB (default 20)")
    p.add_argument("--seed", type=int, default=0, help="random seed")
    p.add_argument("--pulses", type=int, default=None, help="ensemble length (default per scenario)")
    p.add_argument("--receive", choices=RECEIVE, default="own",
                   help="a RECORDING or --simulate uniform|rotation: receive on the transmitting sub-array (own, "
                        "2-D vectors) or on both sub-arrays (both, 3-D vectors)")
    p.add_argument("--quiet", action="store_true", help=QUIET_HELP)
    p.set_defaults(func=run)
