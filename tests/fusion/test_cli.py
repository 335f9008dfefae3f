"""The rhinous command line: version, info and the imaging commands end to end."""

import json

import pytest

from fusion.cli import build_parser, main


def test_version(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert "rhinous 0." in capsys.readouterr().out


def test_info_json_lists_versions_and_opencl(capsys):
    assert main(["info", "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    for key in ("numpy", "numba", "pyopencl", "numba_threads", "opencl_platforms"):
        assert key in info
    assert info["numba_threads"] >= 1


def test_info_names_the_kernel_cache_and_clears_it(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("RHINOUS_CACHE_DIR", str(tmp_path))
    monkeypatch.delenv("NUMBA_CACHE_DIR", raising=False)
    assert main(["info", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["kernel_cache"] == str(tmp_path / "numba")
    (tmp_path / "numba" / "ultrasound_x").mkdir(parents=True)
    for name in ("a.nbi", "a.nbc"):
        (tmp_path / "numba" / "ultrasound_x" / name).write_bytes(b"x")
    assert main(["info", "--clear-cache"]) == 0
    assert "removed 2 " in capsys.readouterr().out and not (tmp_path / "numba").exists()


def test_help_lists_commands():
    text = build_parser().format_help()
    for cmd in ("info", "image", "demo"):
        assert cmd in text


def test_image_point_writes_products_and_meets_resolution(tmp_path, capsys):
    out = tmp_path / "point"
    assert main(["image", "--simulate", "point", "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert (out / "image.png").stat().st_size > 1000
    import numpy as np

    with np.load(out / "image.npz") as z:
        assert z["envelope"].shape == (z["depth_m"].size, z["lateral_m"].size)
    lam = summary["c_m_s"] / summary["f0_hz"]
    assert summary["peak_error_m"] < lam / 4
    assert 0.75 <= summary["lateral_width_over_diffraction"] <= 1.25
    assert "peak error" in capsys.readouterr().out


def test_image_requires_a_scene(tmp_path, capsys):
    assert main(["image", "--out", str(tmp_path)]) == 2
    assert "--simulate" in capsys.readouterr().err


def test_one_module_per_command_one_handler_style():
    """Every command module registers exactly one command whose handler is its own ``run``."""
    import argparse
    import importlib

    from fusion.cli import COMMAND_MODULES
    seen = set()
    for name in COMMAND_MODULES:
        mod = importlib.import_module(name)
        p = argparse.ArgumentParser()
        sub = p.add_subparsers(dest="command")
        mod.register(sub)
        assert len(sub.choices) == 1, (name, list(sub.choices))
        (cmd, parser), = sub.choices.items()
        assert cmd not in seen
        seen.add(cmd)
        actions = [parser] + [c for a in parser._actions if isinstance(a, argparse._SubParsersAction)
                              for c in a.choices.values()]
        handlers = {x.get_default("func") for x in actions} - {None}
        assert handlers == {mod.run}, (name, handlers)
    assert len(seen) == len(COMMAND_MODULES) == 18
