"""Coverage of the leak map's stated uncertainty: random scenarios, or the demo survey over seeds.

Three kinds of repetition (``--mode``):

``scenarios``
    Random scenarios that nobody planned for (issue 13): per scenario ``i`` (seed
    ``--base-seed + i``) an outlet uniform on the tank floor at least 60 mm from the walls
    (``--outlets 1``; ``0``: none, for the false-detection rate; ``2``: two outlets 200 mm apart
    in a random direction), a background current of 0-5 mm/s in a random horizontal direction,
    the demo's pose and clock errors, a new survey seed, and stations planned by ``--plan``
    (``grid`` at ``--spacing``, or ``adaptive``) from the tank and the lattice only. Each is
    surveyed and processed end to end (:func:`fusion.cli.survey.run_scenario`, ``--jobs``
    processes). Reports the outlet count, the median and 95th-percentile outlet error, the share
    of true outlets inside the 2-sigma top-view ellipse against the binomial 95 % interval
    around 86.5 %, the same for Q and for the constrained background components (nominal 95.4 %
    within 2 sigma), and, for the adaptive plan, the stations used and the final 1-sigma major
    axis.
``full``
    The full demo survey (``fusion/configs/demo/survey.toml``) with only its flow (UVP)
    stations, played with ``[survey] seed`` = each of ``--seeds``: new speckle, noise,
    transport delays and VO error per seed (the robots' drive and the rig's calibration
    errors are the same). Each seed's recording is aligned and its UVP lines processed once;
    the sensor-frame results, estimated poses and truth are cached (``--cache``, pickle) so
    every fit method below sees the same surveys. About 2 min of one core per seed.
``vo``
    One recorded run (``--run``, e.g. ``rhinous demo --out D`` then ``D/run``): its UVP
    results are kept, only the VO pose stream is redrawn from the truth path with
    :func:`fusion.sim.survey._vo_track` (seeds 1000 + each of ``--seeds``) and the alignment
    rerun: the pose-error part of the coverage at one speckle realisation (about 2 s per seed).

For each survey and each ``--methods`` (the ``pose_errors`` of :func:`fusion.pipeline.leak_map`)
it fits the outlet with the estimated poses (and, in ``full`` mode, with the exact poses)
and records the squared Mahalanobis distance of the true outlet in the top view (x-y
marginal; nominal mean 2, 86.5 % inside 2 sigma) and in 3-D (nominal mean 3, 73.8 %), the
error, the stated sigmas, ``chi2 / dof`` and the background current. Writes JSON
(``--out``, default ``benchmarks/results/leak_coverage_<mode>.json``).

Run: ``python benchmarks/leak_coverage.py --mode scenarios --n 50 --jobs 2`` or
``python benchmarks/leak_coverage.py --mode full --seeds 0-7``
"""

from __future__ import annotations

import argparse
import json
import math
import os
import pickle
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

NOMINAL = {"xy": (2.0, 0.8647), "3d": (3.0, 0.7385)}


def _seeds(text):
    out = []
    for part in text.split(","):
        a, _, b = part.partition("-")
        out.extend(range(int(a), int(b or a) + 1))
    return out


def _prepare_full(seed, cache):
    """Play one flow-only full survey with ``seed``; align, process UVP; cache the inputs of the leak map."""
    from fusion import pipeline as P
    from fusion.sim.survey import load_survey, run_survey

    f = cache / f"full_{seed}.pkl"
    if f.exists():
        with open(f, "rb") as fh:
            return pickle.load(fh)
    cfg = load_survey("survey")
    cfg.seed = int(seed)
    cfg.stations = [s for s in cfg.stations if s.flow]
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="leakcov") as tmp:
        sv = run_survey(cfg, Path(tmp) / "run")
        with P.read_recording(sv.run_file) as rec:
            al = P.align(rec)
            uvp = [u for u in P.process_uvp(rec, al) if not isinstance(u, P.Refusal)]
        truth = P._truth(sv.run_dir)
    poses = P.sensor_poses(al, [u.t_ns for u in uvp])
    item = {"seed": int(seed), "uvp": uvp, "poses": poses, "exact": P._true_poses(truth, uvp),
            "outlet": truth["outlets"][0], "background": truth["background"], "q": float(truth["q"]),
            "prepare_s": time.perf_counter() - t0}
    cache.mkdir(parents=True, exist_ok=True)
    with open(f, "wb") as fh:
        pickle.dump(item, fh)
    return item


