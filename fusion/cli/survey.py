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

from ._paths import usable_out

#: The acceptance bounds that the demo checks in its own summary: the outlet and accuracy bounds
#: of issue 7; ``completeness_5mm`` is the share of the debris's whole upward-facing surface
#: within 5 mm of the map (exact poses, :func:`fusion.debris.surface_coverage`). That one is a
#: REGRESSION FLOOR under what the current fixed-station survey honestly reaches (quick demo,
#: 4 captures: 0.181 with the exact poses; the full demo about 0.5), not the goal: issue 14 asks
#: for >= 0.80 at 5 mm from a survey that finds and covers the debris itself, which is later
#: work. (Until issue 14 this check read the completeness of what was insonified, 1.0 on the
#: quick demo, against 0.80.)
BOUNDS = {"outlet_error_exact_mm": 10.0, "outlet_error_mm": 30.0, "accuracy_5mm": 0.90, "completeness_5mm": 0.12}
#: Top-view Mahalanobis distance of the true outlet beyond which the stated covariance is
#: grossly wrong: a calibrated 2-D Gaussian puts the truth beyond it once in a million runs
#: (P(d > r) = exp(-r^2 / 2)). The 2-sigma coverage of a correct system is 86.5 %, so one run
#: outside 2 sigma is no failure; coverage is judged over many runs (``benchmarks/``).
GROSS_MAHALANOBIS_XY = math.sqrt(-2.0 * math.log(1e-6))


def checks(summary: dict) -> dict:
    """The acceptance checks evaluated on a survey summary: ``{name: {value, bound, pass}}``.

    Each is a bound a correct system meets in every run (the exit status means "the survey
    ran and its results are within their bounds"). With a truth: the number of outlets found
    equals the true number (``outlet_count``), and each true outlet matched by a found one is
    within 30 mm (estimated poses; 10 mm with the exact poses) with a top-view Mahalanobis
    distance below the gross bound :data:`GROSS_MAHALANOBIS_XY` (the 2-sigma coverage itself is
    judged over many runs, ``benchmarks/leak_coverage.py``). With one true outlet the checks keep
    their single names (``outlet_estimated_poses_within_30mm``, ...); with several they are
    numbered by the true outlet (``outlet_1_...``). The debris map with the exact poses: accuracy
    (to the whole true surface) and completeness (of the whole upward-facing truth surface, not
    only what was insonified) at 5 mm, the latter against a regression floor (:data:`BOUNDS`).
    """
    out = {}
    lk, lx = summary.get("leak"), summary.get("leak_exact_poses")
    truth = (lk or {}).get("truth")
    if lk is not None and truth is not None:
        n_true = len(truth["outlets"])
        n_found = len(lk.get("outlets", [])) if lk.get("detected") else 0
        out["outlet_count"] = {"value": n_found, "bound": n_true, "pass": bool(n_found == n_true)}
        for j in range(n_true):
            tag = "outlet" if n_true == 1 else f"outlet_{j + 1}"
            for key, s, bound in (("estimated_poses", lk, BOUNDS["outlet_error_mm"]),
                                  ("exact_poses", lx, BOUNDS["outlet_error_exact_mm"])):
                if s is None:
                    continue
                o = next((o for o in s.get("outlets", []) if o.get("truth_index") == j), None)
                err = math.inf if o is None or not s.get("detected") else o["error_mm"]
                out[f"{tag}_{key}_within_{bound:g}mm"] = {"value": err, "bound": bound, "pass": bool(err <= bound)}
                if key == "estimated_poses":
                    m = math.inf if o is None else o["mahalanobis_xy"]
                    out[f"{tag}_estimated_poses_covariance_not_grossly_wrong"] = {
                        "value": m, "bound": GROSS_MAHALANOBIS_XY, "pass": bool(m <= GROSS_MAHALANOBIS_XY)}
    dx = summary.get("debris_exact_poses")
    if dx is not None and "scores" in dx:
        s = dx["scores"]["5mm"]
        out["debris_exact_poses_accuracy_5mm"] = {"value": s["accuracy"], "bound": BOUNDS["accuracy_5mm"],
                                                  "pass": bool(s["accuracy"] >= BOUNDS["accuracy_5mm"])}
        out["debris_exact_poses_completeness_5mm"] = {"value": s["completeness"], "bound": BOUNDS["completeness_5mm"],
                                                      "pass": bool(s["completeness"] >= BOUNDS["completeness_5mm"])}
    return out


