"""numba caches of rhinous's kernels go to the user cache folder, never into the package tree."""

import importlib
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ultrasound import jit

ROOT = Path(__file__).resolve().parents[2]
KERNEL_MODULES = ["ultrasound.uvp._covariance", "ultrasound.uvp._fused", "ultrasound.uvp._numba",
                  "ultrasound.imaging._prep", "ultrasound.imaging._numba", "ultrasound.simulate._kernels",
                  "fusion.debris._kernels"]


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


def test_every_kernel_caches_in_the_user_cache_dir():
    found = list(_dispatchers())
    assert len(found) >= 20
    want = str(jit.cache_dir()) if not os.environ.get("NUMBA_CACHE_DIR") else os.environ["NUMBA_CACHE_DIR"]
    for name, disp in found:
        path = disp._cache._cache_path
        assert path.startswith(want), f"{name} caches in {path}, not under {want}"
        assert not path.startswith(str(ROOT / name.split(".")[0])), name


def test_no_kernel_bypasses_the_wrapper():
    """Every numba decorator in the packages goes through ``ultrasound.jit.njit``."""
    direct = re.compile(r"(\bnb|\bnumba)\.(njit|jit|vectorize|guvectorize|cfunc)\b|from numba import .*\b(njit|jit)\b")
    bad = []
    for pkg in jit.PACKAGES:
        for f in (ROOT / pkg).rglob("*.py"):
            if f.relative_to(ROOT).as_posix() == "ultrasound/jit.py":
                continue
            for i, line in enumerate(f.read_text().splitlines(), 1):
                code = line.split("#")[0]
                if direct.search(code):
                    bad.append(f"{f.relative_to(ROOT)}:{i}: {line.strip()}")
    assert not bad, "decorate kernels with ultrasound.jit.njit:\n" + "\n".join(bad)


