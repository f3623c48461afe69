"""The ``>>>`` examples of the docstrings run as written: every module of the package (``__main__`` aside)."""

import doctest
import importlib
import pkgutil

import pytest

import sb3_safety_layer
import sb3_safety_layer.envs

MODULES = sorted(
    name
    for path, prefix in (
        (sb3_safety_layer.__path__, "sb3_safety_layer."),
        (sb3_safety_layer.envs.__path__, "sb3_safety_layer.envs."),  # installed from the top-level envs/ folder
    )
    for _, name, _ in pkgutil.walk_packages(path, prefix)
    if name != "sb3_safety_layer.__main__"  # it runs the command line
)
#: The modules of the public entry points: each carries at least one example
WITH_EXAMPLES = {
    "sb3_safety_layer.active_set",
    "sb3_safety_layer.calibration",
    "sb3_safety_layer.callbacks",
    "sb3_safety_layer.constraints",
    "sb3_safety_layer.data",
    "sb3_safety_layer.infos",
    "sb3_safety_layer.last_layer",
    "sb3_safety_layer.layer",
    "sb3_safety_layer.model",
    "sb3_safety_layer.pretraining",
    "sb3_safety_layer.projection",
    "sb3_safety_layer.save_util",
    "sb3_safety_layer.wrapper",
}


def test_the_list_of_modules_is_complete():
    assert WITH_EXAMPLES <= set(MODULES) and "sb3_safety_layer.envs.ball" in MODULES


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name: str):
    result = doctest.testmod(importlib.import_module(name), optionflags=doctest.NORMALIZE_WHITESPACE)
    assert result.failed == 0
    assert result.attempted > 0 or name not in WITH_EXAMPLES
