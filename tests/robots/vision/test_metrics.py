"""Accuracy / completeness (Eqs. 5.2, 5.3), error rates and PLY I/O."""

import numpy as np
import pytest

from robots.vision.metrics import accuracy_completeness, error_rate_per_1500, read_ply, write_ply
from ultrasound.errors import ConfigError, DataError, ShapeError


def test_acc_com_hand_computed():
    truth = np.array([[0, 0, 0], [0.1, 0, 0], [0.2, 0, 0], [0.3, 0, 0]], float)
    rec = np.array([[0.005, 0, 0], [0.1, 0.015, 0], [0.2, 0.03, 0], [1.0, 1.0, 0.0], [0.0, 0.0, 0.019]])
    s = accuracy_completeness(rec, truth, 0.02)
    # rec within 20 mm of the truth: 0.005, 0.015, 0.019 -> 3 of 5
    assert (s.n_acc, s.n_rec) == (3, 5) and s.accuracy == pytest.approx(0.6)
    # truth with a reconstructed point within 20 mm: 0.0 and 0.1 -> 2 of 4
    assert (s.n_com, s.n_truth) == (2, 4) and s.completeness == pytest.approx(0.5)
    s = accuracy_completeness(rec, truth, 0.031)
    assert s.n_acc == 4 and s.n_com == 3


def test_acc_com_against_brute_force():
    rng = np.random.default_rng(2)
    truth = rng.uniform(0, 1, (300, 3))
    rec = truth[:200] + rng.normal(0, 0.02, (200, 3))
    d = np.linalg.norm(rec[:, None] - truth[None], axis=2)
    s = accuracy_completeness(rec, truth, 0.03)
    assert s.n_acc == np.count_nonzero(d.min(axis=1) <= 0.03)
    assert s.n_com == np.count_nonzero(d.min(axis=0) <= 0.03)


def test_acc_com_bad_inputs():
    pts = np.zeros((4, 3))
    with pytest.raises(DataError, match="empty"):
        accuracy_completeness(np.zeros((0, 3)), pts)
    with pytest.raises(ShapeError, match=r"\(n, 3\)"):
        accuracy_completeness(np.zeros((4, 2)), pts)
    rng = np.random.default_rng(0)
    metres = rng.uniform(0, 2, (50, 3))
    with pytest.raises(DataError, match="units"):
        accuracy_completeness(metres * 1000.0, metres)
    with pytest.raises(DataError, match="NaN"):
        accuracy_completeness(np.full((3, 3), np.nan), metres)


def test_error_rate_per_1500():
    r = error_rate_per_1500([2.908, 3.451], [2.883, 3.528], path_length=4.5)
    assert r == pytest.approx([25 / 3, 77 / 3])
    with pytest.raises(ShapeError):
        error_rate_per_1500([1, 2], [1, 2, 3])


@pytest.mark.parametrize("binary", [True, False])
def test_ply_roundtrip(tmp_path, binary):
    pts = np.random.default_rng(1).normal(size=(25, 3))
    write_ply(tmp_path / "c.ply", pts, binary=binary)
    assert np.allclose(read_ply(tmp_path / "c.ply"), pts)


def test_ply_with_extra_properties(tmp_path):
    head = ("ply\nformat binary_little_endian 1.0\nelement vertex 2\nproperty float x\nproperty float y\n"
            "property float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")
    dt = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1"), ("g", "u1"), ("b", "u1")])
    v = np.array([(1, 2, 3, 255, 0, 0), (4, 5, 6, 0, 255, 0)], dtype=dt)
    (tmp_path / "c.ply").write_bytes(head.encode() + v.tobytes())
    assert np.allclose(read_ply(tmp_path / "c.ply"), [[1, 2, 3], [4, 5, 6]])
    (tmp_path / "bad.ply").write_text("not a ply")
    with pytest.raises(ConfigError, match="not a PLY"):
        read_ply(tmp_path / "bad.ply")
    with pytest.raises(ConfigError, match="does not exist"):
        read_ply(tmp_path / "none.ply")
