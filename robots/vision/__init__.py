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

#: Where each public name lives; the submodule is imported on first use (PEP 562), so
#: ``import robots.vision`` and the OpenCV-free modules (metrics, geometry) need no OpenCV.
_WHERE = {
    "blur_degree": "blur",
    "blur_map": "blur",
    "motion_blur": "blur",
    "singular_value_share": "blur",
    "TopView": "calibration",
    "calibrate_intrinsics": "calibration",
    "fit_homography": "calibration",
    "ground_homography_from_checkerboard": "calibration",
    "load_calibration": "calibration",
    "save_calibration": "calibration",
    "Decision": "dataset",
    "MotionLabel": "dataset",
    "create_dataset": "dataset",
    "labels_from_trajectory": "dataset",
    "load_labels": "dataset",
    "select_images": "dataset",
    "camera_to_robot_motion": "geometry",
    "fit_rigid_2d": "geometry",
    "integrate_increments": "geometry",
    "Cell": "grating",
    "Mosaic": "grating",
    "build_mosaic": "grating",
    "cells_traversed": "grating",
    "detect_cells": "grating",
    "grating_rate": "grating",
    "ReconstructionScore": "metrics",
    "accuracy_completeness": "metrics",
    "error_rate_per_1500": "metrics",
    "read_ply": "metrics",
    "write_ply": "metrics",
    "CameraRig": "render",
    "GratingFloor": "render",
    "SyntheticSequence": "render",
    "Trajectory": "render",
    "render_sequence": "render",
    "FailureSpan": "vo",
    "PoseRecord": "vo",
    "PoseStream": "vo",
    "VOConfig": "vo",
    "VOResult": "vo",
    "VisualOdometry": "vo",
    "cluster_motion": "vo",
    "compensate": "vo",
    "motion_flag": "vo",
    "recognize_failures": "vo",
    "run_vo": "vo",
}

__all__ = [
    "require_opencv",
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


def require_opencv():
    """The ``cv2`` module, or :class:`~ultrasound.errors.MissingExtraError` naming the extra to
    install (``pip install 'rhinous[vision]'``)."""
    from ._cv import cv2
    return cv2


def __getattr__(name):
    if name in _WHERE:
        import importlib
        value = getattr(importlib.import_module(f".{_WHERE[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_WHERE))
