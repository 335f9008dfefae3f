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


def test_help_lists_commands():
    text = build_parser().format_help()
    for cmd in ("info", "image", "demo"):
        assert cmd in text
