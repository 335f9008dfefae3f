"""Throughput of the top-view VO on 1280 x 720 frames and of the blur degree (not a test).

Frames: the synthetic grating drive of ``rhinous vo --simulate`` (thesis camera: 1280 x 720,
30 fps, 400 mm, 50 deg; 300 mm x 360 mm top view at 1 mm/px; up to 1000 ORB features).
Timed stages, per frame: the top-view warp alone, the full VO step (warp + ORB + matching +
robust rigid fit) and the blur degree D (Eq. 5.1, 20 px windows every 10 px) on the full
1280 x 720 frame and on a 640 x 360 downscale. The target is the camera's 30 fps for the
VO. Each stage is warmed up once, then run in ``--rounds`` interleaved rounds; the median
per-round rate is reported. The VO figure is compared with the reference of the same run:
the warp alone (the least any top-view VO must do per frame).

Usage::

    python benchmarks/vo.py [--frames 90] [--rounds 3] [--out benchmarks/results/vo.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path

import cv2
import numpy as np

from acquisition.progress import QUIET_HELP, Progress
from robots.vision.blur import blur_degree
from robots.vision.render import CameraRig
from robots.vision.simulate import calibrate_rig, demo_scenario
from robots.vision.vo import VisualOdometry


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=90)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--blur-frames", type=int, default=10)
    ap.add_argument("--out", default="benchmarks/results/vo.json")
    ap.add_argument("--quiet", action="store_true", help=QUIET_HELP)
    args = ap.parse_args()

    rig = CameraRig()
    tv, _ = calibrate_rig(rig)
    seq, _ = demo_scenario(length=max(0.2, args.frames / rig.fps * 0.2), bridge=False, fast=False)
    frames = seq.frames[:args.frames]
    times = seq.times[:args.frames]
    small = [cv2.resize(f, (640, 360), interpolation=cv2.INTER_AREA) for f in frames[:args.blur_frames]]
    tv.warp(frames[0])
    blur_degree(frames[0])

    rates = {"warp": [], "vo": [], "blur_1280x720": [], "blur_640x360": []}
    for _ in Progress(quiet=args.quiet).iter(range(args.rounds), "interleaved rounds", unit="round"):
        t = time.perf_counter()
        for f in frames:
            tv.warp(f)
        rates["warp"].append(len(frames) / (time.perf_counter() - t))
        vo = VisualOdometry(tv)
        t = time.perf_counter()
        for f, ti in zip(frames, times):
            vo.process(f, ti)
        rates["vo"].append(len(frames) / (time.perf_counter() - t))
        t = time.perf_counter()
        for f in frames[:args.blur_frames]:
            blur_degree(f)
        rates["blur_1280x720"].append(args.blur_frames / (time.perf_counter() - t))
        t = time.perf_counter()
        for f in small:
            blur_degree(f)
        rates["blur_640x360"].append(args.blur_frames / (time.perf_counter() - t))

    med = {k: statistics.median(v) for k, v in rates.items()}
    result = {
        "frames_per_second": med,
        "all_rounds": rates,
        "vo_keeps_up_with_30_fps": med["vo"] >= 30.0,
        "vo_to_warp_ratio": med["vo"] / med["warp"],
        "frame_size": [rig.width, rig.height],
        "top_view_px": list(tv.shape),
        "n_frames": len(frames),
        "cpu_count": os.cpu_count(),
        "opencv_threads": cv2.getNumThreads(),
        "machine": platform.platform(),
        "python": platform.python_version(),
        "opencv": cv2.__version__,
        "numpy": np.__version__,
    }
    for k, v in med.items():
        print(f"{k:>15s}: {v:8.1f} frames/s")
    print(f"VO {'keeps' if result['vo_keeps_up_with_30_fps'] else 'does NOT keep'} up with 30 fps "
          f"({med['vo'] / 30.0:.2f} x real time); VO / warp-only = {result['vo_to_warp_ratio']:.3f}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"written {out}")


if __name__ == "__main__":
    main()
