"""Several outlets in one sink fit, and how many the flow supports (fusion.leak.count_outlets).

Synthetic tank survey (:func:`tank_survey`): the demo tank's floor (1160 mm x 720 mm, z = 0),
a 4 x 3 grid of stations over it (x = -420..420 mm, y = -240..240 mm) with the sensor 100 mm
above the floor looking down, five beams per station (straight down and steered 0.2 rad toward
+x, +y, -x, -y), gates every 4 mm from 30 to 94 mm; along-beam values from the exact wall-sink
model (14 L/min per outlet) plus a uniform background, with Gaussian noise of 0.3 mm/s; no
gate closer than 20 mm to an outlet (UVP aliases there). About 1020 components. The search box
is the tank. The truth is only used to generate the data and to score the fits.
"""

import dataclasses
import math

import numpy as np
import pytest
from scipy import stats

from fusion.leak import (CountStep, FitOptions, Outlet, OutletCount, count_outlets, fit_sink, leak_data,
                         shared_errors, sink_velocity)
from ultrasound import ParameterError, ShapeError

from .test_leak import FLOOR, NO_GRID, station_survey, survey

Q14 = 14e-3 / 60.0                                  # 14 L/min in m**3/s
TANK = np.array([[-0.58, -0.36, -0.01], [0.58, 0.36, 0.01]])
STATIONS = np.array([[x, y] for x in np.linspace(-0.42, 0.42, 4) for y in np.linspace(-0.24, 0.24, 3)])
GATES = np.arange(0.03, 0.0951, 0.004)


def tank_survey(outlets=(), *, background=(0.0, 0.0, 0.0), sigma=0.3e-3, seed=0, azimuths=(0.0, 0.5, 1.0, 1.5),
                pose_sigma=0.0):
    """Along-beam data of the tank survey (module docstring) for ``outlets`` [(xy (2,) m, q m**3/s)].

    ``azimuths``: steering directions of the tilted beams, in units of pi rad; ``pose_sigma``: a
    horizontal position error per station (m per axis), shared by its gates (``group`` = station).
    """
    rng = np.random.default_rng(seed)
    beams = [(0.0, 0.0)] + [(0.2, a * math.pi) for a in azimuths]
    pos, dirs, grp = [], [], []
    for k, (x, y) in enumerate(STATIONS):
        for tilt, az in beams:
            b = np.array([math.sin(tilt) * math.cos(az), math.sin(tilt) * math.sin(az), -math.cos(tilt)])
            pos.append(np.array([x, y, 0.1]) + GATES[:, None] * b)
            dirs.append(np.broadcast_to(b, (GATES.size, 3)))
            grp.append(np.full(GATES.size, k))
    p, e, g = np.concatenate(pos), np.concatenate(dirs), np.concatenate(grp)
    v = e @ np.asarray(background, dtype=np.float64)
    keep = np.ones(len(p), bool)
    for xy, q in outlets:
        x0 = np.array([xy[0], xy[1], 0.0])
        v = v + np.einsum("ij,ij->i", sink_velocity(p, x0, q, model="wall"), e)
        keep &= np.linalg.norm(p - x0, axis=1) > 0.02
    p, e, g, v = p[keep], e[keep], g[keep], v[keep] + sigma * rng.standard_normal(int(keep.sum()))
    if not pose_sigma:
        return leak_data(p, e, v, np.full(v.shape, sigma**2))
    shift = np.zeros((len(STATIONS), 3))
    shift[:, :2] = pose_sigma * rng.standard_normal((len(STATIONS), 2))
    cov = np.diag([pose_sigma**2, pose_sigma**2, 1e-12])
    return leak_data(p + shift[g], e, v, np.full(v.shape, sigma**2), position_cov=cov, group=g)


def random_background(rng):
    """0-5 mm/s in a random horizontal direction, m/s."""
    a = rng.uniform(0.0, 2.0 * math.pi)
    return rng.uniform(0.0, 5e-3) * np.array([math.cos(a), math.sin(a), 0.0])


def count(data, **kw):
    return count_outlets(data, model="wall", wall=FLOOR, search=TANK, **kw)


