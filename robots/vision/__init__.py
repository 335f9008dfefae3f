"""Camera-side methods: top-view visual odometry with failure compensation (thesis ch. 3),
blur-filtered SfM datasets for the wire-driven arm (ch. 5), and reconstruction metrics.

Modules: :mod:`~robots.vision.calibration` (intrinsics, floor homography, top view),
:mod:`~robots.vision.render` (synthetic grating-floor sequences with ground truth),
:mod:`~robots.vision.vo` (VO, F_n / R_n, failures, clustering, compensation, pose stream),
:mod:`~robots.vision.grating` (mosaic, lattice detector, GR), :mod:`~robots.vision.blur`
(blur degree D), :mod:`~robots.vision.dataset` (SfM image selection),
:mod:`~robots.vision.metrics` (Acc, Com, error rates, PLY) and
:mod:`~robots.vision.simulate` (the demo run).
"""

from .blur import blur_degree, blur_map, motion_blur, singular_value_share
from .calibration import (TopView, calibrate_intrinsics, fit_homography, ground_homography_from_checkerboard,
                          load_calibration, save_calibration)
from .dataset import Decision, MotionLabel, create_dataset, labels_from_trajectory, load_labels, select_images
from .geometry import camera_to_robot_motion, fit_rigid_2d, integrate_increments
from .grating import Cell, Mosaic, build_mosaic, cells_traversed, detect_cells, grating_rate
from .metrics import ReconstructionScore, accuracy_completeness, error_rate_per_1500, read_ply, write_ply
from .render import CameraRig, GratingFloor, SyntheticSequence, Trajectory, render_sequence
from .vo import (FailureSpan, PoseRecord, PoseStream, VOConfig, VOResult, VisualOdometry, cluster_motion,
                 compensate, motion_flag, recognize_failures, run_vo)

__all__ = [
    "blur_degree", "blur_map", "motion_blur", "singular_value_share",
    "TopView", "calibrate_intrinsics", "fit_homography", "ground_homography_from_checkerboard",
    "load_calibration", "save_calibration",
    "Decision", "MotionLabel", "create_dataset", "labels_from_trajectory", "load_labels", "select_images",
    "camera_to_robot_motion", "fit_rigid_2d", "integrate_increments",
    "Cell", "Mosaic", "build_mosaic", "cells_traversed", "detect_cells", "grating_rate",
    "ReconstructionScore", "accuracy_completeness", "error_rate_per_1500", "read_ply", "write_ply",
    "CameraRig", "GratingFloor", "SyntheticSequence", "Trajectory", "render_sequence",
    "FailureSpan", "PoseRecord", "PoseStream", "VOConfig", "VOResult", "VisualOdometry", "cluster_motion",
    "compensate", "motion_flag", "recognize_failures", "run_vo",
]
