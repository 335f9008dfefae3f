"""Medium properties against published tables; array geometry and probe files."""

import math

import numpy as np
import pytest

from ultrasound import ConfigError, GeometryError, ParameterError
from ultrasound.array import DualPlaneArray, LinearArray, available_probes, load_probe
from ultrasound.medium import Medium, attenuation_water, sound_speed_water, NP_TO_DB


# Speed of sound in pure water at 1 atm (Del Grosso & Mader 1972 as tabulated by Kaye & Laby), m/s.
@pytest.mark.parametrize("t, c_ref", [(0.0, 1402.40), (10.0, 1447.27), (20.0, 1482.35),
                                      (30.0, 1509.13), (40.0, 1528.89)])
def test_sound_speed_matches_table(t, c_ref):
    assert sound_speed_water(t) == pytest.approx(c_ref, abs=0.15)


def test_sound_speed_thesis_range_and_vectorised():
    c = sound_speed_water(np.array([17.8, 21.1]))
    assert c.shape == (2,)
    assert 1474.0 < c[0] < c[1] < 1487.0


@pytest.mark.parametrize("bad", [-1.0, 96.0, float("nan")])
def test_sound_speed_rejects_out_of_range(bad):
    with pytest.raises(ParameterError, match="temperature"):
        sound_speed_water(bad)


def test_attenuation_water_textbook_value():
    # 0.22 dB / (m MHz^2) at 20 degC (Pinkerton 1949), quadratic in frequency.
    a1 = attenuation_water(1e6, 20.0) * NP_TO_DB
    assert a1 == pytest.approx(0.22, rel=0.02)
    assert attenuation_water(8e6, 20.0) == pytest.approx(64 * attenuation_water(1e6, 20.0))
    assert attenuation_water(1e6, 5.0) > attenuation_water(1e6, 20.0) > attenuation_water(1e6, 60.0)
    with pytest.raises(ParameterError, match="frequency"):
        attenuation_water(-1.0)


def test_medium_water():
    m = Medium.water(20.0)
    assert m.c == pytest.approx(1482.38, abs=0.01)
    assert m.attenuation(4e6) == pytest.approx(attenuation_water(4e6, 20.0))
    assert m.wavelength(4e6) == pytest.approx(m.c / 4e6)
    with pytest.raises(ParameterError, match="c"):
        Medium(c=-5.0)


def test_linear_array_geometry():
    a = LinearArray(64, 0.3e-3, 5e6)
    d = np.diff(a.positions, axis=0)
    assert np.allclose(d, [0.0, 0.3e-3, 0.0])
    assert np.allclose(a.positions.mean(axis=0), 0.0)
    assert np.allclose(a.normals, [1.0, 0.0, 0.0])
    assert a.aperture == pytest.approx(64 * 0.3e-3)
    assert a.element_width == pytest.approx(0.27e-3)
    g = a.plane_grid(np.linspace(-1e-3, 1e-3, 5), np.linspace(0.01, 0.02, 3))
    assert g.shape == (3, 5, 3)
    assert np.allclose(a.to_plane(g)[..., 1], np.linspace(0.01, 0.02, 3)[:, None])


def test_linear_array_rejects_bad_values():
    with pytest.raises(ParameterError, match="n_elements"):
        LinearArray(0, 1e-3, 1e6)
    with pytest.raises(ParameterError, match="pitch"):
        LinearArray(4, -1e-3, 1e6)
    with pytest.raises(ParameterError, match="element_width"):
        LinearArray(4, 1e-3, 1e6, element_width=2e-3)
    with pytest.raises(GeometryError, match="perpendicular"):
        LinearArray(4, 1e-3, 1e6, axis=(1, 0, 0), normal=(1, 0, 0))


def test_directivity_is_baffled_strip():
    a = LinearArray(1, 1e-3, 2e6, element_width=0.6e-3)
    c = 1500.0
    theta = math.radians(30.0)
    p = np.array([[0.1 * math.cos(theta), 0.1 * math.sin(theta), 0.0]])
    lam = c / 2e6
    x = 0.6e-3 * math.sin(theta) / lam
    expected = math.sin(math.pi * x) / (math.pi * x) * math.cos(theta)
    assert a.directivity(p, c)[0, 0] == pytest.approx(expected, rel=1e-9)
    assert a.directivity(np.array([[-0.01, 0.0, 0.0]]), c)[0, 0] == 0.0  # behind the face


def test_shipped_probes_load_and_follow_sensor_frame():
    assert {"rhinous-dual-4mhz", "rhinous-dual-8mhz", "linear-64-5mhz"} <= set(available_probes())
    s = load_probe("rhinous-dual-4mhz")
    assert isinstance(s, DualPlaneArray)
    assert s.n_channels == 14 and s.positions.shape == (14, 3)
    # upper along Y (X-Y plane), lower along Z (X-Z plane), both facing +X
    assert np.ptp(s.upper.positions[:, 1]) > 0 and np.ptp(s.upper.positions[:, 2]) == 0
    assert np.ptp(s.lower.positions[:, 2]) > 0 and np.ptp(s.lower.positions[:, 1]) == 0
    assert np.allclose(s.upper.normal, [1, 0, 0]) and np.allclose(s.lower.normal, [1, 0, 0])
    assert s.subarray("lower") is s.lower
    with pytest.raises(ParameterError, match="upper"):
        s.subarray("middle")
    assert load_probe("rhinous-dual-8mhz").upper.f0 == 8e6
    assert load_probe("linear-64-5mhz").n_elements == 64


def test_probe_file_errors_name_file_and_key(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('[probe]\nkind = "linear"\n[array]\nn_elements = 8\npitch = 1e-3\nf0 = 5.0\n')
    with pytest.raises(ConfigError, match=r"bad\.toml.*f0.*outside"):
        load_probe(bad)
    bad.write_text('[probe]\nkind = "linear"\n[array]\nn_elements = 8\nf0 = 5e6\n')
    with pytest.raises(ConfigError, match=r"\[array\] pitch is missing"):
        load_probe(bad)
    bad.write_text('[probe]\nkind = "triangle"\n')
    with pytest.raises(ConfigError, match="kind"):
        load_probe(bad)
    bad.write_text('not = [toml')
    with pytest.raises(ConfigError, match="TOML"):
        load_probe(bad)
    with pytest.raises(ConfigError, match="unknown probe"):
        load_probe("no-such-probe")


def test_dual_plane_rejects_arrays_outside_housing():
    wide = LinearArray(7, 5e-3, 4e6, origin=(0, 0, 0.0085))
    low = LinearArray(7, 2e-3, 4e6, origin=(0, 0, -0.0085), axis=(0, 0, 1))
    with pytest.raises(GeometryError, match="housing"):
        DualPlaneArray(wide, low)
