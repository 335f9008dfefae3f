"""The simulated VO run used by ``rhinous vo --simulate``, the tests and the benchmark.

:func:`demo_scenario` drives 1500 mm straight over a grating floor with a fast-motion
(dropped-frame, low-overlap) stretch near the start and a plain wooden bridge (no features)
later on, the two failure kinds of the thesis's Table 3.2. :func:`evaluate` runs the VO with
and without compensation and reports the end-point error per axis, the failures found and
the regular grating rate GR over each failed stretch before and after compensation.
"""

from __future__ import annotations

import numpy as np

from .calibration import ground_homography_from_checkerboard
from .grating import build_mosaic, detect_cells, grating_rate
from .metrics import error_rate_per_1500
from .render import (CameraRig, GratingFloor, Trajectory, default_top_view, render_checkerboard_on_floor,
                     render_sequence)
from .vo import VOConfig, run_vo

__all__ = ["demo_scenario", "calibrate_rig", "evaluate"]


def demo_scenario(*, length: float = 1.5, fast_factor: int = 40, bridge: bool = True,
                  fast: bool = True, turns: bool = False, seed: int = 0, rig: CameraRig | None = None):
    """Render the demo drive.

    Parameters
    ----------
    length : float
        Distance driven, m.
    fast_factor : int
        Frames dropped per delivered frame in the fast stretch (40 -> 267 mm per frame at
        200 mm/s, 30 fps: under 11 % overlap of the 300 mm window).
    bridge, fast : bool
        Include the feature-less bridge / the fast stretch.
    turns : bool
        Drive ``length`` in three legs with +20 / -20 deg pure rotations in between.
    seed : int
    rig : CameraRig, optional

    Returns
    -------
    seq : SyntheticSequence
    injected : dict
        ``fast`` (t0, t1) and ``bridge`` (x0, x1) world m of what was injected.
    """
    rig = CameraRig() if rig is None else rig
    patches, injected, stretches = [], {}, []
    if bridge:
        x0 = 0.56 + 0.49 * length
        x1 = x0 + 0.3 * length
        patches.append((x0, x1, -1.0, 1.0))
        injected["bridge"] = (x0, x1)
    if fast:
        t0 = 0.3
        t1 = t0 + 2 * fast_factor / rig.fps - 1e-6
        stretches.append((t0, t1, fast_factor))
        injected["fast"] = (t0, t1)
    if turns:
        leg = length / 3
        segs = [("forward", leg), ("turn", np.deg2rad(20)), ("forward", leg), ("turn", np.deg2rad(-20)),
                ("forward", leg)]
    else:
        segs = [("forward", length)]
    floor = GratingFloor(x_range=(-0.6, length + 1.0), y_range=(-0.8, 0.8), plain_patches=patches, seed=seed)
    seq = render_sequence(Trajectory(segs), rig=rig, floor=floor, fast_stretches=stretches, seed=seed + 1)
    return seq, injected


def calibrate_rig(rig: CameraRig, *, origin=(0.40, -0.08), mm_per_px: float = 1.0):
    """Calibrate the top view of ``rig`` from a rendered floor checkerboard (Eq. 3.4).

    Returns the :class:`~robots.vision.calibration.TopView` and the reprojection RMS (px).
    """
    img = render_checkerboard_on_floor(rig, origin)
    h, rms = ground_homography_from_checkerboard(img, (9, 6), 0.025)
    return default_top_view(rig, h_ground_to_image=h, origin=origin, mm_per_px=mm_per_px), rms


def evaluate(seq, top_view, *, config: VOConfig | None = None, mosaic_step: int = 2, margin_frames: int = 45):
    """Run the VO on a synthetic sequence and compare with its ground truth.

    Returns
    -------
    result : VOResult
    summary : dict
        JSON-ready figures: end-point error per axis (raw and compensated, m and mm per
        1500 mm), heading error, failures found, GR over each failed stretch for the truth,
        uncompensated and compensated trajectories.
    """
    res = run_vo(seq.frames, seq.times, top_view, config)
    truth = seq.poses - seq.poses[0]
    length = seq.trajectory.length

    def end(p):
        err = p[-1] - truth[-1]
        return {"x_m": float(err[0]), "y_m": float(err[1]),
                "theta_deg": float(np.rad2deg(err[2])),
                "rate_mm_per_1500": [float(v) for v in error_rate_per_1500(p[-1, :2], truth[-1, :2],
                                                                           path_length=length)]}

    failures = []
    for sp in res.spans:
        entry = sp.as_dict()
        lo, hi = max(sp.first - margin_frames, 0), min(sp.last + margin_frames + 1, len(seq.frames))
        for name, poses in (("truth", seq.poses), ("uncompensated", res.poses_raw), ("compensated", res.poses)):
            m = build_mosaic(seq.frames, poses - poses[0] + [0, 0, poses[0, 2]] if name == "truth" else poses,
                             top_view, step=mosaic_step, frame_indices=np.arange(lo, hi))
            try:
                cells = detect_cells(m, cell=seq.floor.cell, bar_width=seq.floor.bar_width)
                entry[f"gr_{name}"] = float(grating_rate(cells))
                entry[f"cells_visible_{name}"] = len(cells)
            except Exception as exc:  # no visible cell in this stretch: report, do not fail the run
                entry[f"gr_{name}"] = None
                entry[f"gr_{name}_note"] = str(exc)
        failures.append(entry)
    summary = {
        "frames": int(len(seq.frames)),
        "duration_s": float(seq.times[-1] - seq.times[0]),
        "path_length_m": float(length),
        "end_point_error_uncompensated": end(res.poses_raw),
        "end_point_error_compensated": end(res.poses),
        "failures": failures,
        "mean_features": float(np.mean(res.n_features)),
        "mean_match_ratio": float(np.mean(res.ratio[1:])) if res.ratio.size > 1 else 1.0,
    }
    return res, summary
