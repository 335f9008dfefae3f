"""Every script in examples/ runs to the end (in a temporary folder, off-screen).

The acquisition scripts (those with an ``--emulate`` option) run against the device
emulators, exactly as ``python examples/X.py --emulate``.
"""

import os
import runpy
import sys
from pathlib import Path

import pytest

EXAMPLES = sorted((Path(__file__).resolve().parent.parent / "examples").glob("*.py"))


@pytest.mark.parametrize("path", EXAMPLES, ids=[p.name for p in EXAMPLES])
def test_example_runs(path, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("MPLBACKEND", "Agg")
    argv = [str(path)] + (["--emulate"] if '"--emulate"' in path.read_text() else [])
    monkeypatch.setattr(sys, "argv", argv)
    runpy.run_path(str(path), run_name="__main__")
