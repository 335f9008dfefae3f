"""Stage times of the full ``rhinous demo`` and the voxels compounded per second.

Runs the full demo survey (``fusion/configs/demo/survey.toml``: simulated robots, UVP
ensembles and full-matrix captures through the recorder) and its processing (alignment,
UVP, TFM, leak fit, debris compounding, products), timing every stage as the demo reports
it. Then times the debris compounding of the same TFM images on the same voxel grid with
both back ends of :func:`fusion.debris.compound` (numba scatter-add and the numpy
reference), best of ``--repeat``: pixels and known voxels compounded per second and the
numba / numpy ratio, measured in the same run. Writes ``benchmarks/results/demo.json``
(with the load average, since the machine is shared).

Run: ``.venv/bin/python benchmarks/demo.py [--quick] [--repeat N] [--out FILE]``
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

from acquisition.progress import QUIET_HELP, Progress


def _best(fn, repeat, progress, name):
    ts = []
    out = None
    for _ in progress.iter(range(repeat), name, unit="repeat"):
        t0 = time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t0)
    return min(ts), float(np.median(ts)), out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="the reduced survey instead of the full one")
    ap.add_argument("--repeat", type=int, default=5, help="repeats of the compounding timing")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "demo.json"))
    ap.add_argument("--quiet", action="store_true", help=QUIET_HELP)
    args = ap.parse_args()

    from fusion.cli.demo import run_demo
    from fusion.debris import VoxelGrid, compound
    from fusion.frames import load_frame_chain
    from fusion.pipeline import DEFAULT_FRAMES, Refusal, align, process_fmc, read_recording, sensor_poses

    prog = Progress(quiet=args.quiet)
    load0 = os.getloadavg()
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        s = run_demo(Path(tmp) / "demo", quick=args.quick, progress=prog)
        wall = time.perf_counter() - t0
        # the same TFM images and world pixel positions the demo compounded
        chain = load_frame_chain(DEFAULT_FRAMES)
        with read_recording(Path(tmp) / "demo" / "run") as rec:
            al = align(rec)
            fmc = process_fmc(rec, al)
        poses = sensor_poses(al, [f.t_ns for f in fmc])
        imgs, pix = [], []
        for it, ps in zip(fmc, poses):
            if not isinstance(ps, Refusal):
                imgs.append(it.image)
                pix.append(chain.to_world(it.grid, ps.pose, ps.depth, ps.angle))
        grid = VoxelGrid.around(np.concatenate([p.reshape(-1, 3) for p in pix]), 1e-3, margin=2e-3)
        compound(imgs[:1], pix[:1], grid=grid, backend="numba")          # JIT warm-up
        t_nb, t_nb_med, vol = _best(lambda: compound(imgs, pix, grid=grid, backend="numba"), args.repeat, prog,
                                    "compounding, numba")
        t_np, t_np_med, vol_np = _best(lambda: compound(imgs, pix, grid=grid, backend="numpy"), args.repeat, prog,
                                       "compounding, numpy")
    n_pix = int(sum(im.size for im in imgs))
    known = int(vol.known.sum())
    res = {
        "benchmark": "demo", "survey": s["demo"], "quick": bool(args.quick),
        "stage_times_s": s["times_s"], "wall_s": wall,
        "summary": {"outlet_error_mm": s.get("leak", {}).get("error_mm"),
                    "outlet_sigma_xyz_mm": s.get("leak", {}).get("sigma_xyz_mm"),
                    "debris_scores": s.get("debris", {}).get("scores"),
                    "debris_scores_exact_poses": s.get("debris_exact_poses", {}).get("scores"),
                    "all_checks_pass": s["all_checks_pass"]},
        "compounding": {"images": len(imgs), "pixels": n_pix, "grid_voxels": grid.size, "known_voxels": known,
                        "numba_best_s": t_nb, "numba_median_s": t_nb_med,
                        "numpy_best_s": t_np, "numpy_median_s": t_np_med,
                        "pixels_per_s_numba": n_pix / t_nb, "pixels_per_s_numpy": n_pix / t_np,
                        "known_voxels_per_s_numba": known / t_nb, "known_voxels_per_s_numpy": known / t_np,
                        "speedup_numba_over_numpy": t_np / t_nb,
                        "max_abs_difference_mean": float(np.max(np.abs(vol.mean - vol_np.mean)))},
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version(),
                    "loadavg_before": load0, "loadavg_after": os.getloadavg()},
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=2) + "\n")
    print(f"demo ({s['demo']}): {wall:.1f} s wall; stages: "
          + ", ".join(f"{k} {v:.2f} s" for k, v in s["times_s"].items()))
    c = res["compounding"]
    print(f"compounding {c['images']} images, {c['pixels']} pixels into {c['grid_voxels']} voxels "
          f"({c['known_voxels']} known): numba {c['pixels_per_s_numba'] / 1e6:.2f} Mpixel/s "
          f"({c['known_voxels_per_s_numba'] / 1e6:.3f} M known voxels/s), numpy "
          f"{c['pixels_per_s_numpy'] / 1e6:.2f} Mpixel/s; ratio {c['speedup_numba_over_numpy']:.1f}x")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
