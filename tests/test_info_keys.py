"""The info keys: one spelling (``sb3_safety_layer.info_keys``), documented in the README, written where promised."""

import ast
from pathlib import Path

import gymnasium as gym
import numpy as np

from sb3_safety_layer import info_keys
from sb3_safety_layer.info_keys import (
    BOUNDARY_DISTANCE,
    COST,
    ENV_KEYS,
    LAYER_KEYS,
    MONITOR_INFO_KEYWORDS,
    SHAPING_PENALTY,
)
from sb3_safety_layer.pretraining import pretrain_safety_model
from sb3_safety_layer.shaping import RewardShapingWrapper
from sb3_safety_layer.wrapper import SafetyLayerWrapper

ROOT = Path(__file__).parents[1]
KEYS = {name: value for name, value in vars(info_keys).items() if name.isupper() and isinstance(value, str)}


def test_every_key_is_in_the_readme_table() -> None:
    readme = (ROOT / "README.md").read_text()
    rows = {line.split("|")[1].strip(" `"): line.split("|")[2].strip(" `") for line in readme.splitlines() if "| `" in line}
    assert {value: rows.get(value) for value in KEYS.values()} == {value: name for name, value in KEYS.items()}
    assert set(ENV_KEYS) | set(LAYER_KEYS) | set(MONITOR_INFO_KEYWORDS) <= set(KEYS.values())


def _string_constants(path: Path) -> set[str]:
    """The string literals of a module, its docstrings left out."""
    tree = ast.parse(path.read_text())
    docstrings = {
        id(node.body[0].value)
        for node in ast.walk(tree)
        if isinstance(node, ast.Module | ast.ClassDef | ast.FunctionDef)
        and node.body
        and isinstance(node.body[0], ast.Expr)
        and isinstance(node.body[0].value, ast.Constant)
    }
    return {
        node.value
        for node in ast.walk(tree)
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docstrings
    }


def test_no_module_spells_a_key_itself() -> None:
    # "cost" is also a plain column and count name (the benchmark's CSV, the callbacks' totals): not checked
    keys = set(KEYS.values()) - {COST}
    sources = [*sorted(path for folder in ("sb3_safety_layer", "envs", "benchmarks") for path in (ROOT / folder).glob("*.py"))]
    found = {path.name: sorted(_string_constants(path) & keys) for path in sources if path.name != "info_keys.py"}
    assert {name: spelled for name, spelled in found.items() if spelled} == {}


def test_envs_and_wrappers_write_their_keys() -> None:
    env = gym.make("Ball1D-v0")
    _, info = env.reset(seed=0)
    assert set(ENV_KEYS) | {BOUNDARY_DISTANCE} <= set(info)
    model, _ = pretrain_safety_model("Ball1D-v0", n_steps=500, epochs=2, seed=0)
    layer = SafetyLayerWrapper(RewardShapingWrapper(gym.make("Ball1D-v0"), margin=0.1, penalty=1.0), model)
    layer.reset(seed=0)
    _, _, _, _, info = layer.step(np.ones(1, dtype=np.float32))
    assert set(ENV_KEYS) | set(LAYER_KEYS) | {BOUNDARY_DISTANCE, SHAPING_PENALTY} <= set(info)