def _run(code, env, cwd):
    e = {k: v for k, v in os.environ.items() if k not in ("NUMBA_CACHE_DIR", "RHINOUS_CACHE_DIR")}
    e.update(env)
    r = subprocess.run([sys.executable, "-c", code], env=e, cwd=cwd, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    return r.stdout.strip()


COMPILE = ("import numpy as np\n"
           "from ultrasound.uvp._covariance import eig_sym3\n"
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
    d, n = jit.clear_cache()
    assert d == tmp_path / "numba" and n >= 2 and not d.exists()


KERNELS_RUN = '''
import sys
import numpy as np
from ultrasound.array import load_probe
from ultrasound.imaging import tfm
from ultrasound.simulate import PulseTrain, ReceiveWindow, Seeding, Uniform, ensemble, full_matrix
from ultrasound.uvp import LineProcessor, MeasurementLine, UVPSettings, effective_rows
C, FS = 1480.0, 16e6
upper = load_probe("rhinous-dual-4mhz").upper
z = upper.origin[2]
line = MeasurementLine(upper, first_gate=0.035, gate_spacing=2e-3, gate_length=1.5e-3, n_gates=16)
ens = ensemble(upper, Uniform((0.05, 0.02, 0.0)), window=ReceiveWindow(C, FS, 1600), pulses=PulseTrain(32, prf=2e3),
               seeding=Seeding(([0.015, -0.045, z - 0.0015], [0.085, 0.045, z + 0.0015]), density=1e8), rng=10,
               snr_db=20)
rf16 = np.round(ens.rf * (8000.0 / np.abs(ens.rf).max())).astype(np.int16)
proc = LineProcessor(line, UVPSettings(prf=2e3, c=C, fs=FS), n_samples=1600, n_pulses=32,
                     rows=effective_rows(line, C, return_centroids=True))
res = proc(rf16)
array = load_probe("linear-64-5mhz")
fmc = full_matrix(array, [[0.020, 0.0, 0.0]], window=ReceiveWindow(1480.0, 40e6, 1400))
grid = array.plane_grid(np.linspace(-3e-3, 3e-3, 61), np.linspace(17e-3, 23e-3, 61))
img = tfm(fmc, array, grid, c=1480.0, fs=40e6)
np.savez(sys.argv[1], velocity=res.velocity, covariance=res.covariance, f_doppler=res.f_doppler,
         axial=res.axial, principal=res.principal, fmc=fmc, image=img)
'''


@pytest.mark.slow
def test_results_do_not_depend_on_cache_state_or_threads(tmp_path):
    """Compiled in this process, loaded from the cache, one thread: the same results within the
    documented tolerance (docs/install.md): well-conditioned outputs to float32 rounding (1e-6
    relative), the seed probe's ill-conditioned lateral velocity within 1e-3 of its stated std."""
    script = tmp_path / "kernels.py"
    script.write_text(KERNELS_RUN)
    env = {k: v for k, v in os.environ.items() if k not in ("NUMBA_CACHE_DIR", "NUMBA_NUM_THREADS")}
    env["RHINOUS_CACHE_DIR"] = str(tmp_path / "cache")
    runs = {}
    for name, extra in (("compiled", {}), ("cached", {}), ("one_thread", {"NUMBA_NUM_THREADS": "1"})):
        out = tmp_path / f"{name}.npz"
        r = subprocess.run([sys.executable, str(script), str(out)], env={**env, **extra}, cwd=tmp_path,
                           capture_output=True, text=True, timeout=900)
        assert r.returncode == 0, r.stderr
        runs[name] = dict(np.load(out))
    assert any((tmp_path / "cache" / "numba").rglob("*.nbc"))
    ref = runs["compiled"]
    for name in ("cached", "one_thread"):
        got = runs[name]
        assert np.array_equal(got["fmc"], ref["fmc"]) or np.allclose(got["fmc"], ref["fmc"], rtol=1e-6,
                                                                      atol=1e-6 * np.abs(ref["fmc"]).max())
        assert np.allclose(got["image"], ref["image"], rtol=1e-5, atol=1e-5 * np.abs(ref["image"]).max()), name
        assert np.allclose(got["f_doppler"], ref["f_doppler"], rtol=1e-6, atol=1e-6 * np.abs(ref["f_doppler"]).max())
        for key in ("axial", "principal"):
            assert np.allclose(got[key], ref[key], rtol=1e-5, atol=1e-5 * np.abs(ref[key]).max()), (name, key)
        std = np.sqrt(np.maximum(np.einsum("gii->gi", ref["covariance"]), 0.0))
        d = np.abs(got["velocity"] - ref["velocity"])
        assert np.all(d[std > 0] <= 1e-3 * std[std > 0]) and np.all(d[std == 0] == 0.0), name
        assert np.allclose(got["covariance"], ref["covariance"], rtol=1e-4,
                           atol=1e-4 * np.abs(ref["covariance"]).max()), name


def test_a_kernels_stamp_covers_the_sources_it_may_call(tmp_path, monkeypatch):
    """numba's own stamp is the kernel's file alone: an edited callee in another file would keep its
    old machine code (the fused UVP kernel calls the covariance calibration of another module).
    rhinous's stamp covers the kernel's package and those below it in the import order."""
    for pkg in jit.PACKAGES:
        (tmp_path / pkg / "sub").mkdir(parents=True)
        (tmp_path / pkg / "__init__.py").write_text("")
        (tmp_path / pkg / "sub" / "k.py").write_text("x = 1\n")
    monkeypatch.setattr(jit, "_ROOT", tmp_path)
    kernel = str(tmp_path / "acquisition" / "sub" / "k.py")
    before = jit._layer_stamp(kernel)
    assert jit._layer_stamp(kernel) == before
    (tmp_path / "fusion" / "sub" / "k.py").write_text("x = 2\n")          # above: cannot be called
    assert jit._layer_stamp(kernel) == before
    (tmp_path / "ultrasound" / "sub" / "k.py").write_text("x = 22\n")     # below: may be called
    assert jit._layer_stamp(kernel) != before
    edited = jit._layer_stamp(kernel)
    (tmp_path / "acquisition" / "sub" / "new.py").write_text("y = 1\n")   # a new file of its own package
    assert jit._layer_stamp(kernel) != edited