def print_summary(s: dict, out: Path) -> None:
    """The summary's main figures, one line each, and the checks."""
    lk = s.get("leak")
    if lk:
        if not lk.get("detected"):
            print(f"  outlets         none found ({lk.get('count_reason', lk.get('reason', 'no significant sink'))})")
        for i, o in enumerate(lk.get("outlets", []) if lk.get("detected") else []):
            sig = o["sigma_xyz_mm"]
            where = (f"error {o['error_mm']:6.1f} mm (Mahalanobis {o['mahalanobis_xy']:.2f} in the top view, "
                     f"{o['mahalanobis_3d']:.2f} in 3-D)" if "error_mm" in o else
                     f"at {[round(v, 4) for v in o['position_m']]} m")
            print(f"  outlet {i + 1}        {where}, 1-sigma x/y/z {sig[0]:.1f} / {sig[1]:.1f} / {sig[2]:.1f} mm, "
                  f"Q = {o['q_l_min']:.1f} +- {o['q_std_l_min']:.1f} L/min")
        if lk.get("truth") is not None and lk.get("missed_truth"):
            print(f"  outlets missed  {len(lk['missed_truth'])} of {len(lk['truth']['outlets'])} true outlet(s)")
        if "background_m_s" in lk:
            bg = ", ".join(f"{1e3 * v:.2f} +- {1e3 * sd:.2f}" if ok else "unconstrained"
                           for v, sd, ok in zip(lk["background_m_s"], lk["background_std_m_s"],
                                                lk["background_constrained"]))
            print(f"  background      x / y / z: {bg} mm/s")
        lx = s.get("leak_exact_poses")
        if lx and lx.get("outlets") and "error_mm" in lx["outlets"][0]:
            errs = ", ".join(f"{o['error_mm']:.1f}" for o in lx["outlets"] if "error_mm" in o)
            print(f"  outlet (exact poses) error {errs} mm")
    for key, label in (("debris", "debris"), ("debris_exact_poses", "debris (exact poses)")):
        d = s.get(key)
        if d and "completeness_mm" in d:
            mm = list(d["completeness_mm"])
            def row(name, vals):
                return f"{name} " + " / ".join(f"{100 * vals[k]:.1f}" for k in mm) + f" % at {' / '.join(mm)} mm"
            print(f"  {label:20s} " + row("accuracy (of the map, to the whole true surface)", d["accuracy_mm"]))
            print(f"  {'':20s} " + row("completeness (of the whole upward surface)", d["completeness_mm"]))
            if "completeness_insonified_mm" in d:
                print(f"  {'':20s} " + row("completeness of what was insonified", d["completeness_insonified_mm"]))
            if "covered_area_m2" in d:
                print(f"  {'':20s} covered area {1e4 * d['covered_area_m2']:.1f} of {1e4 * d['top_area_m2']:.1f} cm^2 "
                      f"of upward surface within {1e3 * d['covered_threshold_m']:g} mm of the map; largest "
                      f"connected patch {100 * d['largest_component_share']:.1f} % of the upward surface "
                      f"({d['n_components']} patches)")
    if s.get("refused"):
        print(f"  refused         {len(s['refused'])} acquisition(s): {s['refused'][0]['reason']}")
    t = s.get("times_s", {})
    print("  times           " + ", ".join(f"{k} {v:.2f} s" for k, v in t.items()))
    for name, c in s.get("checks", {}).items():
        print(f"  check           {name}: {c['value']:.4g} (bound {c['bound']:g}) {'PASS' if c['pass'] else 'FAIL'}")
    print(f"  wrote {out / 'summary.json'} and the products in {out}")