# ------------------------------------------------------------------- n_outlets = 1 is the old fit
# Recorded from fit_sink at eeb21b0 (before several outlets): outlet (m), q (m**3/s), diag of
# outlet_cov (m**2), chi2. The fit of that time reproduced them exactly; since the start grid is
# finer (FitOptions.n_grid, 29 mm over the tank instead of 7 points per axis) the one start is
# another point of the same basin, and the solver stops within its convergence tolerance of the
# same minimum (measured: 2e-10 m, 3e-6 of the position's sigma): compared in sigma units.
OLD = {
    "wall_floor": ([-9.234912658499951e-05, -4.6331612008330876e-05, 0.0], 0.00023380974402242773,
                   [2.1341783977776296e-09, 6.635125160251406e-09, 0.0], 1154.659592588468),
    "point_free": ([0.030083873379574407, -0.020008883582001535, 0.059933635360551185], 0.0002334160710299698,
                   [6.95368175166113e-09, 4.293470924208206e-09, 3.759617311774903e-09], 1176.236843564054),
    "shared": ([-0.0004451953566025924, 0.0006137861720144144, 0.0], 0.00023375632025710198,
               [8.145287312773156e-06, 8.101300550082054e-06, 0.0], 1494.8578249787192),
    "gate": ([0.0005271371666348024, 0.00023339478149769094, 0.0], 0.00023334707585734497,
             [1.377791150993018e-07, 1.7543593953121745e-07, 0.0], 1190.4240991964427),
    "scipy": ([0.005065256306035931, 0.00031558081331722714, 0.0], 0.00023508338004584538,
              [1.1932528309722635e-05, 9.294185896314045e-06, 0.0], 567.2641112864499),
}


def _old_case(name):
    if name == "wall_floor":
        return survey(seed=1)[0], dict(model="wall", wall=FLOOR)
    if name == "point_free":
        return survey(model="point", outlet=np.array([0.03, -0.02, 0.06]), seed=2)[0], dict(model="point")
    if name == "shared":
        d, cols, load = station_survey(300)
        return d, dict(model="wall", wall=FLOOR, options=NO_GRID, shared=shared_errors(cols, load))
    if name == "gate":
        d = survey(seed=5, gate_sigma=5e-3, sigma=0.1e-3)[0]
        return d, dict(model="wall", wall=FLOOR, init=[0.01, 0.0, 0.0])
    d = survey(seed=13, pose_sigma=5e-3, n_poses=3)[0]
    return d, dict(model="wall", wall=FLOOR, options=FitOptions(n_grid=0, solver="scipy"))


@pytest.mark.parametrize("name", sorted(OLD))
def test_one_outlet_fit_is_the_previous_fit(name):
    """With one start (the old code's) the fit is the old one to 1e-9; with the default starts
    it reaches the same minimum, within 1e-4 of its own sigma."""
    data, kw = _old_case(name)
    opt = kw.pop("options", FitOptions())
    fit = fit_sink(data, options=dataclasses.replace(opt, n_starts=1), **kw)
    multi = fit_sink(data, options=opt, **kw)
    sig = np.sqrt(np.maximum(np.diag(fit.outlet_cov), 1e-30))
    assert np.all(np.abs(multi.outlet - fit.outlet) <= 1e-4 * sig + 1e-12)
    assert abs(multi.q - fit.q) <= 1e-4 * fit.q_std
    x0, q, var, chi2 = OLD[name]
    assert np.all(np.abs(fit.outlet - x0) <= 1e-4 * sig + 1e-12)
    assert abs(fit.q - q) <= 1e-4 * fit.q_std
    assert np.diag(fit.outlet_cov) == pytest.approx(var, rel=1e-5, abs=1e-24)
    assert fit.chi2 == pytest.approx(chi2, rel=1e-7)
    # the single-outlet fields are outlets[0]
    assert fit.n_outlets == 1 and len(fit.outlets) == 1 and isinstance(fit.outlets[0], Outlet)
    o = fit.outlets[0]
    assert np.array_equal(o.position, fit.outlet) and np.array_equal(o.cov, fit.outlet_cov)
    assert (o.q, o.q_std, o.z_q, o.p_wald, o.at_bound) == (fit.q, fit.q_std, fit.z_q, fit.p_wald, fit.at_bound)


