"""``rhinous vo``, ``rhinous dataset`` and ``rhinous metrics``: the camera-side methods.

* ``rhinous vo FRAMES_DIR --calib CALIB.toml --out DIR`` - top-view VO over a folder of
  frames: ``trajectory.csv``, ``failures.json``, ``mosaic.png``, ``summary.json`` (with GR).
* ``rhinous vo --simulate --out DIR`` - the same on the synthetic 1500 mm grating drive with
  a fast stretch and a plain bridge; ``summary.json`` adds the end-point error per axis and
  GR before / after compensation against the ground truth.
* ``rhinous dataset FRAMES_DIR --labels LABELS --out DIR`` - blur-filtered SfM image set.
* ``rhinous metrics REC.ply TRUTH.ply --threshold 0.02`` - accuracy and completeness.
"""

from __future__ import annotations

import importlib


def _lazy(name: str):
    """A command handler that imports the OpenCV-based implementation only when it runs,
    so ``rhinous --help`` and the other commands work without the ``vision`` extra."""
    def run(args) -> int:
        return getattr(importlib.import_module("fusion.cli.vo"), name)(args)
    run.__name__ = name
    return run


def register(subparsers) -> None:
    """Add the ``vo``, ``dataset`` and ``metrics`` subcommands."""
    p = subparsers.add_parser("vo", help="top-view visual odometry with failure compensation",
                              description="Top-view visual odometry (thesis ch. 3) over a frames folder, "
                                          "or over a simulated grating drive with --simulate.")
    p.add_argument("frames_dir", nargs="?", help="folder of frames (sorted by name; times from times.csv or --fps)")
    p.add_argument("--calib", help="calibration TOML (floor homography, top view, R_c)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--simulate", action="store_true", help="run on the synthetic grating drive instead")
    p.add_argument("--length", type=float, default=1.5, help="simulated drive length, m (default 1.5)")
    p.add_argument("--no-failures", action="store_true", help="simulate without the fast stretch and bridge")
    p.add_argument("--turns", action="store_true", help="simulate three legs with +/-20 deg turns")
    p.add_argument("--save-frames", action="store_true", help="also write the simulated frames (PNG) and calib")
    p.add_argument("--fps", type=float, default=None, help="frame rate when the folder has no times.csv")
    p.add_argument("--min-features", type=int, default=250, help="F_n threshold (default 250)")
    p.add_argument("--min-match-ratio", type=float, default=0.25, help="R_n threshold (default 0.25)")
    p.set_defaults(func=_lazy("_cmd_vo"))

    d = subparsers.add_parser("dataset", help="blur-filtered SfM dataset for the wire-driven arm",
                              description="Drop transition-motion images and blurred images in the settling "
                                          "windows; write a COLMAP-ready folder (thesis Section 5.2).")
    d.add_argument("frames_dir")
    d.add_argument("--labels", required=True, help="CSV kind,t_start,t_end of the arm's motions")
    d.add_argument("--out", required=True)
    d.add_argument("--fps", type=float, default=10.0, help="frame rate when the folder has no times.csv")
    d.add_argument("--threshold", type=float, default=0.5, help="largest blur degree D kept (default 0.5)")
    d.add_argument("--settle", type=float, default=1.0, help="settling window at each motion end, s")
    d.set_defaults(func=_lazy("_cmd_dataset"))

    m = subparsers.add_parser("metrics", help="accuracy / completeness of a reconstructed cloud",
                              description="Acc = N_acc / N_rec and Com = N_com / N_truth (Eqs. 5.2, 5.3).")
    m.add_argument("reconstruction", help="reconstructed cloud (PLY, m)")
    m.add_argument("truth", help="ground-truth cloud (PLY, m)")
    m.add_argument("--threshold", type=float, default=0.02, help="distance threshold, m (default 0.02)")
    m.add_argument("--json", help="also write the result to this file")
    m.set_defaults(func=_lazy("_cmd_metrics"))