def run_scenario(scenario, out, *, backend: str = "numba", progress=None, head=None,
                 command: str = "survey", force: bool = False) -> dict:
    """Simulate ``scenario`` (a name or path for :func:`fusion.sim.load_survey`, or a loaded
    :class:`~fusion.sim.SurveyConfig`) into ``out/run``, process it into ``out``; returns the
    summary (also written to ``out/summary.json``), whose first keys are ``head`` (default
    ``{"scenario": name}``).

    ``out`` is claimed for ``command`` (:func:`acquisition.files.claim_output_dir`): ``out/run``
    is deleted and recorded again only where a survey or demo made it (its marker file), never a
    recording of ``rhinous acquire`` (refused in one line unless ``force``). The products and the
    summary are one all-or-nothing set (:func:`fusion.products.productset.product_set`).
    """
    from acquisition.files import claim_output_dir, write_marker

    from ..pipeline import PRODUCT_FILES, process_run
    from ..products.productset import check_names, product_set
    from ..sim import SurveyConfig, load_survey, run_survey

    out = Path(out)
    cfg = scenario if isinstance(scenario, SurveyConfig) else load_survey(scenario)
    od = claim_output_dir(out, command=command, force=force)
    check_names(od, PRODUCT_FILES)
    run_dir = out / "run"
    if od.may_replace("run"):
        shutil.rmtree(run_dir)           # DIR/run made by a survey: a fresh recording each time
    run_dir.mkdir()
    write_marker(run_dir, command)       # before recording: a killed survey's run/ is still its own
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
    with product_set(od, command=command) as ps:
        summary = _process(sv, cfg, ps.folder, out, head, backend, prog, process_run, t_survey, t_all)
    return summary


def _process(sv, cfg, into, out, head, backend, prog, process_run, t_survey, t_all) -> dict:
    """Process the survey's recording into the staging folder ``into``; the summary is written there."""
    summ = process_run(sv.run_file, out, backend=backend, progress=prog, into=into)
    summary = {**(head if head is not None else {"scenario": cfg.name}), "survey_config": cfg.source, "run": str(sv.run_file),
               "plan": {"mode": cfg.plan.mode, "stations": [_station_summary(k, st) for k, st in enumerate(sv.stations)],
                        "notes": list(sv.plan_notes)},
               **summ}
    summary["times_s"] = {"survey": t_survey, **{f"survey_{k}": v for k, v in sv.times.items()},
                          **summ["times_s"], "total": time.perf_counter() - t_all}
    summary["checks"] = checks(summary)
    summary["all_checks_pass"] = all(c["pass"] for c in summary["checks"].values())
    write_json(Path(into) / "summary.json", summary)
    return summary


def _station_summary(k, st) -> dict:
    return {"order": k + 1, "exit_m": [float(v) for v in st.exit], "depths_m": [float(v) for v in st.depths],
            "yaws_deg": [round(math.degrees(y), 6) for y in st.yaws], "flow": bool(st.flow), "fmc": list(st.fmc),
            "reason": st.reason}


def report(s: dict, out: Path, command: str) -> int:
    """Print the summary; the exit code: 1 (naming the failed checks on stderr) if a check failed."""
    print_summary(s, out)
    if not s["all_checks_pass"]:
        failed = [k for k, c in s["checks"].items() if not c["pass"]]
        print(f"rhinous {command}: {len(failed)} acceptance check(s) failed: {', '.join(failed)}", file=sys.stderr)
        return 1
    return 0


def run(args) -> int:
    """``rhinous survey``: survey, processing, summary; exit 1 if a check fails."""
    usable_out(args.out, "dir")
    print(f"rhinous survey {args.scenario}: simulated survey -> recording -> UVP + TFM -> leak and debris maps")
    s = run_scenario(args.scenario, Path(args.out), backend=args.backend, progress=Progress(quiet=args.quiet),
                     command="survey", force=args.force)
    return report(s, Path(args.out), "survey")


def register(subparsers) -> None:
    """Add ``rhinous survey`` to the command line."""
    d = subparsers.add_parser("survey", help="simulate a scenario's survey (TOML) and process it: leak and "
                                             "debris maps, summary")
    d.add_argument("scenario", help="scenario TOML (see fusion/configs/demo/survey.toml), or a shipped name")
    d.add_argument("--out", default="survey-output", help="output folder (default survey-output)")
    d.add_argument("--force", action="store_true", help="replace files (and a run/ folder) in an --out folder "
                                                        "no survey or demo created")
    d.add_argument("--backend", default="numba", choices=("numpy", "numba"), help="compute back end")
    d.add_argument("--quiet", action="store_true", help=QUIET_HELP)
    d.set_defaults(func=run)
