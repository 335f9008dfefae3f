"""Calibration, floor homography (Eq. 3.4), top view and planar geometry."""

import numpy as np
import pytest

from robots.vision.calibration import (TopView, apply_homography, calibrate_intrinsics, fit_homography,
                                       ground_homography_from_checkerboard, load_calibration, save_calibration)
from robots.vision.geometry import (camera_to_robot_motion, fit_rigid_2d, integrate_increments, se2, se2_inverse,
                                    se2_params)
from robots.vision.render import (CameraRig, default_top_view, render_checkerboard_on_floor,
                                  render_checkerboard_view)
from ultrasound.errors import ConfigError, GeometryError, RhinousError, ShapeError

H_TRUE = np.array([[820.0, -35.0, 640.0], [12.0, -610.0, 700.0], [0.02, 0.9, 1.0]])


def test_fit_homography_exact_and_least_squares():
    rng = np.random.default_rng(3)
    src = rng.uniform(-0.3, 0.3, (40, 2))
    dst = apply_homography(H_TRUE, src)
    h = fit_homography(src, dst)
    assert np.allclose(apply_homography(h, src), dst, atol=1e-6)
    # with noise, Eq. 3.4 minimises the reprojection error: no worse than the true H, and near it
    noisy = dst + rng.normal(0, 0.5, dst.shape)
    h = fit_homography(src, noisy)
    err_fit = np.sum((apply_homography(h, src) - noisy) ** 2)
    err_true = np.sum((apply_homography(H_TRUE, src) - noisy) ** 2)
    assert err_fit <= err_true
    grid = rng.uniform(-0.3, 0.3, (100, 2))
    assert np.max(np.linalg.norm(apply_homography(h, grid) - apply_homography(H_TRUE, grid), axis=1)) < 1.0


def test_fit_homography_rejects_degenerate_points():
    line = np.stack([np.linspace(0, 1, 6), 2 * np.linspace(0, 1, 6)], axis=1)
    with pytest.raises(GeometryError, match="collinear"):
        fit_homography(line, line + 1)
    three_on_a_line = np.array([[0, 0], [1, 0], [2, 0], [0, 1]], float)
    with pytest.raises(GeometryError, match="collinear"):
        fit_homography(three_on_a_line, three_on_a_line * 2)
    with pytest.raises(ShapeError, match="at least 4"):
        fit_homography(np.zeros((3, 2)), np.zeros((3, 2)))
    with pytest.raises(ShapeError):
        fit_homography(np.zeros((5, 2)), np.zeros((4, 2)))


@pytest.mark.parametrize("origin", [(0.40, -0.08), (0.37, -0.13)])
def test_floor_checkerboard_homography_matches_the_camera(origin):
    rig = CameraRig()
    img = render_checkerboard_on_floor(rig, origin)
    h, rms = ground_homography_from_checkerboard(img, (9, 6), 0.025)
    assert rms < 0.3
    b2r = np.array([[1, 0, origin[0]], [0, 1, origin[1]], [0, 0, 1.0]])
    h_true = rig.ground_to_image() @ b2r
    pts = np.stack(np.meshgrid(np.linspace(-0.05, 0.25, 7), np.linspace(-0.1, 0.25, 7)), -1).reshape(-1, 2)
    err = np.linalg.norm(apply_homography(h, pts) - apply_homography(h_true, pts), axis=1)
    assert err.max() < 0.5  # px, over the whole top-view window


def test_top_view_is_metric():
    """Corners of the floor checkerboard, found in the top view, lie at their metric positions."""
    import cv2
    rig = CameraRig()
    origin = (0.40, -0.08)
    tv = default_top_view(rig, origin=origin, mm_per_px=0.5)
    top = tv.warp(render_checkerboard_on_floor(rig, origin))
    ok, corners = cv2.findChessboardCorners(top, (9, 6))
    assert ok
    corners = cv2.cornerSubPix(top, corners, (5, 5), (-1, -1),
                               (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-3)).reshape(-1, 2)
    ground = tv.pixels_to_ground(corners)
    i, j = np.mgrid[0:6, 0:9]
    expect = np.stack([j.ravel(), i.ravel()], 1) * 0.025
    # OpenCV may list the corners from either end; compare as sets
    d = np.linalg.norm(ground[:, None, :] - expect[None, :, :], axis=2).min(axis=1)
    assert d.max() < 0.7e-3


def test_top_view_outside_frame_and_bad_frame_size():
    rig = CameraRig()
    with pytest.raises(GeometryError, match="inside"):
        default_top_view(rig, near=0.05, far=0.30).mask
    tv = default_top_view(rig)
    with pytest.raises(ShapeError, match="720"):
        tv.warp(np.zeros((100, 100), np.uint8))


def test_calibrate_intrinsics_recovers_K():
    rig = CameraRig(width=640, height=360)
    k = rig.K
    views = []
    for rv, tv in [((0.3, 0.2, 0.05), (-0.10, -0.06, 0.45)), ((-0.35, 0.1, -0.1), (-0.12, -0.05, 0.5)),
                   ((0.1, -0.4, 0.2), (-0.08, -0.07, 0.42)), ((-0.2, -0.3, 0.0), (-0.11, -0.04, 0.55)),
                   ((0.4, 0.0, 0.3), (-0.10, -0.09, 0.5))]:
        views.append(render_checkerboard_view(k, rv, tv, (640, 360)))
    k_est, dist, rms = calibrate_intrinsics(views, (9, 6), 0.025)
    assert rms < 0.5
    assert abs(k_est[0, 0] - k[0, 0]) / k[0, 0] < 0.02
    assert abs(k_est[1, 1] - k[1, 1]) / k[1, 1] < 0.02
    assert abs(k_est[0, 2] - k[0, 2]) < 8 and abs(k_est[1, 2] - k[1, 2]) < 8
    with pytest.raises(GeometryError, match="at least 3"):
        calibrate_intrinsics([np.full((360, 640), 128, np.uint8)] * 3, (9, 6), 0.025)


