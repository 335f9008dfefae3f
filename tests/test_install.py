"""The README's two install modes, one after the other in one fresh venv, in both orders.

A user runs ``pip install ".[all]"`` (a regular install into site-packages) and then
``pip install -e ".[test]"`` (an editable one), or the reverse. After each, the packages
import and ``rhinous`` starts from a folder outside the checkout, and a run that compiles
numba kernels leaves nothing in the installed package tree (the left-over ``__pycache__``
of numba caches once turned ``site-packages/ultrasound`` into a namespace package that
shadowed the editable install: ``rhinous`` stopped starting).

The venv gets the dependencies from this test's own environment (a ``.pth`` line) and
installs rhinous itself with ``--no-deps --no-build-isolation --no-index``: offline, and a
few seconds per install. setuptools and wheel come with the test extra for this.
"""

import os
import shutil
import site
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("ultrasound", "acquisition", "robots", "fusion")
IGNORE = shutil.ignore_patterns(".git", "__pycache__", "build", "dist", "*.egg-info", ".pytest_cache",
                                ".hypothesis", "demo-output", "*.nbi", "*.nbc")
COMPILE = ("import numpy as np\n"
           "from ultrasound.uvp._covariance import eig_sym3\n"
           "eig_sym3(np.eye(3) * 2.0, np.zeros(3), np.zeros((3, 3)), np.zeros((3, 3)))\n"
           "import fusion.debris._kernels\n")


def _venv(tmp_path):
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, capture_output=True, timeout=300)
    py = venv / ("Scripts/python.exe" if os.name == "nt" else "bin/python")
    purelib = subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                             check=True, capture_output=True, text=True).stdout.strip()
    # the dependencies: this environment's site-packages, after the venv's own
    outer = {sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"], *site.getsitepackages()}
    Path(purelib, "zz_rhinous_test_deps.pth").write_text("\n".join(sorted(outer)) + "\n")
    return py, Path(purelib), outer


def _run(args, cwd, env, timeout=600):
    r = subprocess.run([str(a) for a in args], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, f"{' '.join(map(str, args))} exited {r.returncode}:\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
    return r.stdout


def _pip_install(py, src, editable, cwd, env):
    args = [py, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation", "--no-index",
            "--disable-pip-version-check"]
    _run(args + (["-e", src] if editable else [src]), cwd, env)


def _check_outside(py, purelib, src, editable, cwd, env):
    """Imports and the CLI work from ``cwd`` (outside the checkout); compiled caches stay out of the tree."""
    where = _run([py, "-c", "import ultrasound, acquisition, robots, fusion, fusion.cli\n"
                  "from ultrasound import RhinousError\n"
                  "print(ultrasound.__file__)"], cwd, env).strip()
    want = src if editable else purelib
    assert Path(where).resolve().is_relative_to(want.resolve()), (where, want)
    rhinous = py.parent / ("rhinous.exe" if os.name == "nt" else "rhinous")
    assert "demo" in _run([rhinous, "--help"], cwd, env)
    assert "numba" in _run([rhinous, "info"], cwd, env)
    _run([py, "-c", COMPILE], cwd, env)
    for base in (purelib, src):
        for pkg in PACKAGES:
            left = [p for p in (base / pkg).rglob("*") if p.suffix in (".nbi", ".nbc")] if (base / pkg).exists() else []
            assert not left, f"numba cache files in the package tree: {left[:3]}"
    assert any(Path(env["RHINOUS_CACHE_DIR"]).rglob("*.nbi"))


@pytest.mark.slow
@pytest.mark.parametrize("order", [("regular", "editable"), ("editable", "regular")])
def test_install_modes_in_turn_then_import_from_outside(tmp_path, order):
    src = tmp_path / "rhinous-src"
    shutil.copytree(ROOT, src, ignore=IGNORE)
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PYTHON", "NUMBA_CACHE", "VIRTUAL_ENV"))}
    env["RHINOUS_CACHE_DIR"] = str(tmp_path / "cache")
    env["MPLBACKEND"] = "Agg"
    py, purelib, outer = _venv(tmp_path)
    for mode in order:
        _pip_install(py, src, mode == "editable", outside, env)
        _check_outside(py, purelib, src, mode == "editable", outside, env)
    # and after the last install is removed, nothing of rhinous is left to import
    _run([py, "-m", "pip", "uninstall", "-y", "-q", "rhinous"], outside, env)
    for pkg in PACKAGES:
        assert not (purelib / pkg).exists(), f"site-packages/{pkg} left behind after pip uninstall"
    if not any(Path(p, "ultrasound").exists() for p in outer):     # (a regular install in this test's env)
        r = subprocess.run([str(py), "-c", "import ultrasound"], cwd=outside, env=env, capture_output=True, text=True)
        assert r.returncode != 0 and "No module named 'ultrasound'" in r.stderr
