"""numba caches of rhinous's kernels go to the user cache folder, never into the package tree."""

import importlib
import os
import re
import subprocess
import sys
from pathlib import Path

from ultrasound import _jit

ROOT = Path(__file__).resolve().parent.parent
KERNEL_MODULES = ["ultrasound._covariance", "ultrasound._uvp_fused", "ultrasound.imaging._prep",
                  "ultrasound.imaging._numba", "ultrasound.simulate._kernels", "fusion._debris_kernels"]


def _dispatchers():
    from numba.core.registry import CPUDispatcher
    for name in KERNEL_MODULES:
        mod = importlib.import_module(name)
        for attr, obj in vars(mod).items():
            if isinstance(obj, CPUDispatcher):
                yield f"{name}.{attr}", obj
            elif isinstance(obj, tuple):
                for k, o in enumerate(obj):
                    if isinstance(o, CPUDispatcher):
                        yield f"{name}.{attr}[{k}]", o
    from ultrasound.uvp import _numba_kernels
    for attr, obj in _numba_kernels().items():
        yield f"ultrasound.uvp._numba_kernels()[{attr!r}]", obj


def test_every_kernel_caches_in_the_user_cache_dir():
    found = list(_dispatchers())
    assert len(found) >= 20
    want = str(_jit.cache_dir()) if not os.environ.get("NUMBA_CACHE_DIR") else os.environ["NUMBA_CACHE_DIR"]
    for name, disp in found:
        path = disp._cache._cache_path
        assert path.startswith(want), f"{name} caches in {path}, not under {want}"
        assert not path.startswith(str(ROOT / name.split(".")[0])), name


def test_no_kernel_bypasses_the_wrapper():
    """Every numba decorator in the packages goes through ``ultrasound._jit.njit``."""
    direct = re.compile(r"(\bnb|\bnumba)\.(njit|jit|vectorize|guvectorize|cfunc)\b|from numba import .*\b(njit|jit)\b")
    bad = []
    for pkg in _jit.PACKAGES:
        for f in (ROOT / pkg).rglob("*.py"):
            if f.name == "_jit.py":
                continue
            for i, line in enumerate(f.read_text().splitlines(), 1):
                code = line.split("#")[0]
                if direct.search(code):
                    bad.append(f"{f.relative_to(ROOT)}:{i}: {line.strip()}")
    assert not bad, "decorate kernels with ultrasound._jit.njit:\n" + "\n".join(bad)


def _run(code, env, cwd):
    e = {k: v for k, v in os.environ.items() if k not in ("NUMBA_CACHE_DIR", "RHINOUS_CACHE_DIR")}
    e.update(env)
    r = subprocess.run([sys.executable, "-c", code], env=e, cwd=cwd, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    return r.stdout.strip()


COMPILE = ("import numpy as np\n"
           "from ultrasound._covariance import eig_sym3\n"
           "eig_sym3(np.eye(3) * 2.0, np.zeros(3), np.zeros((3, 3)), np.zeros((3, 3)))\n"
           "print(eig_sym3._cache._cache_path)\n")


def test_compiled_files_land_in_rhinous_cache_dir(tmp_path):
    path = _run(COMPILE, {"RHINOUS_CACHE_DIR": str(tmp_path / "c")}, tmp_path)
    assert Path(path).parent == tmp_path / "c" / "numba"
    files = sorted(p.suffix for p in Path(path).iterdir())
    assert ".nbi" in files and ".nbc" in files
    # XDG_CACHE_HOME is the default on Linux
    if sys.platform.startswith("linux"):
        path = _run(COMPILE, {"XDG_CACHE_HOME": str(tmp_path / "xdg")}, tmp_path)
        assert Path(path).is_relative_to(tmp_path / "xdg" / "rhinous" / "numba")


def test_numba_cache_dir_still_wins(tmp_path):
    path = _run(COMPILE, {"NUMBA_CACHE_DIR": str(tmp_path / "n"), "RHINOUS_CACHE_DIR": str(tmp_path / "c")},
                tmp_path)
    assert Path(path).is_relative_to(tmp_path / "n")
    assert not (tmp_path / "c" / "numba").exists() or not any((tmp_path / "c" / "numba").iterdir())


def test_fallback_when_cache_dir_is_a_file(tmp_path):
    """A cache folder that cannot be made (here: a file in the way) falls back to the temp folder."""
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    path = _run(COMPILE, {"RHINOUS_CACHE_DIR": str(blocker)}, tmp_path)
    assert not path.startswith(str(blocker)) and "rhinous-" in path


def test_clear_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("RHINOUS_CACHE_DIR", str(tmp_path))
    _run(COMPILE, {"RHINOUS_CACHE_DIR": str(tmp_path)}, tmp_path)
    d, n = _jit.clear_cache()
    assert d == tmp_path / "numba" and n >= 2 and not d.exists()
