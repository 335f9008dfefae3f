"""Point-spread figures against analytic profiles."""

import math

import numpy as np
import pytest

from ultrasound import ParameterError, ShapeError
from ultrasound.quality import peak_position, point_spread, width_at_level


def test_width_of_gaussian_matches_analytic():
    x = np.linspace(-2e-3, 2e-3, 801)
    s = 0.25e-3
    p = np.exp(-x**2 / (2 * s**2))
    level = 10 ** (-6 / 20)
    assert width_at_level(p, x, -6.0) == pytest.approx(2 * s * math.sqrt(-2 * math.log(level)), rel=1e-4)
    # the main lobe only: a far side lobe above the level does not widen it
    p2 = p + 0.9 * np.exp(-(x - 1.5e-3) ** 2 / (2 * (0.05e-3) ** 2))
    assert width_at_level(p2, x, -6.0) == pytest.approx(width_at_level(p, x, -6.0), rel=1e-3)


def test_width_errors():
    x = np.linspace(-1, 1, 11)
    with pytest.raises(ParameterError, match="end of the profile"):
        width_at_level(np.ones(11), x)
    with pytest.raises(ShapeError):
        width_at_level(np.ones(5), x)
    with pytest.raises(ParameterError, match="level_db"):
        width_at_level(np.ones(11), x, 3.0)


def test_peak_position_is_subpixel():
    lat = np.linspace(-1e-3, 1e-3, 41)          # 50 um pixels
    dep = np.linspace(9e-3, 11e-3, 41)
    x0, z0 = 0.213e-3, 10.07e-3
    img = np.exp(-((lat[None, :] - x0) ** 2 + (dep[:, None] - z0) ** 2) / (2 * (0.2e-3) ** 2))
    x, z = peak_position(img, lat, dep)
    assert abs(x - x0) < 5e-6 and abs(z - z0) < 5e-6       # a tenth of a pixel
    f = point_spread(img, lat, dep)
    assert f["lateral_width"] == pytest.approx(f["axial_width"], rel=1e-2)
    with pytest.raises(ShapeError):
        peak_position(img, dep[:-1], lat)