# ------------------------------------------------------------------- one outlet anywhere on the floor
def test_off_centre_outlet_found_within_its_stated_sigma():
    d2, zq = [], []
    for s in range(20):
        rng = np.random.default_rng(2000 + s)
        x0 = np.array([rng.uniform(-0.52, 0.52), rng.uniform(-0.30, 0.30), 0.0])   # >= 60 mm from the walls
        c = count(tank_survey(((x0[:2], Q14),), background=random_background(rng), seed=2000 + s))
        assert c.n_outlets == 1, c.reason
        o = c.fit.outlets[0]
        assert c.fit.detected and not o.at_bound
        assert np.linalg.norm(o.position - x0) < 0.03
        d2.append(o.mahalanobis(x0) ** 2)
        zq.append((o.q - Q14) / o.q_std)
    d2 = np.asarray(d2)
    # in the floor plane d**2 follows chi2(2): mean 2, 86.5 % inside 2 sigma (measured over 100 draws:
    # mean 2.00, 88 %, largest d 3.4; error median 3.6 mm, 95th percentile 14 mm; Q: z mean 0.06, sd 1.01)
    assert 1.0 < np.mean(d2) < 3.5
    assert np.mean(d2 <= 4.0) >= 0.75
    assert np.all(d2 <= stats.chi2.ppf(0.9999, 2))
    assert abs(np.mean(zq)) < 1.0 and 0.4 < np.std(zq) < 2.0          # Q unbiased within its sigma


def test_off_centre_outlet_with_shared_station_errors():
    x0 = np.array([0.23, -0.17, 0.0])                 # between stations
    c = count(tank_survey(((x0[:2], Q14),), background=(2e-3, -1e-3, 0.0), seed=5, pose_sigma=3e-3))
    assert c.n_outlets == 1
    o = c.fit.outlets[0]
    assert o.mahalanobis(x0) < 3.0
    assert 2e-3 < o.axes[0] < 15e-3                   # the 3 mm station errors widen the ellipse
    assert o.q == pytest.approx(Q14, abs=3 * o.q_std)


# ------------------------------------------------------------------- no outlet: no false detection
@pytest.mark.parametrize("chunk", range(4))
def test_no_outlet_is_reported_as_no_outlet(chunk):
    """200 noise-only surveys (4 x 50) with a 0-5 mm/s background: "no outlet" in >= 95 %
    (measured: 199 of 200 at level 0.01; the 0 -> 1 deviance averages 4.96 against the nominal 3
    of chi2(3), 99th percentile 12.7 against 11.3: the look-elsewhere effect of an outlet position
    that is not identified at Q = 0; the Wald test and the localisation keep the rate down)."""
    false = 0
    for s in range(50 * chunk, 50 * chunk + 50):
        rng = np.random.default_rng(1000 + s)
        c = count(tank_survey((), background=random_background(rng), seed=1000 + s))
        false += c.n_outlets > 0
        if c.n_outlets == 0:
            assert not c.fit.detected and c.fit.q == 0.0 and c.fit.outlets == ()
            assert c.fit is c.fits[0] and not any(st.accepted for st in c.steps)
            assert "1 outlets rejected" in c.steps[0].reason
    assert false <= 2                                # 96 % per chunk, so >= 95 % over the 200


# ------------------------------------------------------------------- two outlets 200 mm apart
def test_two_outlets_200_mm_apart_are_both_found():
    """Found: two outlets counted, each truth inside 3 sigma of its own fitted outlet (measured over
    100 draws: 100 counted two; both inside 3 sigma in 97; 85 % of the truths inside 2 sigma
    (nominal 86.5 %) but mean d**2 5.9 (nominal 2): a tail of a few outlets seen by few gates;
    both errors below 10 mm in 69)."""
    found, d2 = 0, []
    for s in range(30):
        rng = np.random.default_rng(3000 + s)
        mid = np.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.15, 0.15)])
        a = rng.uniform(0.0, math.pi)
        half = 0.1 * np.array([math.cos(a), math.sin(a)])
        truth = [np.append(mid + half, 0.0), np.append(mid - half, 0.0)]
        c = count(tank_survey(((truth[0][:2], Q14), (truth[1][:2], Q14)), background=random_background(rng),
                              seed=3000 + s))
        if c.n_outlets != 2:
            continue
        o = c.fit.outlets
        assert o[0].q >= o[1].q                                        # ordered by q
        pairs = min([(o[0], truth[0]), (o[1], truth[1])], [(o[0], truth[1]), (o[1], truth[0])],
                    key=lambda pr: sum(np.linalg.norm(x.position - t) for x, t in pr))
        m = [x.mahalanobis(t) for x, t in pairs]
        d2 += [v**2 for v in m]
        found += max(m) <= 3.0
    assert found >= 27                                                 # >= 90 %
    assert 1.0 < np.mean(d2) < 4.0                                     # nominal 2


