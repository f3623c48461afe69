"""The ``>>>`` examples of the public docstrings run as written."""

import doctest
import importlib

import pytest

MODULES = (
    "sb3_safety_layer.active_set",
    "sb3_safety_layer.last_layer",
    "sb3_safety_layer.pretraining",
    "sb3_safety_layer.projection",
    "sb3_safety_layer.wrapper",
)


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name: str):
    result = doctest.testmod(importlib.import_module(name), optionflags=doctest.NORMALIZE_WHITESPACE)
    assert result.attempted > 0 and result.failed == 0