def test_calibration_toml_roundtrip(tmp_path):
    rig = CameraRig()
    tv = default_top_view(rig)
    save_calibration(tmp_path / "c.toml", tv, fps=30.0)
    tv2, fps = load_calibration(tmp_path / "c.toml")
    assert fps == 30.0
    assert np.allclose(tv2.h_ground_to_image, tv.h_ground_to_image)
    assert tv2.x_range == tv.x_range and tv2.r_c == tv.r_c and tv2.shape == tv.shape
    (tmp_path / "bad.toml").write_text("[camera]\nwidth = 10\nheight = 10\n")
    with pytest.raises(ConfigError, match="homography"):
        load_calibration(tmp_path / "bad.toml")
    with pytest.raises(ConfigError, match="does not exist"):
        load_calibration(tmp_path / "none.toml")
    good = (tmp_path / "c.toml").read_text()
    (tmp_path / "typo.toml").write_text(good.replace("mm_per_px", "mm_per_pix"))
    with pytest.raises(ConfigError, match=r"\[top_view\] has unknown key\(s\) \['mm_per_pix'\]"):
        load_calibration(tmp_path / "typo.toml")
    (tmp_path / "latin1.toml").write_bytes(b"# cam\xe9ra\n" + good.encode())
    with pytest.raises(ConfigError, match="not UTF-8"):
        load_calibration(tmp_path / "latin1.toml")


def test_fit_rigid_2d_with_outliers():
    rng = np.random.default_rng(5)
    src = rng.uniform(-0.2, 0.2, (200, 2))
    th, b = 0.07, np.array([0.012, -0.004])
    r = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    dst = src @ r.T + b + rng.normal(0, 2e-4, src.shape)
    dst[:60] = rng.uniform(-0.2, 0.2, (60, 2))  # 30 % outliers
    p, inl, cov = fit_rigid_2d(src, dst, threshold=1e-3)
    assert np.allclose(p, [b[0], b[1], th], atol=[1e-4, 1e-4, 1e-3])
    assert inl[60:].mean() > 0.95 and inl[:60].mean() < 0.1
    assert np.all(np.linalg.eigvalsh(cov) > 0)
    assert fit_rigid_2d(src[:3], dst[:3], threshold=1e-3)[0] is None


def test_camera_to_robot_motion_against_truth():
    """R_c offset: a pure robot rotation moves the camera frame sideways (Eq. 3.9)."""
    r_c = np.array([0.40, -0.08])
    for robot_inc in ([0.0, 0.0, 0.05], [0.007, 0.001, -0.02], [0.01, 0.0, 0.0]):
        m_robot = se2(*robot_inc)
        t = se2(r_c[0], r_c[1], 0.0)
        cam_inc = se2_params(se2_inverse(t) @ m_robot @ t)
        assert np.allclose(camera_to_robot_motion(cam_inc, r_c), robot_inc, atol=1e-12)
    cam = se2_params(se2_inverse(se2(0.4, 0, 0)) @ se2(0, 0, 0.05) @ se2(0.4, 0, 0))
    assert abs(cam[1]) > 10 * abs(cam[0])  # lateral motion of the camera frame


def test_integrate_increments_closes_a_square():
    inc = [[0, 0, 0]] + [[1.0, 0.0, np.pi / 2]] * 4
    poses, cov = integrate_increments(inc, inc_cov=np.tile(np.eye(3) * 1e-4, (5, 1, 1)))
    assert np.allclose(poses[-1, :2], 0, atol=1e-12)
    assert np.all(np.diff([np.trace(c) for c in cov]) > 0)


def test_errors_are_rhinous_errors():
    with pytest.raises(RhinousError):
        fit_homography([[0, 0]] * 4, [[0, 0]] * 4)


def test_top_view_undistorts_with_intrinsics():
    """With K and lens distortion the remap undoes the distortion: same top view as a pinhole."""
    import cv2
    rig = CameraRig()
    k = rig.K
    dist = np.array([-0.12, 0.03, 0.0005, -0.0003, 0.0])
    pinhole = render_checkerboard_on_floor(rig, (0.40, -0.08), noise=0.0)
    # distorted frame: each distorted pixel shows the pinhole image at its undistorted position
    vv, uu = np.mgrid[0:rig.height, 0:rig.width].astype(np.float32)
    und = cv2.undistortPoints(np.stack([uu, vv], -1).reshape(-1, 1, 2), k, dist, P=k).reshape(rig.height, rig.width, 2)
    distorted = cv2.remap(pinhole, und[..., 0], und[..., 1], cv2.INTER_LINEAR)
    plain = default_top_view(rig)
    tv = TopView(plain.h_ground_to_image, plain.x_range, plain.y_range, plain.mm_per_px, plain.r_c,
                 plain.image_size, k, dist)
    a = plain.warp(pinhole).astype(float)
    b = tv.warp(distorted).astype(float)
    c = plain.warp(distorted).astype(float)
    inner = (slice(10, -10), slice(10, -10))
    assert np.mean(np.abs(a - b)[inner]) < 3.0           # grey levels
    assert np.mean(np.abs(a - c)[inner]) > 4 * np.mean(np.abs(a - b)[inner])
