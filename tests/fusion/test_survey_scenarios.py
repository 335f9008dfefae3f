"""Seeded short surveys of scenarios nobody built the answer into (issue 13): an off-centre outlet
under a cross-tank current with the debris moved and turned, and two outlets 200 mm apart.

Short surveys: stations through the lattice openings around where the outlets happen to be (a
``[plan]`` survey of the whole tank takes minutes; ``benchmarks/leak_coverage.py`` runs those).
"""

import math

import numpy as np
import pytest

from fusion.cli.survey import GROSS_MAHALANOBIS_XY, run_scenario
from fusion.sim import scenario

QUICK = (scenario._CONFIGS / "survey-quick.toml").read_text()
HEAD = QUICK[:QUICK.index("[[station]]")]


def _stations(exits, yaws="[0.0, 90.0, 180.0, 270.0]"):
    return "".join(f"\n[[station]]\nexit = [{x:.3f}, {y:.3f}]\ndepths = [0.50]\nyaws = {yaws}\nflow = true\n"
                   for x, y in exits)


def _around(x, y, d=0.05):
    return [(x - d, y - d), (x + d, y - d), (x + d, y + d), (x - d, y + d)]


@pytest.fixture(scope="module")
def off_centre(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("offc")
    text = (HEAD.replace("position = [0.60, 0.0]", "position = [0.35, 0.20]")
            .replace("background = [0.001, 0.0, 0.0]", "background = [0.0, 0.004, 0.0]")
            .replace("centre = [0.86, 0.0]", "centre = [0.80, -0.15]")
            .replace("yaw = 0.0 ", "yaw = 30.0 ")
            .replace("thetas = [0.0]", "thetas = [0.0, 0.2]")
            .replace('name = "demo-tank-quick"', 'name = "off-centre"'))
    text += _stations(_around(0.35 - 0.0, 0.20 + 0.0))
    text += "\n[[station]]\nexit = [0.80, -0.15]\ndepths = [0.50]\nyaws = [0.0, 90.0]\nfmc = [\"upper\", \"lower\"]\n"
    f = tmp / "s.toml"
    f.write_text(text)
    return run_scenario(str(f), tmp / "out")


def test_off_centre_outlet_is_found_within_its_stated_uncertainty(off_centre):
    lk = off_centre["leak"]
    assert lk["detected"] and lk["n_outlets"] == 1, lk.get("count_reason")
    o = lk["outlets"][0]
    assert o["truth_index"] == 0 and o["error_mm"] <= 10.0
    assert o["mahalanobis_xy"] <= GROSS_MAHALANOBIS_XY
    assert abs(o["q_l_min"] - 14.0) <= max(4 * o["q_std_l_min"], 0.15 * 14.0)
    assert off_centre["checks"]["outlet_count"]["pass"]


def test_cross_tank_current_is_recovered_or_said_unconstrained(off_centre):
    """4 mm/s along y, beams steered 0.2 rad: every component within 3 sigma or unconstrained."""
    lk = off_centre["leak"]
    for k in range(3):
        if lk["background_constrained"][k]:
            assert lk["background_error_sigma"][k] <= 3.0, (k, lk["background_m_s"], lk["background_std_m_s"])
        else:
            assert lk["background_std_m_s"][k] >= 5e-3          # stated as not known, not as a value


def test_moved_and_turned_debris_is_still_mapped(off_centre):
    d = off_centre.get("debris")
    assert d is not None and d["images"] == 4
    assert d["scores"]["20mm"]["accuracy"] >= 0.9


@pytest.fixture(scope="module")
def two_outlets(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("two")
    a, b = (0.40, -0.10), (0.40 + 0.2 * math.cos(0.5), -0.10 + 0.2 * math.sin(0.5))
    text = (HEAD.replace("position = [0.60, 0.0]", f"position = [{a[0]}, {a[1]}]")
            .replace("[flow]", f"[[outlet]]\nposition = [{b[0]:.4f}, {b[1]:.4f}]\nq = 2.3333e-4\n\n[flow]")
            .replace('name = "demo-tank-quick"', 'name = "two-outlets"'))
    text += _stations(_around(*a) + _around(*b), yaws="[0.0, 180.0]")
    f = tmp / "two.toml"
    f.write_text(text)
    return run_scenario(str(f), tmp / "out")


def test_two_outlets_200_mm_apart_are_both_found_with_the_exact_poses(two_outlets):
    """The survey, the UVP chain's measurement model and the count: both outlets, each 14 L/min."""
    lk = two_outlets["leak_exact_poses"]
    assert lk["n_outlets"] == 2, lk.get("count_reason")
    assert sorted(o["truth_index"] for o in lk["outlets"]) == [0, 1]
    for o in lk["outlets"]:
        assert o["error_mm"] <= 10.0 and o["mahalanobis_xy"] <= GROSS_MAHALANOBIS_XY
        assert abs(o["q_l_min"] - 14.0) <= max(4 * o["q_std_l_min"], 0.15 * 14.0)


@pytest.mark.xfail(strict=True, reason="with the estimated poses (1.5-3.6 mm, now stated honestly) the near-outlet "
                   "gates of this survey disagree at chi2/dof 2.8: the second outlet's Wald p (0.005) misses the "
                   "look-elsewhere level (0.001); with that level at 0.01 both are counted but 24 and 80 mm off "
                   "(docs/leak_map.md, '2-D drives')")
def test_two_outlets_200_mm_apart_are_both_found_with_the_estimated_poses(two_outlets):
    lk = two_outlets["leak"]
    assert lk["n_outlets"] == 2, lk.get("count_reason")
    assert all(o["error_mm"] <= 30.0 for o in lk["outlets"])
    assert two_outlets["checks"]["outlet_count"]["pass"]
