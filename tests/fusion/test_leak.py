"""Leak map (fusion.leak): outlet localisation against known sinks, the gridded field, products.

Synthetic along-beam data: a survey of sensor poses around an outlet on the floor (z = 0)
of the world frame; at each pose a horizontal and a vertical fan of beams (the two
sub-array planes), gates every 5 mm from 30 to 150 mm; along-beam values from the exact
sink model plus Gaussian noise of a stated standard deviation. The end-to-end test runs
the simulator's WallSink ensembles through the UVP chain from four poses.
"""

import math

import h5py
import numpy as np
import pytest
from scipy import stats

from fusion.leak import (FitOptions, concat, fit_sink, flow_line_intersection, from_line_result, grid_flow, leak_data,
                         sink_velocity)
from fusion.products.leak import save_leak_png, write_gates_vtp, write_grid_vtp, write_leak_hdf5
from ultrasound import DataError, GeometryError, ParameterError, ShapeError

Q14 = 14e-3 / 60.0                       # 14 L/min in m**3/s
OUTLET = np.array([0.0, 0.0, 0.0])
FLOOR = (OUTLET, (0.0, 0.0, 1.0))
UP = np.array([0.0, 0.0, 1.0])
NO_GRID = FitOptions(n_grid=0)           # start from the flow lines only


