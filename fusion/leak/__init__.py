"""The leak map: world-frame flow measurements, a gridded mean flow field, and the outlet.

Input is a set of **components** in the world frame (the grating floor, x forward, y
left, z up), independent of how they were measured: for each gate its position ``p_i``
(m), a unit direction ``e_i`` and the measured velocity component ``v_i = V(p_i) . e_i``
(m/s) with its variance, plus the covariance of ``p_i`` from the frame chain. A UVP
gate's along-beam velocity is one component; a full vector ``V`` with covariance ``C``
(:func:`ultrasound.vector.reconstruct`) is expanded into the components along the
eigenvectors of ``C`` (values ``u_k . V``, variances ``lambda_k``; directions the fit did
not solve, ``lambda_k`` zero to rounding, are dropped), which carries exactly the same
Gaussian information.

Outlet model (:func:`sink_velocity`): a point sink ``Q / (4 pi r**2)`` or a wall
(hemispherical) sink ``Q / (2 pi r**2)`` toward the outlet ``x0``, plus a uniform
background current ``U``::

    V(x) = -k Q (x - x0) / |x - x0|**3 + U,   k = 1 / (4 pi) (point) or 1 / (2 pi) (wall)

:func:`fit_sink` fits ``(x0, Q, U)`` to the components by robust nonlinear least
squares (Levenberg-Marquardt with IRLS weights of a soft-L1 loss on normalised residuals;
the cost is ``scipy.optimize.least_squares``'s).
The position uncertainty of each gate enters its measurement variance through the
model's spatial gradient, ``var_i + g_i^T S_i g_i`` with ``g_i = grad (e_i . V)(p_i)``
(effective-variance weighting, re-evaluated at the current fit); gates that share one
pose (``group``) share one position error, so their errors are correlated and are
whitened together. The fit starts from the weighted least-squares intersection of the
flow lines (:func:`flow_line_intersection`) and, as a guard, from the best point of a
coarse grid on which ``(Q, U)`` are solved linearly. Its covariance is
``s**2 (J^T W J)^-1`` (``W`` the robust weights, ``s**2 = max(1, chi2 / dof)``, so a
misfit widens the ellipse and never narrows it). "No outlet" is reported
(``detected = False``) unless ``Q`` passes both a one-sided Wald test ``Q / sigma_Q >
z(level)`` and a likelihood-ratio (deviance) test against the background-only model
at ``level``.

Several outlets: ``fit_sink(n_outlets=k)`` fits ``V(x) = sum_j -k Q_j (x - x_j) / |x - x_j|**3 + U``
with 0..3 sinks sharing the background and the pose errors (each new one started from the
fit with one fewer); :func:`count_outlets` decides how many the data support (forward
selection: likelihood ratio, Wald test and localisation of every outlet, ``min_separation``;
the rule in its docstring and ``docs/leak_map.md``). ``SinkFit.outlets`` lists them
(:class:`Outlet`, ``q`` descending); ``background_std`` and ``background_constrained`` say
which components of ``U`` the data determine. Solver settings: :class:`FitOptions`.

Modules
-------
model   the components (:class:`LeakData`, :func:`leak_data`, :func:`from_line_result`,
        :func:`concat`), the shared pose errors (:func:`shared_errors`) and :func:`sink_velocity`
fit     :func:`fit_sink`, :class:`SinkFit`, :class:`Outlet`, :class:`FitOptions`,
        :func:`flow_line_intersection`, :func:`ellipse_2d`
count   :func:`count_outlets` (how many outlets), :class:`OutletCount`, :class:`CountStep`
grid    :func:`grid_flow`, :class:`FlowGrid`

The product writers (PNG, VTK, HDF5) live in :mod:`fusion.products.leak`, which imports this
package; nothing here imports them back.

Examples
--------
>>> import numpy as np
>>> from fusion.leak import leak_data, sink_velocity, fit_sink
>>> rng = np.random.default_rng(0)
>>> p = rng.uniform([-0.15, -0.15, 0.03], [0.15, 0.15, 0.2], (300, 3))
>>> e = rng.normal(size=(300, 3)); e /= np.linalg.norm(e, axis=1, keepdims=True)
>>> x0, q = np.array([0.02, -0.01, 0.0]), 14e-3 / 60
>>> v = np.einsum("ij,ij->i", sink_velocity(p, x0, q, model="wall"), e)
>>> fit = fit_sink(leak_data(p, e, v, np.full(300, 1e-8)), model="wall")
>>> bool(fit.detected), (np.round(fit.outlet, 4) + 0.0).tolist(), round(fit.q * 6e4, 2)
(True, [0.02, -0.01, 0.0], 14.0)
"""

from __future__ import annotations

from .count import CountStep, OutletCount, count_outlets
from .fit import MAX_OUTLETS, FitOptions, Outlet, SinkFit, ellipse_2d, fit_sink, flow_line_intersection
from .grid import FlowGrid, grid_flow
from .model import MODELS  # noqa: F401 - fusion.leak.MODELS as before
from .model import LeakData, SharedErrors, concat, from_line_result, leak_data, shared_errors, sink_velocity

__all__ = ["LeakData", "SharedErrors", "shared_errors", "leak_data", "from_line_result", "concat", "sink_velocity",
           "flow_line_intersection", "FitOptions", "Outlet", "SinkFit", "fit_sink", "CountStep", "OutletCount",
           "count_outlets", "MAX_OUTLETS", "FlowGrid", "grid_flow", "ellipse_2d"]
