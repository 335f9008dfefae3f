"""The examples in the public docstrings of every package run and print what they say."""

import doctest
import importlib
import pkgutil

import pytest

import acquisition
import fusion
import robots
import ultrasound

MODULES = sorted(m.name for pkg in (ultrasound, acquisition, robots, fusion)
                 for m in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + "."))


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name):
    module = importlib.import_module(name)
    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    assert result.failed == 0, f"{result.failed} docstring example(s) failed in {name}"
