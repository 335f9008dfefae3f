"""The debris map (fusion/debris.py): compounding, hole filling, surface, scores, writers.

Truths: brute-force per-voxel loops, analytic fields (linear field for the normalised
convolution, a sphere for the isosurface), and the simulator's mesh for the acceptance test.
"""

import math

import h5py
import numpy as np
import pytest

from fusion import debris as D
from fusion.products import debris as P
from ultrasound.array import load_probe
from ultrasound.errors import DataError, GeometryError, ParameterError, ShapeError
from ultrasound.medium import sound_speed_water
from ultrasound.simulate import debris_slug, plane_mesh

C = sound_speed_water(20.0)


# ---------------------------------------------------------------------------- grid, compounding


def test_grid_index_is_nearest_voxel():
    g = D.VoxelGrid((0.01, -0.02, 0.003), 2e-3, (7, 5, 4))
    rng = np.random.default_rng(1)
    lo, hi = np.array(g.bounds[::2]), np.array(g.bounds[1::2])
    p = rng.uniform(lo - 3e-3, hi + 3e-3, (500, 3))
    idx = g.index(p)
    centres = g.centers().reshape(-1, 3)
    d = np.linalg.norm(p[:, None, :] - centres[None, :, :], axis=-1)
    inside = np.all((p >= lo - 1e-3) & (p < hi + 1e-3), axis=1)
    assert np.array_equal(idx >= 0, inside)
    assert np.array_equal(idx[inside], np.argmin(d[inside], axis=1))


def test_grid_around_holds_points_and_refuses_bad_input():
    p = np.array([[0.0, 0.0, 0.0], [0.0105, -0.02, 0.004]])
    g = D.VoxelGrid.around(p, 1e-3, margin=2e-3)
    assert np.all(g.index(p) >= 0)
    assert g.shape == (15, 25, 9)
    with pytest.raises(ShapeError, match="shape"):
        D.VoxelGrid((0, 0, 0), 1e-3, (3, 3))
    with pytest.raises(ParameterError, match="voxels"):
        D.VoxelGrid((0, 0, 0), 1e-5, (10_000, 10_000, 10))
    with pytest.raises(ParameterError, match="spacing"):
        D.VoxelGrid((0, 0, 0), -1e-3, (3, 3, 3))
    with pytest.raises(DataError):
        D.VoxelGrid.around(np.zeros((0, 3)), 1e-3)


def _random_images(seed=0, n_img=4):
    rng = np.random.default_rng(seed)
    g = D.VoxelGrid((0.0, 0.0, 0.0), 1e-3, (9, 8, 7))
    imgs, pos, w = [], [], []
    for k in range(n_img):
        shape = (13, 11) if k % 2 == 0 else (90,)
        imgs.append(rng.random(shape))
        pos.append(rng.uniform(-1e-3, 9e-3, shape + (3,)))      # some fall outside
        w.append(rng.uniform(0.1, 2.0) if k < 2 else rng.uniform(0.0, 1.0, shape) * (rng.random(shape) > 0.3))
    return g, imgs, pos, w


def _brute(g, imgs, pos, w):
    n = g.size
    sw, swv, mx, cnt = np.zeros(n), np.zeros(n), np.full(n, -np.inf), np.zeros(n, int)
    centres = g.centers().reshape(-1, 3)
    lo, hi = np.array(g.bounds[::2]) - 5e-4, np.array(g.bounds[1::2]) + 5e-4
    for img, p, wk in zip(imgs, pos, w):
        wk = np.broadcast_to(wk, img.shape).ravel()
        for v, q, ww in zip(img.ravel(), p.reshape(-1, 3), wk):
            if np.any(q < lo) or np.any(q >= hi) or ww == 0:
                continue
            i = int(np.argmin(np.linalg.norm(centres - q, axis=1)))
            sw[i] += ww
            swv[i] += ww * v
            mx[i] = max(mx[i], v)
            cnt[i] += 1
    mean = np.where(sw > 0, swv / np.where(sw > 0, sw, 1), 0.0)
    return mean.reshape(g.shape), np.where(cnt > 0, mx, 0).reshape(g.shape), sw.reshape(g.shape), \
        cnt.reshape(g.shape)


