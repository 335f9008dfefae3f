"""Optional extras stay optional: without OpenCV (``vision``) and pyuff-ustb (``uff``) the
toolkit imports, ``rhinous demo --quick`` runs, and the commands that need an extra say which
one to install, in one line.

The missing packages are simulated in a subprocess by an import hook that refuses them (as
``pip install .`` without extras leaves them absent).
"""

import os
import subprocess
import sys

import pytest

BLOCK = '''
import importlib.abc, sys
class _Refuse(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in ("cv2", "pyuff_ustb"):
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
        return None
sys.meta_path.insert(0, _Refuse())
for m in [m for m in sys.modules if m.split(".")[0] in ("cv2", "pyuff_ustb")]:
    del sys.modules[m]
'''


def _python(code, tmp_path, *args):
    env = {**os.environ, "MPLBACKEND": "Agg"}
    return subprocess.run([sys.executable, "-c", BLOCK + code, *args], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=900)


def test_imports_and_scores_without_opencv(tmp_path):
    r = _python('''
import numpy as np
import robots, robots.vision, robots.vision.metrics, robots.vision.geometry
import fusion, fusion.cli, fusion.debris, fusion.pipeline
from robots.vision import accuracy_completeness, fit_rigid_2d
pts = np.random.default_rng(0).uniform(size=(50, 3))
s = accuracy_completeness(pts, pts + 1e-4, 1e-3)
assert s.accuracy == 1.0 and s.completeness == 1.0
try:
    robots.vision.blur_degree
except ImportError as exc:
    from ultrasound import MissingExtraError
    assert isinstance(exc, MissingExtraError) and "rhinous[vision]" in str(exc)
else:
    raise SystemExit("blur_degree imported without OpenCV")
assert "cv2" not in sys.modules
print("ok")
''', tmp_path)
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr


def _cli(tmp_path, *argv):
    return _python("from fusion.cli import main\nsys.exit(main(sys.argv[1:]))", tmp_path, *argv)


@pytest.mark.parametrize("argv, extra", [(["vo", "--simulate", "--out", "vo"], "rhinous[vision]"),
                                         (["export-uff", "missing.h5", "--out", "x.uff"], "rhinous[uff]")])
def test_commands_needing_an_extra_say_which_in_one_line(tmp_path, argv, extra):
    if argv[0] == "export-uff":
        r = _cli(tmp_path, "acquire", "--device", "sim", "--scene", "tank-wall", "--duration", "0.2",
                 "--out", "run", "--quiet")
        assert r.returncode == 0, r.stderr
        argv = ["export-uff", "run", "--out", "x.uff"]
    r = _cli(tmp_path, *argv)
    assert r.returncode == 1
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and extra in lines[0] and "Traceback" not in r.stderr, r.stderr
    assert _cli(tmp_path, "--help").returncode == 0


@pytest.mark.slow
def test_quick_demo_runs_without_the_extras(tmp_path):
    r = _cli(tmp_path, "demo", "--quick", "--out", "demo", "--quiet")
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    assert (tmp_path / "demo" / "summary.json").exists()