def _vo_items(run, seeds):
    """The recorded run's UVP results with the VO stream redrawn per seed (poses re-estimated)."""
    from fusion import pipeline as P
    from fusion.sim.survey import HOST_T0_NS, _vo_track

    class _Payload:
        def __init__(self, a):
            self.a = a

        def read(self, name, sel=slice(None)):
            return self.a[sel]

    run = Path(run)
    truth = P._truth(run)
    errors = json.loads((run / "truth.json").read_text())["survey"]["errors"]
    with P.read_recording(run) as rec:
        al = P.align(rec)
        uvp = [u for u in P.process_uvp(rec, al) if not isinstance(u, P.Refusal)]
        t_sim = (truth["track_t_host_ns"] - HOST_T0_NS) * 1e-9
        sd = rec.streams["vo_pose"]
        if not np.array_equal(sd.t_host_ns, truth["track_t_host_ns"]):
            raise SystemExit("the VO stream is not on the truth track's ticks (vo_rate != pose_rate): "
                             "redrawing it is not supported")
        exact = P._true_poses(truth, uvp)
        for seed in seeds:
            vo, vc = _vo_track(t_sim, truth["track_base"], errors, np.random.default_rng(1000 + seed))
            sd.view = _Payload(np.concatenate([vo, vc.reshape(-1, 9)], axis=1))
            a = P.align(rec)
            yield {"seed": int(seed), "uvp": uvp, "poses": P.sensor_poses(a, [u.t_ns for u in uvp]),
                   "exact": exact, "outlet": truth["outlets"][0], "background": truth["background"],
                   "q": float(truth["q"])}


def _fit(item, poses, chain, method):
    from fusion import pipeline as P
    t0 = time.perf_counter()
    lk = P.leak_map(item["uvp"], poses, chain, pose_errors=method)
    f = lk.fit
    s = P._fit_summary(f, {"outlets": np.asarray(item["outlet"])[None], "outlet_q": [item["q"]],
                           "background": item["background"]})
    return {"d2_xy": s["mahalanobis_xy"] ** 2, "d2_3d": s["mahalanobis_3d"] ** 2, "error_mm": s["error_mm"],
            "error_xyz_mm": s["error_xyz_mm"], "sigma_xyz_mm": s["sigma_xyz_mm"], "scale": float(f.scale),
            "chi2_per_dof": s["chi2_per_dof"], "n_outliers": int(f.n_outliers), "n_rows": int(f.n_rows),
            "q_l_min": s["q_l_min"], "q_std_l_min": s["q_std_l_min"], "background_mm_s": (f.background * 1e3).tolist(),
            "background_std_mm_s": (np.sqrt(np.diag(f.background_cov)) * 1e3).tolist(),
            "fit_s": time.perf_counter() - t0}


def _stats(rows):
    out = {}
    for key, (m, p) in NOMINAL.items():
        d2 = np.array([r[f"d2_{key}"] for r in rows])
        out[key] = {"n": int(d2.size), "mean_d2": float(d2.mean()), "nominal_mean_d2": m,
                    "inside_2_sigma": float(np.mean(d2 <= 4.0)), "nominal_inside_2_sigma": p,
                    "max_d": float(math.sqrt(d2.max()))}
    err = np.array([r["error_xyz_mm"] for r in rows])
    out["error_mean_xyz_mm"] = err.mean(axis=0).tolist()
    out["error_std_xyz_mm"] = err.std(axis=0, ddof=1).tolist() if len(rows) > 1 else None
    out["stated_sigma_median_xyz_mm"] = np.median([r["sigma_xyz_mm"] for r in rows], axis=0).tolist()
    out["scale_median"] = float(np.median([r["scale"] for r in rows]))
    out["chi2_per_dof_median"] = float(np.median([r["chi2_per_dof"] for r in rows]))
    return out


# ------------------------------------------------------------------------------ random scenarios
BINOMIAL = 0.95


def _scenario(i, args):
    """Scenario ``i``: the quick demo's tank, rig, errors and acquisition with random outlets,
    current and seed, and a plan instead of stations."""
    from fusion.sim.scenario import OutletSpec, PlanSpec, load_survey
    rng = np.random.default_rng(args.base_seed + i)
    cfg = load_survey(args.base)
    lo, hi = cfg.tank_bounds
    m = 0.06
    q = 14e-3 / 60
    if args.outlets == 0:
        outs = ()
    elif args.outlets == 1:
        outs = (OutletSpec(tuple(rng.uniform(lo + m, hi - m)), q),)
    else:
        while True:
            a = rng.uniform(lo + m, hi - m)
            phi = rng.uniform(0, 2 * math.pi)
            b = a + 0.2 * np.array([math.cos(phi), math.sin(phi)])
            if np.all(b >= lo + m) and np.all(b <= hi - m):
                break
        outs = (OutletSpec(tuple(a), q), OutletSpec(tuple(b), q))
    u, phi = rng.uniform(0.0, 5e-3), rng.uniform(0, 2 * math.pi)
    cfg.outlets = outs
    cfg.background = (u * math.cos(phi), u * math.sin(phi), 0.0)
    cfg.seed = int(rng.integers(0, 2**31 - 1))
    cfg.name = f"random-{args.outlets}-outlet-{args.base_seed + i}"
    yaws = tuple(math.radians(y) for y in args.yaws)
    cfg.stations = []
    cfg.plan = PlanSpec(mode=args.plan, spacing=args.spacing, depths=(round(-cfg.floor_z - 0.10, 6),), yaws=yaws,
                        target_sigma=args.target_sigma, max_stations=args.max_stations)
    return cfg