@pytest.mark.parametrize("backend", ["numpy", "numba"])
def test_compound_matches_brute_force(backend):
    g, imgs, pos, w = _random_images()
    vol = D.compound(imgs, pos, w, grid=g, backend=backend)
    mean, mx, sw, cnt = _brute(g, imgs, pos, w)
    assert np.array_equal(vol.count, cnt)
    np.testing.assert_allclose(vol.weight, sw, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(vol.mean, mean, rtol=1e-10, atol=1e-12)
    np.testing.assert_array_equal(vol.maximum, mx)
    assert np.array_equal(vol.known, sw > 0)
    assert 0 < vol.known_ratio < 1


def test_merge_equals_one_compounding():
    g, imgs, pos, w = _random_images(seed=5)
    whole = D.compound(imgs, pos, w, grid=g, backend="numpy")
    parts = D.merge([D.compound(imgs[:2], pos[:2], w[:2], grid=g, backend="numpy"),
                     D.compound(imgs[2:], pos[2:], w[2:], grid=g, backend="numpy")])
    np.testing.assert_allclose(parts.mean, whole.mean, rtol=1e-12, atol=1e-14)
    np.testing.assert_array_equal(parts.maximum, whole.maximum)
    np.testing.assert_array_equal(parts.count, whole.count)
    other = D.compound(imgs[:1], pos[:1], grid=D.VoxelGrid((0, 0, 0), 2e-3, (9, 8, 7)), backend="numpy")
    with pytest.raises(GeometryError, match="one grid"):
        D.merge([whole, other])


def test_compound_refuses_bad_input():
    g = D.VoxelGrid((0, 0, 0), 1e-3, (4, 4, 4))
    img = np.ones((3, 2))
    pos = np.zeros((3, 2, 3))
    with pytest.raises(ShapeError, match=r"\(3, 2, 3\)"):
        D.compound([img], [np.zeros((2, 3, 3))], grid=g)
    with pytest.raises(DataError):
        D.compound([np.full((3, 2), np.nan)], [pos], grid=g)
    with pytest.raises(DataError):
        D.compound([img], [np.full((3, 2, 3), np.inf)], grid=g)
    with pytest.raises(ParameterError, match=">= 0"):
        D.compound([img], [pos], [-1.0], grid=g)
    with pytest.raises(ShapeError, match="broadcast"):
        D.compound([img], [pos], [np.ones(5)], grid=g)
    with pytest.raises(ShapeError, match="1 images but 2"):
        D.compound([img], [pos, pos], grid=g)
    with pytest.raises(ParameterError, match="backend"):
        D.compound([img], [pos], grid=g, backend="cuda")
    with pytest.raises(ParameterError, match="VoxelGrid"):
        D.compound([img], [pos], grid=(0, 0, 0))
    with pytest.raises(DataError, match="no images"):
        D.compound([], [], grid=g)


def test_image_weight_formula():
    assert D.image_weight(resolution=1e-3) == 1.0
    assert math.isclose(D.image_weight(0.0, resolution=1e-3), 0.5)
    # sigma = 3 voxels -> 1 / (1 + 9)
    assert math.isclose(D.image_weight(None, np.eye(3) * 9e-6, resolution=1e-3), 0.1)
    assert math.isclose(D.image_weight(10.0, np.diag([1e-6, 2e-6, 3e-6]), resolution=1e-3),
                        (10 / 11) * (1 / (1 + 2)))
    with pytest.raises(ShapeError, match=r"\(3, 3\)"):
        D.image_weight(10.0, np.eye(2), resolution=1e-3)
    with pytest.raises(ParameterError, match="resolution"):
        D.image_weight(10.0, resolution=0.0)


# ---------------------------------------------------------------------------- hole filling


def test_fill_holes_reproduces_a_linear_field_and_respects_the_known_ratio():
    g = D.VoxelGrid((0.0, 0.0, 0.0), 1e-3, (12, 12, 12))
    centres = g.centers()
    field = 2.0 + 30.0 * centres[..., 0] - 50.0 * centres[..., 1] + 80.0 * centres[..., 2]
    known = (np.arange(12) % 2 == 0)[None, None, :] & np.ones((12, 12, 1), bool)  # every other z layer
    vol = D.compound([field[known]], [centres[known]], grid=g, backend="numpy")
    f = D.fill_holes(vol, radius=2, min_known_ratio=0.25)
    inner = np.zeros(g.shape, bool)
    inner[2:-2, 2:-2, 2:-2] = True
    target = inner & ~known
    assert np.all(f.filled[target])
    # symmetric neighbourhood -> a normalised convolution is exact for a linear field
    np.testing.assert_allclose(f.mean[target], field[target], rtol=0, atol=1e-9)
    np.testing.assert_allclose(f.maximum[target], field[target], rtol=0, atol=1e-9)
    np.testing.assert_array_equal(f.mean[known], vol.mean[known])      # measured voxels untouched
    # an isolated known voxel: share 1/125 < 0.25, nothing filled
    lone = D.compound([[1.0]], [[g.centers()[6, 6, 6]]], grid=g, backend="numpy")
    assert not D.fill_holes(lone, radius=2, min_known_ratio=0.25).filled.any()
    assert D.fill_holes(lone, radius=2, min_known_ratio=0.0).filled.sum() == 124
    with pytest.raises(ParameterError, match="radius"):
        D.fill_holes(vol, radius=0)
    with pytest.raises(ParameterError, match="min_known_ratio"):
        D.fill_holes(vol, min_known_ratio=1.5)


# ---------------------------------------------------------------------------- surface


def test_isosurface_of_a_sphere_lies_on_the_sphere():
    g = D.VoxelGrid((0.0, 0.0, 0.0), 1e-3, (31, 31, 31))
    c = g.centers().reshape(-1, 3)
    centre, r0 = np.array([0.015, 0.015, 0.015]), 0.010
    vol = D.compound([r0 - np.linalg.norm(c - centre, axis=1)], [c], grid=g, backend="numpy")
    s = D.isosurface(vol, 0.0, field="mean")
    r = np.linalg.norm(np.asarray(s.points) - centre, axis=1)
    assert s.n_points > 1000
    assert np.max(np.abs(r - r0)) < 0.05e-3
    # surface_level: fraction of the robust maximum of the known voxels
    assert math.isclose(D.surface_level(vol, fraction=0.5, percentile=100.0, field="mean"), 0.5 * r0)
    with pytest.raises(ParameterError, match="field"):
        D.isosurface(vol, 0.0, field="median")


def test_first_echo_points_picks_the_first_echo_peak():
    n_d, n_l = 50, 4
    depth = np.arange(n_d) * 1e-4
    env = np.zeros((n_d, n_l))
    env[10:13, 0] = [0.5, 1.0, 0.4]        # first echo at 11, later stronger echo at 30
    env[29:32, 0] = [1.0, 3.0, 1.0]
    env[20, 1] = 0.05                       # below -20 dB of 3.0
    env[25:27, 2] = [0.4, 0.6]
    pos = np.zeros((n_d, n_l, 3))
    pos[..., 2] = -depth[:, None]
    pos[..., 0] = np.arange(n_l)[None, :] * 1e-3
    pts, vals = D.first_echo_points(env, pos, threshold_db=-20.0)
    np.testing.assert_allclose(pts, [[0.0, 0.0, -11e-4], [2e-3, 0.0, -26e-4]])
    np.testing.assert_allclose(vals, [1.0, 0.6])
    pts_t, _ = D.first_echo_points(env.T, pos.transpose(1, 0, 2), axis=1)
    np.testing.assert_allclose(pts_t, pts)
    with pytest.raises(ShapeError):
        D.first_echo_points(env, pos[:, :2])
    with pytest.raises(ParameterError, match="threshold_db"):
        D.first_echo_points(env, pos, threshold_db=5.0)


def test_grating_ghost_mask_removes_the_predicted_ghost():
    from ultrasound.imaging import tfm
    from ultrasound.simulate import ReceiveWindow, full_matrix

    a = load_probe("rhinous-dual-4mhz").upper
    lam, fs = a.wavelength(C), 40e6
    centre = a.positions.mean(axis=0)
    src = centre + 0.040 * np.asarray(a.normal)
    fmc = full_matrix(a, src[None], window=ReceiveWindow(C, fs, int((2 * 0.05 / C + 4e-6) * fs)), snr_db=40, rng=0)
    grid = a.plane_grid(np.arange(-0.015, 0.015, lam / 2), np.arange(0.030, 0.050, lam / 4))
    env = tfm(fmc, a, grid, c=C, fs=fs, envelope=True)
    db = 20 * np.log10(env / env.max())
    theta_g = math.asin(lam / a.pitch)                       # analytic first grating lobe, 8.5 deg
    ghosts = [centre + 0.040 * (math.cos(theta_g) * np.asarray(a.normal) + sgn * math.sin(theta_g)
                                * np.asarray(a.axis)) for sgn in (1, -1)]
    near_ghost = np.min([np.linalg.norm(grid - g, axis=-1) for g in ghosts], axis=0) < 1.5e-3
    assert db[near_ghost].max() > -16.0                      # the ghost is there before masking
    keep = D.grating_ghost_mask(env, a, grid, c=C)
    assert keep.dtype == bool and keep.shape == env.shape
    assert keep[np.unravel_index(np.argmax(env), env.shape)]  # the true point stays
    assert not np.any(near_ghost & keep & (db > -20.0))     # ... and is gone after it
    with pytest.raises(ShapeError):
        D.grating_ghost_mask(env, a, grid[:, :-1], c=C)
    with pytest.raises(ParameterError, match="ratio"):
        D.grating_ghost_mask(env, a, grid, c=C, ratio=1.5)
    with pytest.raises(ParameterError, match="orders"):
        D.grating_ghost_mask(env, a, grid, c=C, orders=(0,))


def test_insonified_truth_region_facing_directivity_occlusion():
    a = load_probe("rhinous-dual-4mhz").upper
    R, t = D.yaw_pose(0.0, (0.0, 0.0, 0.0))
    px = a.plane_grid(np.linspace(-0.030, 0.030, 121), np.linspace(0.030, 0.060, 61))
    view = D.View(a, R, t, px, 1.5e-3)
    z = 0.0085
    p = np.array([[0.040, 0.0, z],          # in the slice, facing: yes
                  [0.040, 0.0, z + 3e-3],   # out of the elevation slice
                  [0.040, 0.0, z],          # back-facing
                  [0.040, 0.0, z],          # normal 60 deg off the line of sight
                  [0.050, 0.0, z],          # behind the first sample (occluded)
                  [0.031, 0.025, z]])       # 29 deg off the nearest element: outside its -6 dB directivity
    n = np.array([[-1.0, 0, 0], [-1.0, 0, 0], [1.0, 0, 0], [-0.5, math.sqrt(0.75), 0],
                  [-1.0, 0, 0], [-1.0, 0, 0]])
    ins = D.insonified_truth(p, n, [view], c=C)
    assert ins.tolist() == [True, False, False, False, False, False]
    assert D.insonified_truth(p[4:5], n[4:5], [view], c=C).tolist() == [True]   # alone it is seen
    assert D.insonified_truth(p[3:4], n[3:4], [view], c=C, max_incidence=math.radians(61)).tolist() == [True]
    with pytest.raises(GeometryError, match="rotation"):
        D.View(a, np.diag([1.0, 1.0, -1.0]), t, px, 1e-3)
    with pytest.raises(DataError, match="no views"):
        D.insonified_truth(p, n, [], c=C)


def test_score_surface_fails_a_displaced_reconstruction():
    v, f = plane_mesh((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), (0.05, 0.05))
    tp, _ = D.truth_samples(v, f, spacing=1e-3)
    good = D.score_surface(tp + [0, 0, 2e-3], tp)
    assert good["5mm"]["accuracy"] == 1.0 and good["5mm"]["completeness"] == 1.0
    bad = D.score_surface(tp + [0, 0, 10e-3], tp)
    assert bad["5mm"]["accuracy"] == 0.0 and bad["5mm"]["completeness"] == 0.0
    assert bad["20mm"]["accuracy"] == 1.0
    half = tp[:, 0] < 0
    s = D.score_surface(tp[half], tp, half)          # completeness only against the mask
    assert s["5mm"]["completeness"] == 1.0
    with pytest.raises(DataError, match="insonified"):
        D.score_surface(tp, tp, np.zeros(len(tp), bool))



def _box(lo, hi):
    """A closed box mesh (8 vertices, 12 triangles, outward normals): vertex index x + 2 y + 4 z."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    v = np.array([[(hi if i & b else lo)[a] for a, b in enumerate((1, 2, 4))] for i in range(8)])
    f = np.array([[0, 2, 3], [0, 3, 1], [4, 5, 7], [4, 7, 6], [0, 1, 5], [0, 5, 4],
                  [2, 6, 7], [2, 7, 3], [0, 4, 6], [0, 6, 2], [1, 3, 7], [1, 7, 5]])
    return v, f


def _grid_points(x0, x1, y0, y1, z, step=0.5e-3):
    x = np.arange(x0, x1 + step / 2, step)
    y = np.arange(y0, y1 + step / 2, step)
    return np.stack(np.meshgrid(x, y, [z], indexing="ij"), -1).reshape(-1, 3)


def test_area_samples_uniform_by_area_and_facing_up():
    v, f = _box((-0.02, -0.02, -0.01), (0.02, 0.02, 0.0))       # 40 x 40 x 10 mm
    p, n, a = D.area_samples(v, f, density=1e6, min_normal_z=0.3)
    assert a == pytest.approx(0.04 * 0.04) and len(p) == 1600    # the top only: 1 per mm^2
    assert np.all(n[:, 2] == 1.0) and np.allclose(p[:, 2], 0.0)
    # uniform by area: each quadrant of the top holds a quarter (binomial, 4 sigma = 0.05)
    for sx in (-1, 1):
        for sy in (-1, 1):
            assert abs(np.mean((sx * p[:, 0] > 0) & (sy * p[:, 1] > 0)) - 0.25) < 0.05
    pa, na, aa = D.area_samples(v, f, density=1e6)
    assert aa == pytest.approx(2 * 0.04 ** 2 + 4 * 0.04 * 0.01)
    # the side faces get their share of the samples (4 * 400 of 4800 mm^2)
    assert abs(np.mean(np.abs(na[:, 2]) < 0.5) - 1600 / 4800) < 0.03
    np.testing.assert_array_equal(D.area_samples(v, f, seed=4)[0], D.area_samples(v, f, seed=4)[0])
    with pytest.raises(DataError, match="normal z > 0.99"):
        D.area_samples(v[[0, 1, 4]], [[0, 1, 2]], min_normal_z=0.99)      # a vertical triangle
    with pytest.raises(DataError, match="outside 0..7"):
        D.area_samples(v, f + 1)
    with pytest.raises(ParameterError, match="density"):
        D.area_samples(v, f, density=0.0)
    with pytest.raises(ShapeError, match="faces"):
        D.area_samples(v, f[:, :2])


def test_surface_coverage_counts_the_whole_top_not_what_was_seen():
    """Completeness is the covered share of the top (the half of it seen: ~0.5 at 5 mm, not 1.0)."""
    v, f = _box((-0.02, -0.02, -0.01), (0.02, 0.02, 0.0))
    full = D.surface_coverage(_grid_points(-0.02, 0.02, -0.02, 0.02, 0.0), v, f)
    assert all(c == 1.0 for c in full["completeness_mm"].values())
    assert all(a == 1.0 for a in full["accuracy_mm"].values())
    assert full["top_area_m2"] == pytest.approx(1.6e-3) and full["covered_area_m2"] == pytest.approx(1.6e-3)
    # random area samples: a corner sample may have no neighbour within 2 spacings (a fragment)
    assert full["largest_component_share"] == pytest.approx(1.0, abs=0.005) and full["n_components"] <= 3
    # the half x < 0 of the top reconstructed: covered for x < t, (20 + t) / 40 of the top
    half = D.surface_coverage(_grid_points(-0.02, 0.0, -0.02, 0.02, 0.0), v, f)
    sigma = math.sqrt(0.25 / half["n_top_samples"])
    for key, t in (("2", 2.0), ("5", 5.0), ("10", 10.0), ("20", 20.0)):
        assert abs(half["completeness_mm"][key] - (20.0 + t) / 40.0) < 4 * sigma, (key, half)
    assert abs(half["completeness_mm"]["5"] - 0.625) < 4 * sigma
    assert half["covered_area_m2"] == pytest.approx(0.625 * 1.6e-3, abs=4 * sigma * 1.6e-3)
    assert half["largest_component_share"] == pytest.approx(half["completeness_mm"]["5"], abs=0.005)
    # the insonified-only figure of the same half (the samples it saw) would have said 1.0:
    seen = D.area_samples(v, f, min_normal_z=0.3)[0]
    ins = seen[:, 0] < 0.0
    assert D.score_surface(_grid_points(-0.02, 0.0, -0.02, 0.02, 0.0), seen, ins)["5mm"]["completeness"] == 1.0
    # two strips 20 mm apart: two components, the largest holds one strip's (10 + 5) / 40
    two = np.concatenate([_grid_points(-0.02, -0.01, -0.02, 0.02, 0.0), _grid_points(0.01, 0.02, -0.02, 0.02, 0.0)])
    s2 = D.surface_coverage(two, v, f)
    assert 2 <= s2["n_components"] <= 4
    assert abs(s2["completeness_mm"]["5"] - 0.75) < 4 * sigma
    assert abs(s2["largest_component_share"] - 0.375) < 4 * sigma


def test_surface_coverage_accuracy_against_the_whole_surface():
    v, f = _box((-0.02, -0.02, -0.01), (0.02, 0.02, 0.0))
    top = _grid_points(-0.015, 0.015, -0.015, 0.015, 0.0, step=1e-3)
    for d_mm, within in ((1.5, {"2": 1.0, "5": 1.0}), (3.0, {"2": 0.0, "5": 1.0}), (7.0, {"5": 0.0, "10": 1.0})):
        s = D.surface_coverage(top + [0.0, 0.0, d_mm * 1e-3], v, f)           # d mm above the top
        for key, acc in within.items():
            assert s["accuracy_mm"][key] == acc, (d_mm, key, s["accuracy_mm"])
    # 3 mm outside a side wall: accurate (the whole surface counts), though no top is covered at 2 mm
    side = np.column_stack([np.full(50, 0.023), np.linspace(-0.015, 0.015, 50), np.full(50, -0.005)])
    s = D.surface_coverage(side, v, f)
    assert s["accuracy_mm"]["5"] == 1.0 and s["accuracy_mm"]["2"] == 0.0 and s["completeness_mm"]["2"] == 0.0
    with pytest.raises(DataError, match="reconstruction"):
        D.surface_coverage(np.zeros((0, 3)), v, f)
    with pytest.raises(ParameterError, match="threshold"):
        D.surface_coverage(top, v, f, thresholds=(-0.005,))
    with pytest.raises(DataError, match="normal z > 0.3"):
        D.surface_coverage(top, v, f[4:10])                                    # the box without its top

# ---------------------------------------------------------------------------- acceptance


@pytest.fixture(scope="session")
def slug_survey():
    """A rugged slug (100 x 40 x 30 mm) seen from 3 exact poses, both sub-arrays (6 TFM images)."""
    probe = load_probe("rhinous-dual-4mhz")
    centre = np.array([0.0, 0.0, -0.40])
    v, f = debris_slug(size=(0.10, 0.04, 0.03), position=tuple(centre), seed=3)
    lam = probe.upper.wavelength(C)
    lat = np.arange(-12e-3, 12e-3 + 1e-9, lam / 2)
    dep = np.arange(0.030, 0.065, lam / 4)
    imgs, pix, views, poses = [], [], [], []
    for x in (-0.02, 0.0, 0.02):       # from -y, looking +y, nearest surface at ~45 mm
        R, t = D.yaw_pose(math.pi / 2, (x, -0.065, -0.40))
        poses.append((R, t))
        for sub in ("upper", "lower"):
            env, px, view = D.simulate_view(probe.subarray(sub), v, f, R, t, c=C, lateral=lat, depth=dep,
                                            seed=len(imgs), coherence=True)
            imgs.append(env)
            pix.append(px)
            views.append(view)
    tp, tn = D.truth_samples(v, f, spacing=1e-3)
    ins = D.insonified_truth(tp, tn, views, c=C)
    grid = D.VoxelGrid.around(np.concatenate([p.reshape(-1, 3) for p in pix]), 1e-3, margin=2e-3)
    return dict(imgs=imgs, pix=pix, views=views, poses=poses, tp=tp, tn=tn, ins=ins, grid=grid)


def test_acceptance_slug_surface_exact_poses(slug_survey):
    s = slug_survey
    assert s["ins"].sum() > 500          # the insonified strips are not trivially small
    w = [D.image_weight(30.0, np.eye(3) * 1e-8, resolution=1e-3)] * len(s["imgs"])
    vol = D.compound(s["imgs"], s["pix"], w, grid=s["grid"])
    surf = D.isosurface(vol)             # level: 0.1 x the 99.5th percentile of the known maxima
    score = D.score_surface(np.asarray(surf.points), s["tp"], s["ins"])
    assert score["5mm"]["accuracy"] >= 0.90, score
    assert score["5mm"]["completeness"] >= 0.80, score
    assert score["20mm"]["accuracy"] >= score["5mm"]["accuracy"]
    # the per-beam first echoes of the same images (-26 dB of the brightest image) agree
    ref = max(float(e.max()) for e in s["imgs"])
    fe = np.concatenate([D.first_echo_points(e, p, threshold_db=-26.0, reference=ref)[0]
                         for e, p in zip(s["imgs"], s["pix"])])
    sfe = D.score_surface(fe, s["tp"], s["ins"])
    assert sfe["5mm"]["accuracy"] >= 0.90 and sfe["5mm"]["completeness"] >= 0.80, sfe
    # masking grating-lobe ghosts (pixel weight 0) makes the surface more accurate, not less complete
    masks = [D.grating_ghost_mask(e, v.array, v.to_sensor(v.pixels).reshape(e.shape + (3,)), c=C)
             for e, v in zip(s["imgs"], s["views"])]
    vol_g = D.compound(s["imgs"], s["pix"], [wk * mk for wk, mk in zip(w, masks)], grid=s["grid"])
    sg = D.score_surface(np.asarray(D.isosurface(vol_g).points), s["tp"], s["ins"])
    assert sg["5mm"]["accuracy"] > score["5mm"]["accuracy"] and sg["5mm"]["accuracy"] >= 0.97, sg
    assert sg["5mm"]["completeness"] >= 0.95, sg


def test_acceptance_fails_with_misplaced_images(slug_survey):
    """Negative control: the same images placed 12 mm off (into the water) miss the 5 mm bounds."""
    s = slug_survey
    shifted = [p + np.array([0.0, -0.012, 0.0]) for p in s["pix"]]   # toward the sensors
    grid = D.VoxelGrid.around(np.concatenate([p.reshape(-1, 3) for p in shifted]), 1e-3, margin=2e-3)
    surf = D.isosurface(D.compound(s["imgs"], shifted, grid=grid))
    score = D.score_surface(np.asarray(surf.points), s["tp"], s["ins"])
    assert score["5mm"]["accuracy"] < 0.5 and score["5mm"]["completeness"] < 0.5, score
    assert score["20mm"]["accuracy"] > 0.9


def test_debris_map_pipeline_and_products(tmp_path, slug_survey):
    s = slug_survey
    m = D.debris_map(s["imgs"], s["pix"], truth=(s["tp"], s["tn"]), views=s["views"], c=C)
    assert m.volume.filled.any()                 # the crossing slices leave fillable holes
    sc = m.scores["5mm"]
    assert sc["accuracy"] >= 0.90 and sc["completeness_insonified"] >= 0.80, m.scores
    # seen from one side, the map is far from the whole slug: the primary completeness says so
    assert sc["completeness"] < 0.5 * sc["completeness_insonified"], m.scores
    assert set(m.scores) == {"2mm", "5mm", "10mm", "20mm"}
    np.testing.assert_array_equal(m.insonified, s["ins"])
    summ = m.summary()
    assert summ["pixels"] == sum(e.size for e in s["imgs"])       # every pixel is inside the grid
    assert summ["surface_points"] == m.surface.n_points and summ["pixels_per_s"] > 0
    files = P.write_products(tmp_path / "out", m, tank_bounds=(-0.58, 0.58, -0.36, 0.36, -0.6, 0.0),
                             sensors=[t for _, t in s["poses"]])
    for key in ("volume_vti", "hdf5", "surface_vtp", "surface_png"):
        assert (tmp_path / "out" / files[key]).stat().st_size > 0
    with pytest.raises(ParameterError, match="c \\(m/s\\)"):
        D.debris_map(s["imgs"], s["pix"], truth=(s["tp"], s["tn"]), views=s["views"])


# ---------------------------------------------------------------------------- writers


def test_writers_round_trip(tmp_path, slug_survey):
    import pyvista as pv

    s = slug_survey
    vol = D.fill_holes(D.compound(s["imgs"], s["pix"], grid=s["grid"]), radius=1, min_known_ratio=0.3)
    surf = D.isosurface(vol)
    p_vti = P.write_vti(vol, tmp_path / "debris.vti")
    img = pv.read(p_vti)
    assert tuple(img.dimensions) == vol.grid.shape
    np.testing.assert_allclose(np.asarray(img.point_data["maximum"]).reshape(vol.grid.shape, order="F"),
                               vol.maximum)
    np.testing.assert_allclose(img.origin, vol.grid.origin)
    p_vtp = P.write_vtp(surf, tmp_path / "surface.vtp")
    back = pv.read(p_vtp)
    np.testing.assert_allclose(back.points, surf.points)
    P.write_vtp(s["tp"][:100], tmp_path / "truth.vtp")
    score = D.score_surface(np.asarray(surf.points), s["tp"], s["ins"])
    h5 = P.write_hdf5(tmp_path / "products.h5", vol, surf, scores=score, mode="w")
    with h5py.File(h5, "r") as f:
        np.testing.assert_array_equal(f["debris/volume/count"][()], vol.count)
        np.testing.assert_array_equal(f["debris/volume/filled"][()], vol.filled)
        assert f["debris/volume"].attrs["spacing_m"] == vol.grid.spacing
        assert f["debris/surface/vertices"].attrs["units"] == "m"
        assert f["debris/surface/faces"].shape[1] == 3
        assert math.isclose(f["debris/scores/5mm"].attrs["accuracy"], score["5mm"]["accuracy"])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["debris.vti", "products.h5", "surface.vtp",
                                                          "truth.vtp"]      # no temporary files left
    png = tmp_path / "debris.png"
    renderer = P.render_png(png, surf, tank_bounds=(-0.58, 0.58, -0.36, 0.36, -0.6, 0.0),
                            sensors=[t for _, t in s["poses"]])
    assert renderer in ("pyvista", "matplotlib")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    with pytest.raises(ParameterError, match=".vti"):
        P.write_vti(vol, tmp_path / "x.vtk")
    with pytest.raises(DataError, match="empty"):
        P.render_png(png, pv.PolyData())


def test_render_falls_back_to_matplotlib_and_says_so(tmp_path, monkeypatch):
    import pyvista as pv

    g = D.VoxelGrid((0.0, 0.0, 0.0), 1e-3, (9, 9, 9))
    c = g.centers().reshape(-1, 3)
    surf = D.isosurface(D.compound([np.linalg.norm(c - 4e-3, axis=1) < 3e-3], [c], grid=g, backend="numpy"), 0.5)

    def broken(*args, **kwargs):
        raise RuntimeError("no OpenGL context")

    monkeypatch.setattr(pv, "Plotter", broken)
    titles = []
    import matplotlib.axes

    orig = matplotlib.axes.Axes.set_title
    monkeypatch.setattr(matplotlib.axes.Axes, "set_title",
                        lambda self, label, *a, **k: (titles.append(label), orig(self, label, *a, **k))[1])
    png = tmp_path / "fallback.png"
    assert P.render_png(png, surf, sensors=[[0.0, 0.0, 0.01]]) == "matplotlib"
    assert png.read_bytes()[:4] == b"\x89PNG"
    assert any("matplotlib fallback" in t and "RuntimeError" in t for t in titles)


def test_simulate_view_with_nothing_in_view_gives_noise_only(slug_survey):
    probe = load_probe("rhinous-dual-4mhz")
    v, f = debris_slug(size=(0.10, 0.04, 0.03), position=(0.0, 0.0, -0.40), seed=3)
    R, t = D.yaw_pose(0.0, (0.0, 0.5, -0.40))           # looking along +x, the slug 0.5 m to the left
    env, px, view = D.simulate_view(probe.upper, v, f, R, t, c=C, lateral=np.linspace(-0.01, 0.01, 21),
                                    depth=np.linspace(0.03, 0.05, 41))
    assert env.shape == (41, 21) and px.shape == (41, 21, 3)
    np.testing.assert_allclose(px, probe.upper.plane_grid(np.linspace(-0.01, 0.01, 21),
                                                          np.linspace(0.03, 0.05, 41)) + t)
    ref = max(float(e.max()) for e in slug_survey["imgs"])
    assert env.max() < 1e-3 * ref
    assert D.first_echo_points(env, px, threshold_db=-40.0, reference=ref)[0].shape == (0, 3)


def test_headless_render_prints_no_vtk_display_warning(tmp_path):
    """Without a display the PNG is rendered off screen (EGL where VTK finds it, else the
    matplotlib fallback) and VTK's 'bad X server connection' warning never reaches the user."""
    import os
    import subprocess
    import sys
    code = ("import numpy as np\nfrom fusion import debris as D\nfrom fusion.products import debris as P\n"
            "g = D.VoxelGrid((0.0, 0.0, 0.0), 1e-3, (9, 9, 9))\nc = g.centers().reshape(-1, 3)\n"
            "v = D.compound([np.linalg.norm(c - 4e-3, axis=1) < 3e-3], [c], grid=g, backend='numpy')\n"
            "print(P.render_png('x.png', D.isosurface(v, 0.5)))\n")
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY", "VTK_DEFAULT_OPENGL_WINDOW")}
    r = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() in ("pyvista", "matplotlib") and (tmp_path / "x.png").stat().st_size > 1000
    assert "X server" not in r.stderr and "DISPLAY" not in r.stderr, r.stderr


def test_debris_map_scores_against_the_truth_mesh_alone():
    """debris_map(truth_mesh=) scores a slab over half a box's top: about half complete, accurate."""
    v, f = _box((-0.02, -0.02, -0.01), (0.02, 0.02, 0.0))
    g = D.VoxelGrid((-0.025, -0.025, -0.006), 1e-3, (51, 51, 13))
    c = g.centers().reshape(-1, 3)
    img = ((np.abs(c[:, 2]) <= 1.0e-3) & (c[:, 0] < 0.0) & (c[:, 0] >= -0.02) & (np.abs(c[:, 1]) <= 0.02)).astype(float)
    m = D.debris_map([img], [c], grid=g, fill=False, level_fraction=0.5, backend="numpy", truth_mesh=(v, f))
    summ = m.summary()
    assert m.insonified is None and "insonified_truth_samples" not in summ
    assert "completeness_insonified_mm" not in summ and set(summ["completeness_mm"]) == {"2", "5", "10", "20"}
    assert summ["accuracy_mm"]["2"] >= 0.95, summ
    # the isosurface ends at x = -0.5 mm: the top is covered for x < t - 0.5 mm, (19.5 + t) / 40 of it
    for key, t in (("2", 2.0), ("5", 5.0), ("10", 10.0), ("20", 20.0)):
        assert summ["completeness_mm"][key] == pytest.approx((19.5 + t) / 40.0, abs=0.05), (key, summ)
    assert summ["top_area_m2"] == pytest.approx(1.6e-3)
    assert summ["covered_area_m2"] == pytest.approx(summ["completeness_mm"]["5"] * 1.6e-3)
    assert m.scores["5mm"]["completeness"] == summ["completeness_mm"]["5"] and m.scores["5mm"]["n_truth"] == 1600
