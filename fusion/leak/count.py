"""How many outlets the flow supports: forward selection over :func:`fusion.leak.fit_sink` models.

:func:`count_outlets` (the rule in its docstring and ``docs/leak_map.md``), its result
:class:`OutletCount` and one :class:`CountStep` per model tried.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from scipy import stats

from ultrasound.errors import GeometryError, ShapeError
from ultrasound.validate import positive

from .fit import MAX_OUTLETS, SinkFit, _cost, _cost_with, _count, _fits, _result, _setup
from .model import LeakData

__all__ = ["CountStep", "OutletCount", "count_outlets", "LOOK_ELSEWHERE"]


class CountStep(NamedTuple):
    """One step of :func:`count_outlets`: the model with ``n_outlets`` against one outlet fewer.

    n_outlets : the larger model's count; deviance : 2 (cost_small - cost_large) / s**2 of the
    larger model (both with its whitening); df : the new outlet's parameters (position 3, or 2
    in a wall, + 1 for Q); p_lr : chi2 p-value of the deviance; p_wald : (n_outlets,) each
    outlet's one-sided Wald p-value; major_axis : (n_outlets,) each outlet's 1-sigma major
    semi-axis, m; at_bound : (n_outlets,) bool; min_distance : the smallest distance between two
    of its outlets, m (inf with one); accepted : bool; reason : why (a short sentence).
    """

    n_outlets: int
    deviance: float
    df: int
    p_lr: float
    p_wald: tuple
    major_axis: tuple
    at_bound: tuple
    min_distance: float
    accepted: bool
    reason: str


class OutletCount(NamedTuple):
    """Result of :func:`count_outlets`.

    n_outlets : the number of outlets the data support (0 .. max_outlets);
    fit : the :class:`SinkFit` with that many (``fit.outlets`` the outlets, q descending);
    fits : every model tried, with 0, 1, .. outlets (``fits[n_outlets] is fit``);
    steps : one :class:`CountStep` per model with one more outlet that was tested;
    reason : why the count stopped there; level, min_separation (m): the rule's settings.
    """

    n_outlets: int
    fit: SinkFit
    fits: tuple
    steps: tuple
    reason: str
    level: float
    min_separation: float


#: Test-level divisor for every outlet after the first in :func:`count_outlets`.
LOOK_ELSEWHERE = 10.0


def count_outlets(data: LeakData, *, max_outlets=3, level=0.01, min_separation=0.05, model="point", wall=None,
                  background=True, background_sigma=0.1, r_core=2e-3, search=None, shared=None,
                  options=None) -> OutletCount:
    """How many outlets the flow supports (0 .. ``max_outlets``), and the fit with that many.

    The rule (forward selection, stop at the first rejection). Start with the background-only
    model (0 outlets). Fit ``k + 1`` outlets (:func:`fit_sink`, started from the ``k``-outlet
    fit) and accept it over ``k`` only if

    (a) the likelihood-ratio test passes: the deviance
        ``D = 2 (cost_k - cost_k+1) / s**2`` (robust costs, the ``k``-outlet model refitted with
        the ``k + 1`` model's effective-variance whitening; ``s**2 = max(1, chi2 / dof)`` of the
        larger model) has ``chi2.sf(D, df) < level`` with ``df`` the new outlet's parameters
        (3 free or 2 in a wall, + 1 for Q);
    (b) every outlet of the ``k + 1`` fit is significant by itself (one-sided Wald test,
        ``p_wald < level``) and localised (1-sigma major semi-axis shorter than the search box's
        largest side, and not on the search box's boundary). A single outlet (``k + 1 = 1``)
        whose Wald test fails is still significant when (a) passes at ``level /
        LOOK_ELSEWHERE``: the Wald test is the quadratic approximation of (a)'s null (no
        outlet), and it fails where Q and the distance to the gates trade off (a grid survey
        whose nearest station is 100 mm from the outlet: Q 14 +- 7.6 L/min, Wald p = 0.03
        beside a deviance of 179 on 4 degrees of freedom);
    (c) no two of its outlets are closer than ``min_separation``.

    Otherwise ``k + 1`` is rejected. When (a) passes but (b) fails (the flow is significantly
    better explained, but some outlet is not yet significant or localised by itself: one outlet
    fitted between two real ones, its uncertainty inflated by the misfit), ``k + 2`` is tried
    against ``k`` (``df`` twice the new outlet's parameters); the count stops at the first model
    that fails (a) or (c). Every outlet after the first is tested at ``level /
    LOOK_ELSEWHERE`` (:data:`LOOK_ELSEWHERE` = 10) in (a) and (b): its position is searched over
    the whole box while the others already explain the strong flow, and what is left is where a
    model error shows (on the simulated survey's UVP, gates seen across a strong horizontal flow
    read up to 1.2-1.6 times the sink's component: a second "outlet" of 0.7 L/min at Wald
    p = 0.005 beside a 14 L/min one). The LR statistic is not exactly chi2 here (the new outlet's
    position is not identified when its Q is 0, and Q >= 0 is a boundary), so the false-detection
    rate is measured, not assumed: with no outlet in the data, ``level = 0.01`` gives "no
    outlet" in 199 of 200 seeded synthetic tank surveys (``tests/fusion/test_leak_multi.py``,
    ``docs/leak_map.md``), two outlets 200 mm apart are both counted in 100 of 100.

    Parameters
    ----------
    data : LeakData
        World-frame components.
    max_outlets : int
        The most outlets to consider, 0 .. 3.
    level : float
        Test level of (a) and (b) (0 < level < 0.5).
    min_separation : float
        Smallest distance between two outlets, m (> 0): closer, they are one outlet fitted twice.
    model, wall, background, background_sigma, r_core, search, shared, options
        As for :func:`fit_sink`.

    Returns
    -------
    OutletCount

    Raises
    ------
    ParameterError
        ``max_outlets`` outside 0..3, ``min_separation`` not > 0, and as :func:`fit_sink`.
    ShapeError
        Too few components for the background-only model.

    Examples
    --------
    Two 14 L/min wall sinks 220 mm apart, 600 random components with 0.3 mm/s noise:

    >>> import numpy as np
    >>> from fusion.leak import leak_data, sink_velocity, count_outlets
    >>> rng = np.random.default_rng(1)
    >>> p = rng.uniform([-0.3, -0.2, 0.01], [0.3, 0.2, 0.1], (600, 3))
    >>> e = rng.normal(size=(600, 3)); e /= np.linalg.norm(e, axis=1, keepdims=True)
    >>> v = sum(sink_velocity(p, x, 14e-3 / 60, model="wall") for x in ([-0.1, 0, 0], [0.1, 0.05, 0]))
    >>> v = np.einsum("ij,ij->i", v, e) + 3e-4 * rng.standard_normal(600)
    >>> c = count_outlets(leak_data(p, e, v, 9e-8), model="wall", wall=([0, 0, 0], [0, 0, 1]))
    >>> c.n_outlets, [(np.round(o.position[:2], 3) + 0.0).tolist() for o in c.fit.outlets]
    (2, [[0.1, 0.05], [-0.1, 0.0]])
    >>> c.reason[:22]
    '3 outlets rejected: li'
    """
    max_outlets = _count("max_outlets", max_outlets, 0, MAX_OUTLETS)
    min_separation = positive("min_separation", min_separation, "m")
    s = _setup(data, model, wall, background, background_sigma, level, r_core, search, shared, options)
    box = float(np.max(s.hi - s.lo))
    fits, steps = [], []
    gen = _fits(s, max_outlets, zero=True)
    prev_raw = next(gen)
    fits.append(_result(s, prev_raw))
    chosen, reason = 0, "max_outlets = 0"
    for k1 in range(1, max_outlets + 1):
        try:
            raw = next(gen)
        except (ShapeError, GeometryError, np.linalg.LinAlgError) as exc:
            reason = f"{k1} outlets not fitted: {exc}"
            break
        fit = _result(s, raw)
        fits.append(fit)
        df = (k1 - chosen) * (s.prob.n_pos + 1)
        cost_small = _cost_with(s, prev_raw, raw.prob.w)
        cost_large = _cost(raw.prob.resid(raw.th), s.opt.loss, s.opt.f_scale)
        dev = max(2.0 * (cost_small - cost_large) / fit.scale**2, 0.0)
        p_lr = float(stats.chi2.sf(dev, df=df))
        pos = np.array([o.position for o in fit.outlets])
        dmin = min((float(np.linalg.norm(pos[i] - pos[j])) for i in range(k1) for j in range(i)), default=math.inf)
        p_w = tuple(o.p_wald for o in fit.outlets)
        ax = tuple(float(o.axes[0]) for o in fit.outlets)
        atb = tuple(bool(o.at_bound) for o in fit.outlets)
        ok = False
        lv = level if k1 == 1 else level / LOOK_ELSEWHERE
        if not p_lr < lv:
            why = f"{k1} outlets rejected: likelihood ratio p = {p_lr:.3g} >= level {lv:g} (D = {dev:.3g}, df {df})"
        elif not max(p_w) < lv and not (k1 == 1 and p_lr < level / LOOK_ELSEWHERE):
            j = int(np.argmax(p_w))
            why = f"{k1} outlets rejected: outlet {j + 1} not significant (Wald p = {p_w[j]:.3g} >= {lv:g})"
        elif not max(ax) < box:
            j = int(np.argmax(ax))
            why = f"{k1} outlets rejected: outlet {j + 1} not localised (1-sigma axis {ax[j]:.3g} m >= box {box:.3g} m)"
        elif any(atb):
            why = f"{k1} outlets rejected: outlet {atb.index(True) + 1} on the search-box boundary"
        elif not dmin >= min_separation:
            why = f"{k1} outlets rejected: two outlets {dmin:.3g} m apart < min_separation {min_separation:g} m"
        else:
            ok, why = True, f"{k1} outlet{'s' if k1 > 1 else ''} accepted (likelihood ratio p = {p_lr:.3g})"
        steps.append(CountStep(k1, float(dev), int(df), p_lr, p_w, ax, atb, float(dmin), ok, why))
        if not ok:
            reason = why
            if not p_lr < lv or not dmin >= min_separation:
                break                 # no better fit with more outlets, or one outlet fitted twice
            continue                  # significant but not yet resolved: k + 2 may resolve it
        chosen, prev_raw = k1, raw
        reason = why if k1 < max_outlets else f"{why}; max_outlets = {max_outlets} reached"
    return OutletCount(chosen, fits[chosen], tuple(fits), tuple(steps), reason, s.level, min_separation)