def _one_scenario(job):
    i, args = job
    from fusion.cli.survey import run_scenario
    cfg = _scenario(i, args)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="leakscen") as tmp:
        s = run_scenario(cfg, Path(tmp), progress=None)
    lk = s["leak"]
    return {"i": i, "name": cfg.name, "truth": lk.get("truth"), "n_found": int(lk.get("n_outlets", 0))
            if lk.get("detected") else 0, "outlets": lk.get("outlets", []), "missed": lk.get("missed_truth", []),
            "false": lk.get("false_outlets", []), "background_m_s": lk.get("background_m_s"),
            "background_std_m_s": lk.get("background_std_m_s"),
            "background_constrained": lk.get("background_constrained"),
            "background_error_sigma": lk.get("background_error_sigma"), "count_reason": lk.get("count_reason"),
            "n_stations": len(s["plan"]["stations"]), "plan_notes": s["plan"]["notes"], "wall_s": time.perf_counter() - t0}


def _interval(n, p):
    from scipy import stats
    lo, hi = stats.binom.ppf([(1 - BINOMIAL) / 2, (1 + BINOMIAL) / 2], n, p)
    return [float(lo / n), float(hi / n)]


def _scenario_stats(rows, n_true):
    out = {"n_scenarios": len(rows), "true_outlets_per_scenario": n_true,
           "count_correct": float(np.mean([r["n_found"] == n_true for r in rows]))}
    if n_true == 0:
        out["false_detection_rate"] = float(np.mean([r["n_found"] > 0 for r in rows]))
        return out
    matched = [o for r in rows for o in r["outlets"] if "truth_index" in o]
    n_t = n_true * len(rows)
    out["found_share"] = len(matched) / n_t
    out["all_found_share"] = float(np.mean([not r["missed"] for r in rows]))
    if matched:
        err = np.array([o["error_mm"] for o in matched])
        inside = np.array([o["within_2_sigma"] for o in matched])
        out["error_median_mm"] = float(np.median(err))
        out["error_p95_mm"] = float(np.percentile(err, 95))
        out["inside_2_sigma_xy"] = float(inside.mean())
        out["inside_2_sigma_xy_interval"] = _interval(len(matched), 0.8647)
        qe = np.array([o["q_error_l_min"] for o in matched])
        qs = np.array([o["q_std_l_min"] for o in matched])
        q_true = np.array([r["truth"]["outlets"][o["truth_index"]]["q_l_min"] for r in rows for o in r["outlets"]
                           if "truth_index" in o])
        out["q_relative_error_median"] = float(np.median(np.abs(qe) / q_true))
        out["q_inside_2_sigma"] = float(np.mean(np.abs(qe) <= 2 * qs))
        out["q_inside_2_sigma_interval"] = _interval(len(qe), 0.9545)
    zb = [z for r in rows for z, ok in zip(r["background_error_sigma"] or [], r["background_constrained"] or [])
          if ok and z is not None]
    out["background_constrained_components"] = len(zb)
    out["background_unconstrained_components"] = sum(not ok for r in rows for ok in (r["background_constrained"] or []))
    if zb:
        out["background_inside_2_sigma"] = float(np.mean(np.array(zb) <= 2.0))
        out["background_inside_2_sigma_interval"] = _interval(len(zb), 0.9545)
    out["stations_median"] = float(np.median([r["n_stations"] for r in rows]))
    return out