def rot_z(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def survey(q=Q14, *, outlet=OUTLET, background=(1e-3, -0.5e-3, 0.0), sigma=0.3e-3, model="wall", seed=0,
           n_poses=6, radius=0.13, pose_sigma=0.0, gate_sigma=0.0, yaw_sigma=0.0):
    """Along-beam data from ``n_poses`` sensor poses on a ring at 90..160 mm height.

    ``pose_sigma``: each pose's position error (m, isotropic, shared by its gates);
    ``gate_sigma``: independent per-gate position error; ``yaw_sigma``: each pose's heading
    error (rad) about its sensor origin (gates and beam directions turn with it; the
    position covariance gets the lever-arm term). Returns (LeakData, true positions).
    """
    rng = np.random.default_rng(seed)
    pos, dirs, grp, origins = [], [], [], []
    ranges = np.arange(0.03, 0.1501, 0.005)
    for k in range(n_poses):
        phi = 2 * math.pi * k / n_poses + 0.3
        t = np.array([radius * math.cos(phi), radius * math.sin(phi), 0.09 + 0.07 * (k % 3) / 2])
        yaw = phi + math.pi                                       # facing the centre
        R = rot_z(yaw)
        origins.append(t)
        for a in np.deg2rad([-20.0, -10.0, 0.0, 10.0, 20.0]):
            b = R @ np.array([math.cos(a), math.sin(a), 0.0])                     # X-Y fan
            pos.append(t + ranges[:, None] * b)
            dirs.append(np.broadcast_to(b, (ranges.size, 3)))
            grp.append(np.full(ranges.size, k))
            tilt = -0.6 + a                                                   # X-Z fan, looking down
            b = R @ np.array([math.cos(tilt), 0.0, math.sin(tilt)])
            pos.append(t + ranges[:, None] * b)
            dirs.append(np.broadcast_to(b, (ranges.size, 3)))
            grp.append(np.full(ranges.size, k))
    p = np.concatenate(pos)
    e = np.concatenate(dirs)
    g = np.concatenate(grp)
    # gates in the water above the floor, and no closer to the outlet than 20 mm (where the 14 L/min
    # sink reaches 93 mm/s, the Nyquist velocity of the 4 MHz probe at PRF 1 kHz: UVP aliases there)
    keep = (p[:, 2] > 0.005) & (np.linalg.norm(p - outlet, axis=1) > 0.02)
    p, e, g = p[keep], e[keep], g[keep]
    v = np.einsum("ij,ij->i", sink_velocity(p, outlet, q, background, model=model), e)
    v = v + sigma * rng.standard_normal(v.shape)
    measured_p = p.copy()
    cov = np.zeros((p.shape[0], 3, 3))
    if yaw_sigma:
        o = np.asarray(origins)[g]
        dpsi = yaw_sigma * rng.standard_normal(n_poses)
        rz = np.stack([rot_z(a) for a in dpsi])[g]
        measured_p = o + np.einsum("nij,nj->ni", rz, p - o)
        e = np.einsum("nij,nj->ni", rz, e)                         # the believed beam directions
        arm = np.cross(UP, measured_p - o)
        cov += yaw_sigma**2 * arm[:, :, None] * arm[:, None, :]
    if pose_sigma:
        measured_p = measured_p + (pose_sigma * rng.standard_normal((n_poses, 3)))[g]
        cov += pose_sigma**2 * np.eye(3)
    if gate_sigma:
        measured_p += gate_sigma * rng.standard_normal(p.shape)
        cov += gate_sigma**2 * np.eye(3)
    errors = pose_sigma or gate_sigma or yaw_sigma
    data = leak_data(measured_p, e, v, np.full(v.shape, sigma**2), position_cov=cov if errors else None,
                     group=g if (pose_sigma or yaw_sigma) else None)
    return data, p


def test_sink_model_speeds():
    r = 0.1
    pts = np.array([[r, 0.0, 0.0], [0.0, 0.0, 2 * r]])
    vw = sink_velocity(pts, OUTLET, Q14, model="wall")
    vp = sink_velocity(pts, OUTLET, Q14, model="point")
    assert vw[0] == pytest.approx([-Q14 / (2 * math.pi * r**2), 0.0, 0.0])
    assert vp[1] == pytest.approx([0.0, 0.0, -Q14 / (4 * math.pi * (2 * r) ** 2)])
    # the flux through any hemisphere around the wall outlet is Q
    assert 2 * math.pi * (2 * r) ** 2 * np.linalg.norm(vw[1]) == pytest.approx(Q14)


def test_outlet_within_10_mm_with_exact_positions():
    data, _ = survey(seed=1)
    for wall in (FLOOR, None):
        fit = fit_sink(data, model="wall", wall=wall)
        assert fit.detected and fit.success and not fit.at_bound
        assert np.linalg.norm(fit.outlet - OUTLET) < 0.010
        assert fit.q == pytest.approx(Q14, rel=0.05)
        assert fit.background == pytest.approx([1e-3, -0.5e-3, 0.0], abs=1e-4)
        assert fit.mahalanobis(OUTLET) < 4.0         # a sanity bound; calibration is tested below
    # the point-sink model on point-sink data, off-centre outlet, without a wall
    x0 = np.array([0.03, -0.02, 0.06])
    data, _ = survey(model="point", outlet=x0, seed=2)
    fit = fit_sink(data, model="point")
    assert fit.detected and np.linalg.norm(fit.outlet - x0) < 0.010
    assert fit.q == pytest.approx(Q14, rel=0.05)


def test_flow_line_intersection_is_exact_for_vectors_and_starts_the_fit():
    rng = np.random.default_rng(3)
    p = rng.uniform([-0.1, -0.1, 0.02], [0.1, 0.1, 0.15], (40, 3))
    x0 = np.array([0.01, 0.02, 0.0])
    vec = sink_velocity(p, x0, Q14, model="wall")
    cov = np.broadcast_to(np.eye(3) * 1e-8, (40, 3, 3))
    d = leak_data(p, np.tile([1.0, 0, 0], (40, 1)), vec[:, 0], 1e-8, vectors=vec, vector_cov=cov)
    assert d.n == 120 and d.from_vector.all()                   # 3 components per vector
    back = np.zeros((40, 3))
    np.add.at(back, d.gate, d.values[:, None] * d.directions)   # sum_k u_k (u_k . V) = V
    assert back == pytest.approx(vec, abs=1e-15)
    # a vector measured only in a plane (rank-2 covariance) gives 2 components
    flat = leak_data(p[:1], [[1.0, 0, 0]], [0.0], 1.0, vectors=vec[:1], vector_cov=np.diag([1e-8, 1e-8, 0.0])[None])
    assert flat.n == 2 and np.allclose(flat.directions[:, 2], 0.0)
    # lines along the measured vectors (one component per gate along the vector)
    dv = leak_data(p, vec, np.linalg.norm(vec, axis=1), 1e-8)
    x, _ = flow_line_intersection(dv)
    assert x == pytest.approx(x0, abs=1e-9)
    fit = fit_sink(dv, model="wall", background=False)
    assert fit.init_method == "flow lines"
    assert fit.outlet == pytest.approx(x0, abs=1e-6)
    with pytest.raises(GeometryError, match="parallel"):
        flow_line_intersection(leak_data(p, np.tile([0, 0, 1.0], (40, 1)), np.ones(40), 1.0))


def test_outlet_inside_two_sigma_with_pose_errors_and_coverage_is_calibrated():
    # one instance: 8 mm pose errors shared by each pose's gates
    data, _ = survey(seed=4, pose_sigma=8e-3)
    fit = fit_sink(data, model="wall", wall=FLOOR)
    assert fit.detected
    assert fit.mahalanobis(OUTLET) <= 2.0
    assert np.linalg.norm(fit.outlet - OUTLET) < 0.030
    # calibration over Monte-Carlo surveys: d**2 of the truth follows chi2(2) in the floor plane
    d2, d2_naive = [], []
    for s in range(16):
        data, _ = survey(seed=100 + s, pose_sigma=8e-3, n_poses=4)
        fit = fit_sink(data, model="wall", wall=FLOOR, options=NO_GRID)
        d2.append(fit.mahalanobis(OUTLET) ** 2)
        naive = fit_sink(data._replace(position_cov=np.zeros_like(data.position_cov)), model="wall",
                         wall=FLOOR, options=NO_GRID)
        d2_naive.append(naive.mahalanobis(OUTLET) ** 2)
    d2 = np.asarray(d2)
    inside = np.mean(d2 <= stats.chi2.ppf(0.95, 2))
    assert inside >= 0.8                                         # nominal 95 %
    assert 0.8 < np.mean(d2) < 4.0                               # nominal 2
    # ignoring the pose errors gives overconfident ellipses: the folding matters
    assert np.mean(d2_naive) > 1.5 * np.mean(d2)
    # VO-like errors: 5 mm and 1.5 deg of heading per pose (lever arm up to 150 mm)
    d2 = [fit_sink(survey(seed=400 + s, pose_sigma=5e-3, yaw_sigma=math.radians(1.5), n_poses=4)[0],
                   model="wall", wall=FLOOR, options=NO_GRID).mahalanobis(OUTLET) ** 2 for s in range(10)]
    assert np.mean(np.asarray(d2) <= stats.chi2.ppf(0.95, 2)) >= 0.8
    assert 0.7 < np.mean(d2) < 4.0


def test_built_in_solver_reaches_scipy_least_squares_minimum():
    data, _ = survey(seed=13, pose_sigma=5e-3, n_poses=3)
    for loss in ("soft_l1", "huber"):
        a = fit_sink(data, model="wall", wall=FLOOR, options=FitOptions(loss=loss, n_grid=0))
        b = fit_sink(data, model="wall", wall=FLOOR, options=FitOptions(loss=loss, n_grid=0, solver="scipy"))
        assert a.success and b.success
        assert a.outlet == pytest.approx(b.outlet, abs=1e-5)
        assert a.q == pytest.approx(b.q, rel=1e-3)
        assert a.chi2 == pytest.approx(b.chi2, rel=1e-4)
        assert a.outlet_cov == pytest.approx(b.outlet_cov, rel=1e-2)


def test_independent_gate_position_errors_are_folded_in():
    data, _ = survey(seed=5, gate_sigma=5e-3, sigma=0.1e-3)
    fit = fit_sink(data, model="wall", wall=FLOOR)
    assert fit.detected and fit.mahalanobis(OUTLET) <= 3.0
    assert np.linalg.norm(fit.outlet - OUTLET) < 0.010


def test_zero_flow_rate_reports_no_outlet():
    false_alarms = 0
    for s in range(20):
        data, _ = survey(q=0.0, seed=200 + s, n_poses=4)
        fit = fit_sink(data, model="wall", wall=FLOOR, level=0.01)
        false_alarms += fit.detected
        if not fit.detected:
            assert fit.p_wald >= 0.01 or fit.p_lr >= 0.01
    assert false_alarms <= 2                                     # expected 0.2 at level 0.01
    # a weak but real sink at the same noise is still found
    data, _ = survey(q=Q14 / 10, seed=7)
    fit = fit_sink(data, model="wall", wall=FLOOR)
    assert fit.detected and fit.z_q > 5


def test_one_beam_does_not_localise_an_outlet():
    r = np.arange(0.03, 0.15, 0.005)
    b = np.array([-0.6, 0.0, -0.8])
    p = np.array([0.1, 0.0, 0.1]) + r[:, None] * b            # one beam pointing at the outlet
    v = sink_velocity(p, OUTLET, Q14, model="wall") @ b + 1e-4 * np.random.default_rng(0).standard_normal(r.size)
    for wall in (None, FLOOR):
        fit = fit_sink(leak_data(p, np.tile(b, (r.size, 1)), v, 1e-8), model="wall", wall=wall)
        assert fit.z_q > 10                                     # a strong sink...
        assert fit.axes[0] > 1.0                                # ...that one bearing cannot place
        assert not fit.detected


def test_outlet_outside_the_search_box_is_flagged():
    data, _ = survey(seed=14)
    fit = fit_sink(data, model="wall", wall=FLOOR, search=([0.05, 0.05, -0.01], [0.2, 0.2, 0.01]))
    assert fit.at_bound
    assert fit.outlet[0] == pytest.approx(0.05, abs=1e-5) or fit.outlet[1] == pytest.approx(0.05, abs=1e-5)


def test_outliers_do_not_move_the_outlet():
    data, _ = survey(seed=8)
    v = data.values.copy()
    rng = np.random.default_rng(9)
    bad = rng.choice(v.size, v.size // 20, replace=False)      # 5 % aliased gates
    v[bad] = -v[bad] - 0.05
    fit = fit_sink(data._replace(values=v), model="wall", wall=FLOOR)
    assert fit.detected and np.linalg.norm(fit.outlet - OUTLET) < 0.010
    assert fit.n_outliers >= bad.size // 2
    lin = fit_sink(data._replace(values=v), model="wall", wall=FLOOR, options=FitOptions(loss="linear"))
    assert np.linalg.norm(lin.outlet - OUTLET) > np.linalg.norm(fit.outlet - OUTLET)


def test_grid_mean_field_against_a_known_field():
    u = np.array([3e-3, -2e-3, 1e-3])
    data, _ = survey(q=0.0, background=u, sigma=0.3e-3, seed=10)
    g = grid_flow(data, 0.02)
    assert g.counts.sum() == data.n
    full = g.rank == 3
    assert full.sum() > 20
    # each voxel's mean vector is the uniform current within its stated covariance (chi2, 3 dof)
    d = g.velocity[full] - u
    m2 = np.einsum("ni,nij,nj->n", d, np.linalg.inv(g.covariance[full]), d)
    assert np.mean(m2) == pytest.approx(3.0, rel=0.35)
    assert np.mean(m2 > stats.chi2.ppf(0.999, 3)) < 0.02
    # voxels seen along fewer directions solve only those; the rest stay 0 with rank < 3
    part = (g.rank > 0) & (g.rank < 3)
    if part.any():
        assert np.all(np.isfinite(g.velocity[part]))
    # the top view: one z layer spanning the box, every component counted once
    top = grid_flow(data, (0.03, 0.03, 0.02), top_view=True)
    assert top.shape[2] == 1 and top.counts.sum() == data.n
    ok = top.rank[..., 0] == 3
    assert np.allclose(top.velocity[..., 0, :][ok], u, atol=5 * np.sqrt(np.max(top.covariance[..., 0, :, :][ok])))
    with pytest.raises(ParameterError, match="voxels"):
        grid_flow(data, 1e-4)


def test_bad_input_is_refused():
    p = np.zeros((3, 3))
    e = np.tile([1.0, 0, 0], (3, 1))
    with pytest.raises(ShapeError, match=r"\(3,\)"):
        leak_data(p, e, np.zeros(2), 1.0)
    with pytest.raises(DataError, match="variance"):
        leak_data(p, e, np.zeros(3), 0.0)
    with pytest.raises(DataError, match="NaN"):
        leak_data(p, e, [0.0, np.nan, 0.0], 1.0)
    with pytest.raises(GeometryError, match="zero-length"):
        leak_data(p, np.zeros((3, 3)), np.zeros(3), 1.0)
    with pytest.raises(ShapeError, match=r"\(3, 3, 3\)"):
        leak_data(p, e, np.zeros(3), 1.0, position_cov=np.zeros((2, 3, 3)))
    with pytest.raises(DataError, match="covariance"):
        leak_data(p, e, np.zeros(3), 1.0, position_cov=-np.eye(3))
    d = leak_data(p, e, np.zeros(3), 1.0)
    with pytest.raises(ShapeError, match="cannot determine"):
        fit_sink(d)
    data, _ = survey(seed=11, n_poses=2)
    with pytest.raises(ParameterError, match="model"):
        fit_sink(data, model="line")
    with pytest.raises(ParameterError, match="level"):
        fit_sink(data, level=0.7)
    with pytest.raises(ParameterError, match="loss"):
        FitOptions(loss="l2")


def test_products(tmp_path):
    data, _ = survey(seed=12)
    fit = fit_sink(data, model="wall", wall=FLOOR)
    g = grid_flow(data, 0.02, top_view=True)
    png = save_leak_png(tmp_path / "leak.png", g, data, fit, truth=OUTLET)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    import pyvista
    v = write_gates_vtp(tmp_path / "gates.vtp", data)
    m = pyvista.read(v)
    assert m.n_points == data.n
    assert np.allclose(m.point_data["component_vector"], data.values[:, None] * data.directions)
    gv = pyvista.read(write_grid_vtp(tmp_path / "grid.vtp", g))
    assert gv.n_points == int((g.counts > 0).sum()) and gv.active_vectors_name == "velocity"
    h5 = write_leak_hdf5(tmp_path / "leak.h5", data, g, fit, truth=OUTLET)
    with h5py.File(h5, "r") as f:
        o = f["leak_map/outlet"]
        assert bool(o.attrs["detected"]) and o["position"].attrs["units"] == "m"
        assert np.allclose(o["position"][()], fit.outlet)
        assert f["leak_map/grid/velocity"].attrs["units"] == "m/s"
        assert f["leak_map/components/values"].shape == (data.n,)
    assert sorted(x.name for x in tmp_path.iterdir()) == ["gates.vtp", "grid.vtp", "leak.h5", "leak.png"]


# ------------------------------------------------------------------- end to end through the UVP chain
def _aim(t, target):
    """World-from-sensor rotation: sensor x along the beam toward target, z horizontal."""
    b = target - t
    b = b / np.linalg.norm(b)
    z = np.cross(b, UP)
    z /= np.linalg.norm(z)
    return np.stack([b, np.cross(z, b), z], axis=1)


@pytest.fixture(scope="module")
def uvp_survey():
    """WallSink (14 L/min, outlet on the floor) ensembles through process_line from four poses."""
    from ultrasound.array import LinearArray
    from ultrasound.simulate import PulseTrain, ReceiveWindow, Seeding, WallSink, ensemble
    from ultrasound.uvp import MeasurementLine, UVPSettings, process_line

    c, fs, prf = 1480.0, 16e6, 1e3
    probe = LinearArray(1, 1e-3, 4e6, element_width=5e-3, name="uvp-5mm")   # narrow-beam UVP transducer
    shots = [((0.12, 0.0, 0.10), (0.0, 0.0, 0.01)), ((-0.05, 0.12, 0.12), (0.02, -0.02, 0.0)),
             ((-0.08, -0.10, 0.08), (-0.02, 0.03, 0.0)), ((0.02, -0.13, 0.14), (0.03, 0.0, 0.0))]
    parts, results = [], []
    for i, (t, aim) in enumerate(shots):
        t = np.asarray(t)
        R = _aim(t, np.asarray(aim))
        dist = float(np.linalg.norm(OUTLET - t))
        sink = WallSink(Q14, outlet=tuple(R.T @ (OUTLET - t)), wall_normal=tuple(R.T @ UP))
        line = MeasurementLine(probe, first_gate=0.04, gate_spacing=5e-3, gate_length=1.5e-3,
                               n_gates=int((dist - 0.05) / 5e-3))
        n_samples = int(2 * (line.ranges[-1] + 0.01) / c * fs) + 200
        ens = ensemble(probe, sink, window=ReceiveWindow(c, fs, n_samples), pulses=PulseTrain(256, prf=prf),
                       seeding=Seeding(([0.02, -0.025, -0.001], [dist + 0.01, 0.025, 0.001]), density=5e8),
                       rng=10 + i, snr_db=20)
        res = process_line(ens.rf, line, UVPSettings(prf=prf, c=c, fs=fs, cutoff=1.8))
        results.append((res, R, t))
        parts.append(from_line_result(res, R, t, group=i))
    return concat(parts), results


def test_end_to_end_wall_sink_through_the_uvp_chain(uvp_survey, tmp_path):
    data, results = uvp_survey
    res, R, t = results[0]
    # world placement: gate positions and directions are the sensor-frame ones rotated and shifted
    first = from_line_result(res, R, t)
    assert np.allclose(first.positions, res.centroids[res.valid] @ R.T + t)
    assert np.allclose(first.directions @ R, res.direction)
    princ = from_line_result(res, R, t, component="principal")
    assert np.allclose(princ.directions, res.principal_direction[res.valid] @ R.T)
    vec = from_line_result(res, R, t, use_vectors=True)       # one receiver: a rank-1 vector per gate
    assert vec.from_vector.all() and vec.n == int(res.valid.sum())
    assert np.allclose(np.abs(np.einsum("ij,ij->i", vec.directions, first.directions)), 1.0, atol=1e-6)
    with pytest.raises(ParameterError, match="component"):
        from_line_result(res, R, t, component="lateral")
    with pytest.raises(GeometryError, match="rotation"):
        from_line_result(res, 2 * R, t)
    fit = fit_sink(data, model="wall", wall=FLOOR)
    assert fit.detected
    assert np.linalg.norm(fit.outlet - OUTLET) < 0.010
    assert fit.q == pytest.approx(Q14, rel=0.10)
    free = fit_sink(data, model="wall")
    assert free.detected and np.linalg.norm(free.outlet - OUTLET) < 0.010
    save_leak_png(tmp_path / "uvp_leak.png", grid_flow(data, 0.02, top_view=True), data, fit, truth=OUTLET)



def test_unseen_background_component_stays_at_zero_with_its_prior_uncertainty():
    """Beams that all lie in planes containing the y axis see no y current: U_y must stay 0
    with the prior's standard deviation, not run off, and the outlet is unaffected."""
    data, _ = survey(n_poses=4, background=(1e-3, 0.0, 0.0))
    e = data.directions.copy()
    e[:, 1] = 0.0
    e /= np.linalg.norm(e, axis=1, keepdims=True)
    p = data.positions
    v = np.einsum("ij,ij->i", sink_velocity(p, OUTLET, Q14, (1e-3, 0.0, 0.0), model="wall"), e)
    flat = leak_data(p, e, v + 0.3e-3 * np.random.default_rng(3).standard_normal(v.shape), data.variances)
    fit = fit_sink(flat, model="wall", wall=FLOOR, background_sigma=0.1)
    assert abs(fit.background[1]) < 1e-9
    assert math.sqrt(fit.background_cov[1, 1]) == pytest.approx(0.1, rel=0.05)
    assert abs(fit.background[0] - 1e-3) < 2e-4
    assert np.linalg.norm(fit.outlet - OUTLET) < 0.01
    with pytest.raises(ParameterError, match="background_sigma"):
        fit_sink(flat, model="wall", wall=FLOOR, background_sigma=-1.0)


# ------------------------------------------------------------------- errors shared by several poses
def station_survey(seed, *, n_stations=2, pose_sigma=4e-3, yaw_sigma=math.radians(0.5), noise=0.3e-3):
    """The ring survey of :func:`survey` (8 poses), its poses at ``n_stations`` stops of a robot:
    every pose of a stop shares the stop's base error, a horizontal shift (``pose_sigma``
    per axis) and a heading error (``yaw_sigma``) about the stop's centre, as the full demo's
    16 acquisitions per station share one VO / odometry pose. Returns the LeakData (group =
    pose, position_cov = the base error's), the rows' stop and their loadings on the stop's
    three standard-normal error sources (x, y, heading)."""
    data, p = survey(seed=seed, n_poses=8, pose_sigma=1e-9, sigma=noise)
    rng = np.random.default_rng(10_000 + seed)
    stop = data.group * n_stations // 8
    load = np.zeros((data.n, 3, 3))
    for s in range(n_stations):
        i = stop == s
        arm = p[i] - p[i].mean(axis=0)                     # lever arm of the heading error
        load[i, 0, 0] = load[i, 1, 1] = pose_sigma
        load[i, :, 2] = yaw_sigma * np.cross(UP, arm)
    cols = (3 * stop[:, None] + np.arange(3)).astype(np.int64)
    z = rng.standard_normal(3 * n_stations)
    shift = np.einsum("nik,nk->ni", load, z[cols])
    cov = np.einsum("nik,njk->nij", load, load)
    return data._replace(positions=p + shift, position_cov=cov), cols, load


def test_shared_loadings_reproduce_the_pose_groups():
    # the groups' shared translation written as loadings gives the same fit (same parameters, same numbers)
    from fusion.leak import shared_errors
    data, _ = survey(seed=13, pose_sigma=5e-3, yaw_sigma=math.radians(1.0), n_poses=3)
    groups = np.unique(data.group)
    cols = np.zeros((data.n, 3), np.int64)
    load = np.zeros((data.n, 3, 3))
    for j, g in enumerate(groups):
        i = data.group == g
        lam, u = np.linalg.eigh(data.position_cov[i].mean(axis=0))
        cols[i] = 3 * j + np.arange(3)
        load[i] = u * np.sqrt(np.maximum(lam, 0.0))
    a = fit_sink(data, model="wall", wall=FLOOR, options=NO_GRID)
    b = fit_sink(data, model="wall", wall=FLOOR, options=NO_GRID, shared=shared_errors(cols, load))
    assert b.outlet == pytest.approx(a.outlet, abs=1e-9)
    assert b.chi2 == pytest.approx(a.chi2, rel=1e-9)
    assert b.outlet_cov == pytest.approx(a.outlet_cov, rel=1e-6)
    with pytest.raises(ShapeError, match="loadings"):
        shared_errors(cols, load[:, :, :2])
    with pytest.raises(ParameterError, match="twice"):
        shared_errors(np.zeros((data.n, 2), np.int64), np.zeros((data.n, 3, 2)))
    with pytest.raises(ShapeError, match="rows"):
        fit_sink(data, model="wall", shared=shared_errors(cols[:-1], load[:-1]))


def test_errors_shared_by_the_poses_of_a_stop_keep_the_ellipse_calibrated():
    """One base error per stop of the robot, shared by its 4 poses: modelled as one
    independent translation per pose (the leak map's pose groups) the ellipse is
    overconfident; as loadings on the stop's sources (fit_sink(shared=...)) it is calibrated."""
    from fusion.leak import shared_errors
    d2_pose, d2_stop = [], []
    for s in range(16):
        data, cols, load = station_survey(300 + s)
        fit = fit_sink(data, model="wall", wall=FLOOR, options=NO_GRID, shared=shared_errors(cols, load))
        d2_stop.append(fit.mahalanobis(OUTLET) ** 2)
        if s < 8:                       # the per-pose fit is the slow one (effective variance, 8 groups)
            d2_pose.append(fit_sink(data, model="wall", wall=FLOOR, options=NO_GRID).mahalanobis(OUTLET) ** 2)
    d2_pose, d2_stop = np.asarray(d2_pose), np.asarray(d2_stop)
    assert np.mean(d2_stop <= stats.chi2.ppf(0.95, 2)) >= 0.8           # nominal 95 %; measured 100 %
    assert 0.8 < np.mean(d2_stop) < 3.5                                 # nominal 2; measured 1.53
    # per-pose groups: overconfident (measured mean d^2 5.7 over 16 seeds, 56 % inside 95 %)
    assert np.mean(d2_pose) > 2.0 * np.mean(d2_stop[:8])


def test_pipeline_shares_the_base_error_of_a_stop_and_correlates_stops_along_the_drive():
    """fusion.pipeline._shared_pose_errors: the loadings reproduce each gate's frame-chain
    covariance; acquisitions at one stop share one base error (their gates' cross-covariance
    is the full J S J^T), and two stops are correlated as a random walk: Cov(e_a, e_b) = S_a F^T."""
    from fusion.frames import load_frame_chain
    from fusion.pipeline import DEFAULT_FRAMES, _shared_pose_errors
    from fusion.timebase import RigState
    chain = load_frame_chain(DEFAULT_FRAMES)
    s1 = np.diag([2.3e-3, 0.3e-3, 2.0e-3]) ** 2
    s2 = np.diag([2.9e-3, 0.5e-3, 2.3e-3]) ** 2
    stops = [((0.25, 0.0, 0.01), s1), ((0.34, 0.002, 0.012), s2)]
    sens = np.array([[0.04, 0.0, 0.0], [0.08, 0.01, 0.0], [0.12, -0.01, 0.002]])    # sensor-frame gates
    lines, jac = [], []
    for k, (angle, depth) in enumerate([(0.0, 0.50), (1.6, 0.50), (0.0, 0.46), (3.1, 0.46)] * 2):
        pose, cov = stops[k // 4]
        ps = RigState(t_ns=1000 * k, pose=np.array(pose), pose_cov=cov, depth=depth, depth_var=0.25e-6, angle=angle,
                      angle_var=1e-6)
        w, wc = chain.to_world_cov(sens, pose, depth, angle, pose_cov=cov, depth_var=0.25e-6, angle_var=1e-6)
        lines.append((leak_data(w, np.tile(UP, (3, 1)), np.zeros(3), 1e-8, position_cov=wc), ps, 1000 * k))
        jac.append(chain.jacobian(sens, pose, depth, angle))
    se = _shared_pose_errors(chain, lines)
    n = se.columns.shape[0]
    assert n == 24
    Lf = np.zeros((n, 3, se.n_sources))                     # dense loadings
    for i in range(n):
        Lf[i][:, se.columns[i]] = se.loadings[i]
    full = np.einsum("aik,bjk->aibj", Lf, Lf)               # cross-covariance of all gate positions
    cov_rows = np.concatenate([d.position_cov for d, _, _ in lines])
    assert np.einsum("aiaj->aij", full) == pytest.approx(cov_rows, abs=1e-12)
    J = np.concatenate(jac)[:, :, :3]                       # d world / d base pose per gate
    dz = np.diag([0.0, 0.0, 0.25e-6])                      # the depth error (shared at one depth of a stop)
    # gate 0 of acquisition 0 and gate 2 of acquisition 1: same stop and depth, other yaw -> the
    # whole base term and the depth term
    assert full[0, :, 5, :] == pytest.approx(J[0] @ s1 @ J[5].T + dz, abs=1e-12)
    # acquisition 2 (same stop, the other depth): the base term only
    assert full[0, :, 7, :] == pytest.approx(J[0] @ s1 @ J[7].T, abs=1e-12)
    # across the stops: Cov(e_1, e_2) = S_1 F^T with F the transport over the drive
    dx, dy = 0.34 - 0.25, 0.002
    F = np.array([[1.0, 0.0, -dy], [0.0, 1.0, dx], [0.0, 0.0, 1.0]])
    assert full[1, :, 13, :] == pytest.approx(J[1] @ s1 @ F.T @ J[13].T, abs=1e-12)
    # a per-acquisition grouping would make all of these 0: the fit would average 8 independent errors
