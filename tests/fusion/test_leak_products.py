"""Leak-map products with 0-3 outlets (fusion.products.leak): the top view, the 3-D view, the
outlets' .vtp and the /leak_map HDF5 group.

Data: the synthetic tank survey of ``test_leak_multi`` (12 stations over the demo tank's floor,
five beams each, 0.3 mm/s noise, 3 mm shared station errors) over two wall sinks (14 and
8.4 L/min at (100, -50) and (-120, 100) mm) in a background of (2, 1, 0) mm/s; the fits have
0, 1 and 2 outlets on the floor. The truth only generates the data and is drawn.
"""

import math

import h5py
import numpy as np
import pytest

from fusion.leak import fit_sink, grid_flow
from fusion.products import leak as P
from ultrasound import DataError, ParameterError, ShapeError

from .test_leak_multi import FLOOR, STATIONS, TANK, tank_survey

Q14 = 14e-3 / 60.0
TRUTH = {"outlets": np.array([[0.10, -0.05, 0.0], [-0.12, 0.10, 0.0]]), "q": np.array([Q14, 0.6 * Q14]),
         "background": np.array([2e-3, 1e-3, 0.0])}
TANK_XY = [[-0.58, -0.36], [0.58, 0.36]]
LATTICE = dict(pitch=(0.105, 0.035), origin=(0.0, 0.0), opening=(0.100, 0.030))
ORDER = [0, 1, 2, 5, 4, 3, 6, 7, 8, 11, 10, 9]                       # a boustrophedon over the 4 x 3 grid


@pytest.fixture(scope="module")
def survey():
    data = tank_survey([(TRUTH["outlets"][k, :2], TRUTH["q"][k]) for k in range(2)], background=TRUTH["background"],
                       seed=3, pose_sigma=0.003)
    fits = {n: fit_sink(data, n_outlets=n, model="wall", wall=FLOOR, search=TANK) for n in (0, 1, 2)}
    st = STATIONS[ORDER]
    track = np.concatenate([np.linspace(st[i], st[i + 1], 5) for i in range(len(st) - 1)])
    return data, fits, st, track


def _figure(survey, n, **kw):
    data, fits, st, track = survey
    args = dict(truth=TRUTH, tank=TANK_XY, lattice=LATTICE, path_xy=track, stations=st)
    args.update(kw)
    return P.leak_figure(None, data, fits[n], **args)


def _labels(fig):
    return [t.get_text() for t in fig.legends[0].get_texts()]


def _not_blank(png):
    from matplotlib.image import imread
    img = imread(png)
    return png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and float(img[..., :3].std()) > 0.05


@pytest.mark.parametrize("n", [0, 1, 2])
def test_top_view_shows_every_layer_and_each_outlet(survey, n, tmp_path):
    data, fits, st, _ = survey
    fig = _figure(survey, n)
    try:
        labels = _labels(fig)
        for what in ("tank wall", "grating openings (100 x 30 mm)", "robot track (estimated)",
                     "stations 1-12 (order visited)", f"measured components ({data.n})",
                     "true outlets: 14.00, 8.40 L/min"):
            assert what in labels, (what, labels)
        assert any(s.startswith("fitted field, streamlines at z = ") for s in labels)
        outlets = [s for s in labels if s.startswith("outlet ")]
        assert len(outlets) == n
        title = fig._suptitle.get_text()
        if n == 0:
            assert "no outlet found" in labels and "no outlet found" in title
        else:
            assert f"{n} outlet" in title and "no outlet found" not in labels
            for k, o in enumerate(fits[n].outlets):
                assert f"Q = {o.q * 6e4:.2f} \u00b1 {o.q_std * 6e4:.2f} L/min" in outlets[k]
        assert "x +2." in title and "truth x +2.00, y +1.00" in title          # the background and its truth
        ax = fig.axes[0]
        assert ax.get_xlabel() == "x (mm, forward)" and ax.get_ylabel() == "y (mm, left)"
        assert ax.get_aspect() == 1.0
        assert sorted(int(t.get_text()) for t in ax.texts if t.get_text().isdigit() and len(t.get_text()) <= 2
                      and t.get_fontsize() == 6) == list(range(1, 13))
        zooms = [a for a in fig.axes if a.get_title().startswith("close-up of outlet")]
        assert len(zooms) == n
        # each close-up's dashed ellipse is the outlet's 2-sigma x-y ellipse (Mahalanobis 2 on it)
        for k, (z, o) in enumerate(zip(zooms, fits[n].outlets)):
            dashed = [ln for ln in z.get_lines()
                      if ln.get_linestyle() == "--" and ln.get_color() == P.OUTLET_COLOURS[k]]
            assert len(dashed) == 1
            d = dashed[0].get_xydata() / 1e3 - o.position[:2]
            m = np.sqrt(np.einsum("ij,jk,ik->i", d, np.linalg.inv(o.cov[:2, :2]), d))
            np.testing.assert_allclose(m, 2.0, rtol=1e-9)
            x0, x1 = z.get_xlim()
            assert x0 < o.position[0] * 1e3 < x1
    finally:
        P.pyplot().close(fig)
    png = P.save_leak_png(tmp_path / f"leak{n}.png", None, *survey[:1], fits[n], truth=TRUTH, tank=TANK_XY,
                          lattice=LATTICE, path_xy=survey[3], stations=st)
    assert _not_blank(png) and png.stat().st_size > 30_000
    assert sorted(p.name for p in tmp_path.iterdir()) == [f"leak{n}.png"]          # no temporary file left


