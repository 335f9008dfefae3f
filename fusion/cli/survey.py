"""``rhinous survey SCENARIO.toml --out DIR``: simulate a scenario's survey and process it.

The scenario (:mod:`fusion.sim.scenario`: the tank, zero to three outlets, the debris, the rig,
the acquisition, and either ``[[station]]`` tables or a ``[plan]``) is played on the simulated
robots into a real recording in ``DIR/run`` (``run.h5`` + the truth beside it), processed
(:mod:`fusion.pipeline`) into ``DIR``, and summarised in ``DIR/summary.json``: the stations in
the order visited and why each was chosen, the leak map (outlets found, errors against the
truth), the debris map, each stage's time and the acceptance checks (:func:`checks`; exit code 1
if one fails). ``rhinous demo`` is this command on the shipped scenario.
"""

from __future__ import annotations

import math
import shutil
import sys
import time
from pathlib import Path

from acquisition.files import write_json
from acquisition.progress import QUIET_HELP, Progress, as_progress

#: The acceptance bounds of issue 7 that the demo checks in its own summary.
BOUNDS = {"outlet_error_exact_mm": 10.0, "outlet_error_mm": 30.0, "accuracy_5mm": 0.90, "completeness_5mm": 0.80}
#: Top-view Mahalanobis distance of the true outlet beyond which the stated covariance is
#: grossly wrong: a calibrated 2-D Gaussian puts the truth beyond it once in a million runs
#: (P(d > r) = exp(-r^2 / 2)). The 2-sigma coverage of a correct system is 86.5 %, so one run
#: outside 2 sigma is no failure; coverage is judged over many runs (``benchmarks/``).
GROSS_MAHALANOBIS_XY = math.sqrt(-2.0 * math.log(1e-6))


def checks(summary: dict) -> dict:
    """The acceptance checks evaluated on a demo summary: ``{name: {value, bound, pass}}``.

    Each is a bound a correct system meets in every run (the exit status means "the survey
    ran and its results are within their bounds"). The outlet's Mahalanobis distances (top
    view and 3-D) are reported in ``summary["leak"]`` (``mahalanobis_xy``, ``mahalanobis_3d``,
    ``within_2_sigma``) but only a gross miss (:data:`GROSS_MAHALANOBIS_XY`) fails the run.
    """
    out = {}
    lk, lx = summary.get("leak"), summary.get("leak_exact_poses")
    if lx is not None and "error_mm" in lx:
        out["outlet_exact_poses_within_10mm"] = {"value": lx["error_mm"], "bound": BOUNDS["outlet_error_exact_mm"],
                                                 "pass": bool(lx["detected"] and lx["error_mm"] <= 10.0)}
    if lk is not None and "error_mm" in lk:
        out["outlet_estimated_poses_within_30mm"] = {"value": lk["error_mm"], "bound": BOUNDS["outlet_error_mm"],
                                                     "pass": bool(lk["detected"] and lk["error_mm"] <= 30.0)}
        out["outlet_estimated_poses_covariance_not_grossly_wrong"] = {
            "value": lk["mahalanobis_xy"], "bound": GROSS_MAHALANOBIS_XY,
            "pass": bool(lk["mahalanobis_xy"] <= GROSS_MAHALANOBIS_XY)}
    dx = summary.get("debris_exact_poses")
    if dx is not None and "scores" in dx:
        s = dx["scores"]["5mm"]
        out["debris_exact_poses_accuracy_5mm"] = {"value": s["accuracy"], "bound": BOUNDS["accuracy_5mm"],
                                                  "pass": bool(s["accuracy"] >= BOUNDS["accuracy_5mm"])}
        out["debris_exact_poses_completeness_5mm"] = {"value": s["completeness"], "bound": BOUNDS["completeness_5mm"],
                                                      "pass": bool(s["completeness"] >= BOUNDS["completeness_5mm"])}
    return out


