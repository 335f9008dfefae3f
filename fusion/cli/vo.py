"""``rhinous vo``: top-view visual odometry with failure compensation (thesis ch. 3).

* ``rhinous vo FRAMES_DIR --calib CALIB.toml --out DIR`` - top-view VO over a folder of
  frames: ``trajectory.csv``, ``failures.json``, ``mosaic.png``, ``summary.json`` (with GR).
* ``rhinous vo --simulate --out DIR`` - the same on the synthetic 1500 mm grating drive with
  a fast stretch and a plain bridge; ``summary.json`` adds the end-point error per axis and
  GR before / after compensation against the ground truth.

OpenCV (extra ``vision``) is imported when the command runs, so ``rhinous --help`` and the
other commands work without it.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np

from ultrasound.errors import ConfigError, DataError

from ._paths import usable_out


def _write_trajectory(path: Path, res) -> None:
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["t_s", "x_m", "y_m", "theta_rad", "var_x", "var_y", "var_theta", "cov_xy",
                    "x_raw_m", "y_raw_m", "theta_raw_rad", "F_n", "R_n", "failure", "pattern", "cluster"])
        for k in range(res.times.size):
            c = res.covariance[k]
            w.writerow([f"{res.times[k]:.6f}", *(f"{v:.6f}" for v in res.poses[k]),
                        *(f"{v:.4e}" for v in (c[0, 0], c[1, 1], c[2, 2], c[0, 1])),
                        *(f"{v:.6f}" for v in res.poses_raw[k]), int(res.n_features[k]), f"{res.ratio[k]:.4f}",
                        res.cause[k], res.pattern[k], int(res.cluster[k])])


def _gr(frames, poses, tv, idx, step, **kw):
    from robots.vision.grating import build_mosaic, detect_cells, grating_rate
    m = build_mosaic(frames, poses, tv, step=step, frame_indices=idx)
    try:
        return float(grating_rate(detect_cells(m, **kw))), m
    except DataError:
        return None, m


def _write_outputs(out: Path, frames, res, tv, summary: dict, grating_kw=None) -> None:
    from robots.vision import require_opencv
    cv2 = require_opencv()
    kw = grating_kw or {}
    n = len(frames)
    step = max(1, n // 200)
    gr_all, mosaic = _gr(frames, res.poses, tv, np.arange(n), step, **kw)
    cv2.imwrite(str(out / "mosaic.png"), mosaic.image)
    _write_trajectory(out / "trajectory.csv", res)
    fails = summary.setdefault("failures", [s.as_dict() for s in res.spans])
    for entry, sp in zip(fails, res.spans):
        if "gr_compensated" not in entry:
            idx = np.arange(max(sp.first - 45, 0), min(sp.last + 46, n))
            entry["gr_uncompensated"] = _gr(frames, res.poses_raw, tv, idx, 2, **kw)[0]
            entry["gr_compensated"] = _gr(frames, res.poses, tv, idx, 2, **kw)[0]
    (out / "failures.json").write_text(json.dumps(fails, indent=2))
    summary["gr_map"] = gr_all
    summary["end_pose"] = {"x_m": float(res.poses[-1, 0]), "y_m": float(res.poses[-1, 1]),
                           "theta_rad": float(res.poses[-1, 2])}
    summary["end_pose_uncompensated"] = {"x_m": float(res.poses_raw[-1, 0]), "y_m": float(res.poses_raw[-1, 1]),
                                         "theta_rad": float(res.poses_raw[-1, 2])}
    (out / "summary.json").write_text(json.dumps(summary, indent=2))


def run(args) -> int:
    """``rhinous vo``: VO over a frames folder or the simulated drive; needs OpenCV (extra ``vision``)."""
    usable_out(args.out, "dir")
    from robots.vision import require_opencv
    cv2 = require_opencv()
    from robots.vision.calibration import load_calibration, save_calibration
    from robots.vision.dataset import _frame_times, list_images
    from robots.vision.vo import VOConfig, run_vo

    from acquisition.files import claim_output_dir
    od = claim_output_dir(args.out, command="vo", force=args.force)
    for name in ("mosaic.png", "trajectory.csv", "failures.json", "summary.json", "calib.toml", "frames"):
        od.file(name)
    out = od.path
    cfg = VOConfig(min_features=args.min_features, min_match_ratio=args.min_match_ratio)
    if args.simulate:
        from robots.vision.render import CameraRig
        from robots.vision.simulate import calibrate_rig, demo_scenario, evaluate
        if args.frames_dir:
            raise ConfigError("give either FRAMES_DIR or --simulate, not both")
        out.mkdir(parents=True, exist_ok=True)
        rig = CameraRig()
        tv, rms = calibrate_rig(rig)
        seq, injected = demo_scenario(length=args.length, bridge=not args.no_failures,
                                      fast=not args.no_failures, turns=args.turns)
        res, summary = evaluate(seq, tv, config=cfg)
        summary["calibration_rms_px"] = rms
        summary["injected"] = {k: list(v) for k, v in injected.items()}
        if args.save_frames:
            fdir = out / "frames"
            fdir.mkdir(exist_ok=True)
            with (fdir / "times.csv").open("w", newline="") as fh:
                w = csv.writer(fh)
                w.writerow(["name", "time_s"])
                for k, (f, t) in enumerate(zip(seq.frames, seq.times)):
                    cv2.imwrite(str(fdir / f"frame_{k:05d}.png"), f)
                    w.writerow([f"frame_{k:05d}.png", f"{t:.6f}"])
            save_calibration(out / "calib.toml", tv, fps=rig.fps)
        _write_outputs(out, seq.frames, res, tv, summary,
                       {"cell": seq.floor.cell, "bar_width": seq.floor.bar_width})
        e0, e1 = summary["end_point_error_uncompensated"], summary["end_point_error_compensated"]
        print(f"rhinous vo --simulate: {summary['frames']} frames, {len(res.spans)} failure stretch(es): "
              + ", ".join(f"{s.cause} {s.t_start:.2f}-{s.t_end:.2f} s" for s in res.spans))
        print(f"  end-point error x/y: {1e3 * e0['x_m']:+.1f}/{1e3 * e0['y_m']:+.1f} mm uncompensated, "
              f"{1e3 * e1['x_m']:+.1f}/{1e3 * e1['y_m']:+.1f} mm compensated")
        for f in summary["failures"]:
            if f.get("gr_compensated") is not None:
                print(f"  GR over {f['cause']} stretch: {100 * f['gr_uncompensated']:.0f} % -> "
                      f"{100 * f['gr_compensated']:.0f} %")
        print(f"  written to {out}")
        return 0
    if not args.frames_dir or not args.calib:
        raise ConfigError("rhinous vo needs FRAMES_DIR and --calib CALIB.toml (or --simulate)")
    tv, fps_cal = load_calibration(args.calib)
    files = list_images(args.frames_dir)
    fps = args.fps or fps_cal or 30.0
    times = _frame_times(files, args.frames_dir, fps)
    frames = []
    for f in files:
        img = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise DataError(f"cannot read image {f}")
        frames.append(img)
    out.mkdir(parents=True, exist_ok=True)
    res = run_vo(frames, times, tv, cfg)
    summary = {"frames": len(frames), "duration_s": float(times[-1] - times[0]),
               "mean_features": float(np.mean(res.n_features))}
    _write_outputs(out, frames, res, tv, summary)
    print(f"rhinous vo: {len(frames)} frames, end pose x {res.poses[-1, 0]:.3f} m, y {res.poses[-1, 1]:.3f} m, "
          f"theta {np.rad2deg(res.poses[-1, 2]):.1f} deg; {len(res.spans)} failure stretch(es); written to {out}")
    return 0


def register(subparsers) -> None:
    """Add ``rhinous vo`` to the command line."""
    p = subparsers.add_parser("vo", help="top-view visual odometry with failure compensation",
                              description="Top-view visual odometry (thesis ch. 3) over a frames folder, "
                                          "or over a simulated grating drive with --simulate.")
    p.add_argument("frames_dir", nargs="?", help="folder of frames (sorted by name; times from times.csv or --fps)")
    p.add_argument("--calib", help="calibration TOML (floor homography, top view, R_c)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--force", action="store_true", help="replace files in an --out folder this command did not create")
    p.add_argument("--simulate", action="store_true", help="run on the synthetic grating drive instead")
    p.add_argument("--length", type=float, default=1.5, help="simulated drive length, m (default 1.5)")
    p.add_argument("--no-failures", action="store_true", help="simulate without the fast stretch and bridge")
    p.add_argument("--turns", action="store_true", help="simulate three legs with +/-20 deg turns")
    p.add_argument("--save-frames", action="store_true", help="also write the simulated frames (PNG) and calib")
    p.add_argument("--fps", type=float, default=None, help="frame rate when the folder has no times.csv")
    p.add_argument("--min-features", type=int, default=250, help="F_n threshold (default 250)")
    p.add_argument("--min-match-ratio", type=float, default=0.25, help="R_n threshold (default 0.25)")
    p.set_defaults(func=run)
