"""The docstring examples of the robots modules (drivers, emulators, mechanisms) run as written."""

import doctest
import importlib

import pytest

MODULES = ["robots.clock", "robots.config", "robots.errors", "robots.base", "robots.winch", "robots.arm",
           "robots.sim", "robots.cli", "robots.epos2.serial_v2", "robots.epos2.objects",
           "robots.epos2.emulator", "robots.epos2.driver", "robots.epos2.canopen_link"]


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name):
    module = importlib.import_module(name)
    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    assert result.failed == 0, f"{result.failed} docstring example(s) failed in {name}"