def test_two_outlet_fit_finds_both_and_the_figure_reports_their_distance_to_the_truth(survey):
    """The 2-outlet fit behind the figures is sound: both outlets within 3 sigma (x-y) of the truth,
    and the close-up's text gives that distance."""
    _, fits, _, _ = survey
    fig = _figure(survey, 2)
    try:
        zooms = [a for a in fig.axes if a.get_title().startswith("close-up of outlet")]
        for z, o in zip(zooms, fits[2].outlets):
            j = int(np.argmin(np.linalg.norm(TRUTH["outlets"][:, :2] - o.position[:2], axis=1)))
            d = TRUTH["outlets"][j, :2] - o.position[:2]
            md = math.sqrt(d @ np.linalg.inv(o.cov[:2, :2]) @ d)
            assert md < 3.0
            text = "\n".join(t.get_text() for t in z.texts)
            assert f"truth {j + 1}: {np.linalg.norm(d) * 1e3:.1f} mm away, {md:.1f}\u03c3 (x-y)" in text
    finally:
        P.pyplot().close(fig)


def test_fitted_velocity_is_the_fitted_model_at_the_gates(survey):
    """The streamlines' field reproduces the measured components to the noise (0.3 mm/s)."""
    data, fits, _, _ = survey
    v = P.fitted_velocity(fits[2], data.positions)
    r = (np.einsum("ij,ij->i", v, data.directions) - data.values) / np.sqrt(data.variances)
    assert np.mean(r**2) < 1.5
    r0 = (np.einsum("ij,ij->i", P.fitted_velocity(fits[0], data.positions), data.directions) - data.values)
    assert np.mean(r0**2 / data.variances) > 10.0                     # the background alone does not


def test_top_view_without_inputs_or_with_the_grid_only(survey, tmp_path):
    data, fits, st, _ = survey
    assert _not_blank(P.save_leak_png(tmp_path / "empty.png"))
    g = grid_flow(data, 0.02, top_view=True)
    fig = P.leak_figure(g, None, fits[1], truth=TRUTH["outlets"][0], lattice=LATTICE, stations=st)
    try:
        labels = _labels(fig)
        assert any(s.startswith("gridded mean field (") for s in labels) and "true outlet" in labels
        assert any(s.startswith("grating openings") for s in labels) and "tank wall" not in labels
    finally:
        P.pyplot().close(fig)
    fig = P.leak_figure(None, data, None, truth={"outlets": np.zeros((0, 3))})
    try:
        assert "truth: no outlet" in _labels(fig)
    finally:
        P.pyplot().close(fig)


def test_bad_figure_inputs_are_refused(survey):
    data, fits, st, _ = survey
    for kw, err, match in (({"truth": {"outlets": TRUTH["outlets"], "q": [1e-4]}}, ShapeError, "one flow rate"),
                           ({"truth": {"outlet": TRUTH["outlets"]}}, ParameterError, "unknown key"),
                           ({"tank": [[0.5, 0.3], [-0.5, -0.3]]}, ShapeError, "max > min"),
                           ({"lattice": dict(pitch=(0.1, 0.03))}, ParameterError, "lattice must be"),
                           ({"lattice": dict(pitch=(1e-4, 1e-4), origin=(0, 0), opening=(5e-5, 5e-5))},
                            ParameterError, "check its units"),
                           ({"stations": st[:, :1]}, ShapeError, "stations"),
                           ({"path_xy": st[:1]}, ShapeError, "path_xy")):
        with pytest.raises(err, match=match):
            _figure(survey, 1, **kw)


