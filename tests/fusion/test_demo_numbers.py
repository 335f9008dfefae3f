"""benchmarks/demo_numbers.py: the before/after comparison of the demo's numbers for refactors."""

import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def test_demo_numbers_compare_flags_changes_not_timings():
    spec = importlib.util.spec_from_file_location("demo_numbers", ROOT / "benchmarks" / "demo_numbers.py")
    m = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(m)
    a = m.flatten({"run": "/x/run.h5", "times_s": {"uvp": 1.0}, "leak": {"error_mm": 2.0, "sigma": [0.5, 1.0],
                                                                          "pixels_per_s": 9.0}, "ok": True})
    assert a == {"leak.error_mm": 2.0, "leak.sigma[0]": 0.5, "leak.sigma[1]": 1.0, "ok": True}
    b = {**a, "leak.error_mm": 2.0 + 1e-9}
    assert m.differences(a, a) == ([], 0.0)
    lines, worst = m.differences(a, b)
    assert len(lines) == 1 and "leak.error_mm" in lines[0] and worst == pytest.approx(5e-10)
    assert m.differences(a, b, rtol=1e-6)[0] == []
    assert "only in after" in m.differences(a, {**b, "new": 1}, rtol=1e-6)[0][0]