def test_two_outlet_fit_orders_by_q_and_keeps_its_covariance_blocks():
    xa, xb = np.array([-0.12, 0.05, 0.0]), np.array([0.1, -0.03, 0.0])
    data = tank_survey(((xb[:2], Q14 / 2), (xa[:2], Q14)), background=(1e-3, 2e-3, 0.0), seed=9)
    fit = fit_sink(data, n_outlets=2, model="wall", wall=FLOOR, search=TANK)
    assert fit.n_outlets == 2 and fit.detected
    big, small = fit.outlets
    assert big.q > small.q
    assert np.linalg.norm(big.position - xa) < 0.01 and np.linalg.norm(small.position - xb) < 0.01
    assert big.q == pytest.approx(Q14, abs=3 * big.q_std) and small.q == pytest.approx(Q14 / 2, abs=3 * small.q_std)
    # the single-outlet fields are the strongest outlet; covariance: (pos 2, q) per outlet, then U
    assert np.array_equal(fit.outlet, big.position) and fit.q == big.q
    assert fit.covariance.shape == (9, 9)
    assert math.sqrt(fit.covariance[2, 2]) == pytest.approx(big.q_std, rel=1e-12)
    assert math.sqrt(fit.covariance[5, 5]) == pytest.approx(small.q_std, rel=1e-12)
    assert fit.background_cov == pytest.approx(fit.covariance[6:, 6:], rel=1e-12)
    assert fit.init.shape == (2, 3) and fit.init_method.endswith("grid")
    # given starts, and the scipy solver: the same minimum
    g = fit_sink(data, n_outlets=2, model="wall", wall=FLOOR, search=TANK, init=[xb, xa])
    sp = fit_sink(data, n_outlets=2, model="wall", wall=FLOOR, search=TANK, init=[xb, xa],
                  options=FitOptions(solver="scipy"))
    for other in (g, sp):
        assert np.array([o.position for o in other.outlets]) == pytest.approx(np.array([big.position, small.position]),
                                                                        abs=1e-5)
        assert other.chi2 == pytest.approx(fit.chi2, rel=1e-4)
    assert g.init_method == "given+given"
    # three outlets on two-outlet data: the third is not significant
    three = fit_sink(data, n_outlets=3, model="wall", wall=FLOOR, search=TANK)
    assert len(three.outlets) == 3 and three.outlets[2].p_wald > 0.01


def test_outlets_closer_than_min_separation_are_one():
    x = [(np.array([-0.1, 0.0]), Q14), (np.array([0.1, 0.0]), Q14)]
    data = tank_survey(x, seed=4)
    assert count(data).n_outlets == 2
    c = count(data, min_separation=0.25)
    assert c.n_outlets == 1 and "min_separation" in c.reason
    assert len(c.fits) == 3 and c.steps[1].min_distance == pytest.approx(0.2, abs=0.01)
    c = count(data, max_outlets=1)
    assert c.n_outlets == 1 and "max_outlets = 1 reached" in c.reason and len(c.fits) == 2