def run_scenarios(args) -> dict:
    import multiprocessing as mp
    jobs = [(i, args) for i in range(args.n)]
    t0 = time.perf_counter()
    rows = []
    if args.jobs > 1:
        with mp.get_context("spawn").Pool(args.jobs) as pool:
            for r in pool.imap_unordered(_one_scenario, jobs):
                rows.append(r)
                print(f"  {r['name']}: found {r['n_found']}, errors "
                      f"{[round(o.get('error_mm', float('nan')), 1) for o in r['outlets']]} mm, "
                      f"{r['n_stations']} stations, {r['wall_s']:.0f} s", flush=True)
    else:
        for j in jobs:
            r = _one_scenario(j)
            rows.append(r)
            print(f"  {r['name']}: found {r['n_found']}, {r['wall_s']:.0f} s", flush=True)
    rows.sort(key=lambda r: r["i"])
    return {"benchmark": "leak_coverage", "mode": "scenarios", "plan": args.plan, "spacing_m": args.spacing,
            "yaws_deg": list(args.yaws), "base": args.base, "outlets": args.outlets, "base_seed": args.base_seed,
            "machine": {"python": platform.python_version(), "cpus": os.cpu_count(), "jobs": args.jobs,
                        "load_avg": list(os.getloadavg())},
            "total_s": time.perf_counter() - t0, "summary": _scenario_stats(rows, args.outlets), "runs": rows}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mode", choices=("scenarios", "full", "vo"), default="scenarios")
    ap.add_argument("--n", type=int, default=50, help="scenarios (mode scenarios)")
    ap.add_argument("--outlets", type=int, choices=(0, 1, 2), default=1)
    ap.add_argument("--plan", choices=("grid", "adaptive"), default="grid")
    ap.add_argument("--spacing", type=float, default=0.25, help="grid / coarse-pass spacing, m")
    ap.add_argument("--yaws", type=float, nargs="+", default=[0.0, 180.0], help="station yaws, deg")
    ap.add_argument("--target-sigma", type=float, default=0.005)
    ap.add_argument("--max-stations", type=int, default=12)
    ap.add_argument("--base", default="survey-quick", help="scenario whose tank, rig, errors and acquisition are used")
    ap.add_argument("--base-seed", type=int, default=100)
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--seeds", default="0-7", help="e.g. 0-7 or 1,4,9")
    ap.add_argument("--run", help="recorded run directory (mode vo)")
    ap.add_argument("--methods", default="shared,per_acquisition",
                    help="pose_errors models of fusion.pipeline.leak_map, comma separated")
    ap.add_argument("--cache", default=str(Path(tempfile.gettempdir()) / "rhinous_leak_coverage"))
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    if args.mode == "scenarios":
        res = run_scenarios(args)
        print(json.dumps(res["summary"], indent=1))
        out = (Path(args.out) if args.out else Path(__file__).resolve().parent / "results" /
               f"leak_coverage_scenarios_{args.plan}_{args.outlets}.json")
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(res, indent=1) + "\n")
        print(f"wrote {out}")
        return 0
    from fusion import pipeline as P
    from fusion.frames import load_frame_chain

    chain = load_frame_chain(P.DEFAULT_FRAMES)
    seeds = _seeds(args.seeds)
    methods = [m for m in args.methods.split(",") if m]
    if args.mode == "full":
        items = (_prepare_full(s, Path(args.cache)) for s in seeds)
    else:
        if not args.run:
            ap.error("--mode vo needs --run")
        items = _vo_items(args.run, seeds)
    per = {m: [] for m in methods}
    exact = {m: [] for m in methods}
    t_all = time.perf_counter()
    for it in items:
        line = [f"seed {it['seed']}"]
        for m in methods:
            r = _fit(it, it["poses"], chain, m)
            r["seed"] = it["seed"]
            per[m].append(r)
            line.append(f"{m}: d_xy {math.sqrt(r['d2_xy']):.2f} d_3d {math.sqrt(r['d2_3d']):.2f} s {r['scale']:.2f}")
            if args.mode == "full":
                x = _fit(it, it["exact"], chain, m)
                x["seed"] = it["seed"]
                exact[m].append(x)
                line.append(f"exact d_xy {math.sqrt(x['d2_xy']):.2f} d_3d {math.sqrt(x['d2_3d']):.2f}")
        print("  ".join(line), flush=True)
    res = {"benchmark": "leak_coverage", "mode": args.mode, "seeds": seeds, "run": args.run,
           "machine": {"python": platform.python_version(), "cpus": os.cpu_count(),
                       "load_avg": list(os.getloadavg())},
           "total_s": time.perf_counter() - t_all,
           "methods": {m: {"estimated_poses": {"summary": _stats(per[m]), "runs": per[m]}} for m in methods}}
    if args.mode == "full":
        for m in methods:
            res["methods"][m]["exact_poses"] = {"summary": _stats(exact[m]), "runs": exact[m]}
    for m in methods:
        for k, v in res["methods"][m].items():
            s = v["summary"]
            print(f"{m:16s} {k:15s} top view mean d2 {s['xy']['mean_d2']:.2f} (2), inside 2 sigma "
                  f"{100 * s['xy']['inside_2_sigma']:.0f} % (86.5); 3-D mean d2 {s['3d']['mean_d2']:.2f} (3), "
                  f"{100 * s['3d']['inside_2_sigma']:.0f} % (73.8); median s {s['scale_median']:.2f}")
    out = (Path(args.out) if args.out else
           Path(__file__).resolve().parent / "results" / f"leak_coverage_{args.mode}.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=1) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