def print_summary(s: dict, out: Path) -> None:
    lk = s.get("leak")
    if lk:
        sig = lk["sigma_xyz_mm"]
        if "error_mm" in lk:
            print(f"  outlet          error {lk['error_mm']:6.1f} mm (1-sigma x/y/z {sig[0]:.1f} / {sig[1]:.1f} / "
                  f"{sig[2]:.1f} mm; Mahalanobis {lk['mahalanobis_xy']:.2f} in the top view, "
                  f"{lk['mahalanobis_3d']:.2f} in 3-D), "
                  f"Q = {lk['q_l_min']:.1f} +- {lk['q_std_l_min']:.1f} L/min"
                  f"{'' if lk['detected'] else ' (NOT significant: no outlet)'}")
        else:
            print(f"  outlet          at {[round(v, 4) for v in lk['outlet_m']]} m (1-sigma {sig} mm), "
                  f"detected {lk['detected']}")
        lx = s.get("leak_exact_poses")
        if lx and "error_mm" in lx:
            print(f"  outlet (exact poses) error {lx['error_mm']:6.1f} mm")
    for key, label in (("debris", "debris"), ("debris_exact_poses", "debris (exact poses)")):
        d = s.get(key)
        if d and "scores" in d:
            a, b = d["scores"]["20mm"], d["scores"]["5mm"]
            print(f"  {label:15s} Acc / Com at 20 mm {100 * a['accuracy']:5.1f} / {100 * a['completeness']:5.1f} %,"
                  f" at 5 mm {100 * b['accuracy']:5.1f} / {100 * b['completeness']:5.1f} %")
    if s.get("refused"):
        print(f"  refused         {len(s['refused'])} acquisition(s): {s['refused'][0]['reason']}")
    t = s.get("times_s", {})
    print("  times           " + ", ".join(f"{k} {v:.2f} s" for k, v in t.items()))
    for name, c in s.get("checks", {}).items():
        print(f"  check           {name}: {c['value']:.4g} (bound {c['bound']:g}) {'PASS' if c['pass'] else 'FAIL'}")
    print(f"  wrote {out / 'summary.json'} and the products in {out}")


def run_scenario(scenario, out, *, backend: str = "numba", progress=None) -> dict:
    """Simulate ``scenario`` (a name or path for :func:`fusion.sim.load_survey`, or a loaded
    :class:`~fusion.sim.SurveyConfig`) into ``out/run``, process it into ``out``; returns the
    summary (also written to ``out/summary.json``).
    """
    from ..pipeline import process_run
    from ..sim import SurveyConfig, load_survey, run_survey

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    run_dir = out / "run"
    if run_dir.exists():
        shutil.rmtree(run_dir)           # the command owns DIR/run: a fresh recording each time
    cfg = scenario if isinstance(scenario, SurveyConfig) else load_survey(scenario)
    prog = as_progress(progress)
    progress = prog.log
    t_all = time.perf_counter()
    plan = (f"{len(cfg.stations)} stations" if cfg.plan.mode == "stations" else f"a {cfg.plan.mode} plan")
    progress(f"[survey] {cfg.name}: {plan}, recording into {run_dir}")
    t0 = time.perf_counter()
    sv = run_survey(cfg, run_dir, progress=prog)
    t_survey = time.perf_counter() - t0
    progress(f"[survey] {sv.records} records ({sv.n_uvp} UVP ensembles, {sv.n_fmc} full-matrix captures) "
             f"in {t_survey:.1f} s")
    progress("[process] " + str(sv.run_file))
    summ = process_run(sv.run_file, out, backend=backend, progress=prog)
    summary = {"scenario": cfg.name, "survey_config": cfg.source, "run": str(sv.run_file),
               "plan": {"mode": cfg.plan.mode, "stations": [_station_summary(k, st) for k, st in enumerate(sv.stations)],
                        "notes": list(sv.plan_notes)},
               **summ}
    summary["times_s"] = {"survey": t_survey, **{f"survey_{k}": v for k, v in sv.times.items()},
                          **summ["times_s"], "total": time.perf_counter() - t_all}
    summary["checks"] = checks(summary)
    summary["all_checks_pass"] = all(c["pass"] for c in summary["checks"].values())
    write_json(out / "summary.json", summary)
    return summary


def _station_summary(k, st) -> dict:
    return {"order": k + 1, "exit_m": [float(v) for v in st.exit], "depths_m": [float(v) for v in st.depths],
            "yaws_deg": [round(math.degrees(y), 6) for y in st.yaws], "flow": bool(st.flow), "fmc": list(st.fmc),
            "reason": st.reason}


def run(args) -> int:
    """``rhinous survey``: survey, processing, summary; exit 1 if a check fails."""
    print(f"rhinous survey {args.scenario}: simulated survey -> recording -> UVP + TFM -> leak and debris maps")
    s = run_scenario(args.scenario, Path(args.out), backend=args.backend, progress=Progress(quiet=args.quiet))
    print_summary(s, Path(args.out))
    if not s["all_checks_pass"]:
        failed = [k for k, c in s["checks"].items() if not c["pass"]]
        print(f"rhinous survey: {len(failed)} acceptance check(s) failed: {', '.join(failed)}", file=sys.stderr)
        return 1
    return 0


def register(subparsers) -> None:
    """Add ``rhinous survey`` to the command line."""
    d = subparsers.add_parser("survey", help="simulate a scenario's survey (TOML) and process it: leak and "
                                             "debris maps, summary")
    d.add_argument("scenario", help="scenario TOML (see fusion/configs/demo/survey.toml), or a shipped name")
    d.add_argument("--out", default="survey-output", help="output folder (default survey-output)")
    d.add_argument("--backend", default="numba", choices=("numpy", "numba"), help="compute back end")
    d.add_argument("--quiet", action="store_true", help=QUIET_HELP)
    d.set_defaults(func=run)