def test_hdf5_holds_every_outlet_and_the_truth_with_units(survey, tmp_path):
    data, fits, _, _ = survey
    fit = fits[2]
    h5 = P.write_leak_hdf5(tmp_path / "leak.h5", data, None, fit, truth=TRUTH)
    with h5py.File(h5, "r") as f:
        g = f["leak_map"]
        a = g["outlets"]
        assert a.attrs["n_outlets"] == 2
        np.testing.assert_array_equal(a["positions"][()], [o.position for o in fit.outlets])
        np.testing.assert_array_equal(a["cov"][()], [o.cov for o in fit.outlets])
        np.testing.assert_array_equal(a["q"][()], [o.q for o in fit.outlets])
        np.testing.assert_array_equal(a["q_std"][()], [o.q_std for o in fit.outlets])
        units = {k: a[k].attrs["units"] for k in ("positions", "cov", "q", "q_std", "axes")}
        assert units == {"positions": "m", "cov": "m^2", "q": "m^3/s", "q_std": "m^3/s", "axes": "m"}
        np.testing.assert_array_equal(g["truth/outlets"][()], TRUTH["outlets"])
        np.testing.assert_array_equal(g["truth/q"][()], TRUTH["q"])
        np.testing.assert_array_equal(g["truth/background"][()], TRUTH["background"])
        assert (g["truth/outlets"].attrs["units"], g["truth/q"].attrs["units"],
                g["truth/background"].attrs["units"]) == ("m", "m^3/s", "m/s")
        assert "truth" not in g["outlet"]                        # (3,) only for exactly one true outlet
        np.testing.assert_array_equal(g["outlet/position"][()], fit.outlet)
        np.testing.assert_array_equal(g["outlet/background_std"][()], fit.background_std)
        assert g["outlet"].attrs["n_outlets"] == 2 and g["components/values"].shape == (data.n,)

        def no_units(name, obj):
            if isinstance(obj, h5py.Dataset):
                assert "units" in obj.attrs, name
        g.visititems(no_units)
    with h5py.File(tmp_path / "zero.h5", "w") as f:
        P.write_leak_hdf5(f, fit=fits[0], truth={"outlets": np.zeros((0, 3))}, group="lm")
    with h5py.File(tmp_path / "zero.h5", "r") as f:
        assert f["lm/outlets/positions"].shape == (0, 3) and f["lm/outlets/cov"].shape == (0, 3, 3)
        assert f["lm/truth/outlets"].shape == (0, 3) and np.isnan(f["lm/outlet/position"][()]).all()


def test_outlets_vtp_points_ellipsoids_and_truth(survey, tmp_path):
    import pyvista as pv

    _, fits, _, _ = survey
    fit = fits[2]
    m = pv.read(P.write_outlets_vtp(tmp_path / "outlets.vtp", fit, truth=TRUTH))
    kind, idx = m.point_data["kind"], m.point_data["outlet"]
    pts = np.asarray(m.points)
    assert (kind == P.KIND_OUTLET).sum() == 2 and (kind == P.KIND_TRUTH).sum() == 2
    np.testing.assert_allclose(pts[kind == P.KIND_OUTLET], [o.position for o in fit.outlets])
    np.testing.assert_allclose(pts[kind == P.KIND_TRUTH], TRUTH["outlets"])
    np.testing.assert_allclose(m.point_data["q"][kind == P.KIND_TRUTH], TRUTH["q"])
    for k, o in enumerate(fit.outlets):
        sel = (kind == P.KIND_ELLIPSOID) & (idx == k)
        assert sel.sum() > 100
        assert np.all(m.point_data["q"][sel] == o.q) and np.all(m.point_data["q_std"][sel] == o.q_std)
        d = pts[sel, :2] - o.position[:2]
        md = np.sqrt(np.einsum("ij,jk,ik->i", d, np.linalg.inv(o.cov[:2, :2]), d))
        assert 1.95 < md.max() <= 2.0 + 1e-9                        # the 2-sigma surface (x-y section)
    assert int(m.field_data["n_outlets"][0]) == 2
    np.testing.assert_allclose(m.field_data["background"], fit.background)
    empty = pv.read(P.write_outlets_vtp(tmp_path / "none.vtp", fits[0]))
    assert empty.n_points == 0 and int(empty.field_data["n_outlets"][0]) == 0
    with pytest.raises(ParameterError, match=".vtp"):
        P.write_outlets_vtp(tmp_path / "x.vtk", fit)


@pytest.mark.parametrize("n", [0, 2])
def test_3d_view_is_written(survey, n, tmp_path):
    data, fits, st, track = survey
    png = tmp_path / f"leak3d{n}.png"
    renderer = P.save_leak_3d_png(png, data, fits[n], truth=TRUTH, tank=TANK_XY, path_xy=track, stations=st)
    assert renderer in ("pyvista", "matplotlib")
    assert _not_blank(png) and png.stat().st_size > 20_000
    assert sorted(p.name for p in tmp_path.iterdir()) == [png.name]
    with pytest.raises(DataError, match="no components"):
        P.save_leak_3d_png(png, None, fits[n])
    with pytest.raises(ParameterError, match="floor_z"):
        P.save_leak_3d_png(png, data, fits[n], floor_z=0.5)


def test_3d_view_falls_back_to_matplotlib_and_says_so(survey, tmp_path, monkeypatch):
    import matplotlib.axes
    import pyvista as pv

    data, fits, _, _ = survey

    def broken(*args, **kwargs):
        raise RuntimeError("no OpenGL context")

    monkeypatch.setattr(pv, "Plotter", broken)
    titles = []
    orig = matplotlib.axes.Axes.set_title
    monkeypatch.setattr(matplotlib.axes.Axes, "set_title",
                        lambda self, label, *a, **k: (titles.append(label), orig(self, label, *a, **k))[1])
    png = tmp_path / "fallback.png"
    assert P.save_leak_3d_png(png, data, fits[1], truth=TRUTH) == "matplotlib"
    assert _not_blank(png)
    assert any("matplotlib fallback" in t and "RuntimeError" in t for t in titles)