def test_count_steps_and_the_background_only_model():
    data = tank_survey(((np.array([0.3, 0.1]), Q14),), background=(2e-3, 0.0, 0.0), seed=3)
    c = count(data)
    assert isinstance(c, OutletCount) and all(isinstance(s, CountStep) for s in c.steps)
    assert c.n_outlets == 1 and c.fit is c.fits[1]
    first, second = c.steps
    assert first.accepted and first.df == 3 and first.p_lr < 1e-10 and first.min_distance == math.inf
    assert not second.accepted and second.n_outlets == 2 and len(second.p_wald) == 2
    # the 0 -> 1 step is the one-outlet fit's own likelihood-ratio test (same whitening)
    assert first.deviance == pytest.approx(c.fits[1].deviance, rel=1e-6)
    # n_outlets = 0: the background-only model, no outlet described
    zero = fit_sink(data, n_outlets=0, model="wall", wall=FLOOR, search=TANK)
    assert not zero.detected and zero.q == 0.0 and zero.outlets == () and zero.p_wald == 1.0
    assert np.all(np.isnan(zero.outlet)) and math.isnan(zero.mahalanobis([0.0, 0.0, 0.0]))
    assert zero.background == pytest.approx(c.fits[0].background, rel=1e-9)
    assert zero.covariance.shape == (3, 3) and zero.dof == data.n - 3


# ------------------------------------------------------------------- background current
def test_background_across_the_tank_is_recovered_within_its_sigma():
    u = np.array([4e-3, -3e-3, 0.0])                   # across the tank, 5 mm/s
    z = []
    for s in range(8):
        c = count(tank_survey(((np.array([0.2, -0.1]), Q14),), background=u, seed=40 + s))
        f = c.fit
        assert f.background_constrained.all()
        z.append((f.background - u) / f.background_std)
    z = np.asarray(z)
    assert np.all(np.abs(z) < 3.0)
    assert np.mean(z**2) < 3.0                       # nominal 1


def test_background_along_no_beam_is_flagged_unconstrained():
    """Beams steered only in the x-z plane see no y current: U_y is reported with the prior's
    sigma (0.1 m/s) and background_constrained False, never as a confident value."""
    u = np.array([2e-3, 4e-3, 0.0])
    data = tank_survey(((np.array([0.2, -0.1]), Q14),), background=u, seed=7, azimuths=(0.0, 1.0))
    fit = count(data).fit
    assert fit.background_constrained.tolist() == [True, False, True]
    assert fit.background_std[1] == pytest.approx(0.1, rel=0.05)
    assert abs(fit.background[0] - u[0]) < 3 * fit.background_std[0]
    assert abs(fit.background[1] - u[1]) < fit.background_std[1]
    # without a prior the unseen component's sigma is huge, and still flagged
    free = fit_sink(data, model="wall", wall=FLOOR, search=TANK, background_sigma=None)
    assert free.background_std[1] > 1.0 and not free.background_constrained[1]
    # no background fitted: nothing claimed
    nobg = fit_sink(data, model="wall", wall=FLOOR, search=TANK, background=False)
    assert not nobg.background_constrained.any() and np.all(nobg.background_std == 0.0)


# ------------------------------------------------------------------- bad input
def test_bad_counts_and_options_are_refused():
    data = tank_survey(seed=1)
    for bad in (4, -1, 1.5, True):
        with pytest.raises(ParameterError, match=r"n_outlets = .* \[0, 3\]"):
            fit_sink(data, n_outlets=bad)
    with pytest.raises(ParameterError, match=r"max_outlets = 5 .*\[0, 3\]"):
        count_outlets(data, max_outlets=5)
    for bad in (0.0, -0.1, math.nan):
        with pytest.raises(ParameterError, match="min_separation"):
            count_outlets(data, min_separation=bad)
    with pytest.raises(ParameterError, match=r"n_grid = -1 .*\[0, 200\]"):
        FitOptions(n_grid=-1)
    with pytest.raises(ParameterError, match="solver"):
        FitOptions(solver="newton")
    with pytest.raises(ParameterError, match="f_scale"):
        FitOptions(f_scale=0.0)
    with pytest.raises(ParameterError, match="options"):
        fit_sink(data, options={"loss": "huber"})
    with pytest.raises(ShapeError, match="init"):
        fit_sink(data, n_outlets=2, init=[0.0, 0.0, 0.0])
    with pytest.raises(ShapeError, match="cannot determine"):
        fit_sink(data._replace(**{f: getattr(data, f)[:6] for f in data._fields}), n_outlets=2, model="wall")
