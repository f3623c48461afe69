import importlib.util
import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import sb3_safety_layer  # noqa: F401  (registers the envs)
from sb3_safety_layer.envs import VELOCITY_ENV_IDS
from sb3_safety_layer.envs.velocity import PLANAR, VELOCITY_THRESHOLDS

# Safety-Gymnasium's Safety*Velocity-v1 thresholds (safety_gymnasium/tasks/safe_velocity/*_v1.py)
SAFETY_GYMNASIUM = {"HalfCheetah": 3.2096, "Hopper": 0.7402, "Walker2d": 2.3415, "Ant": 2.6222, "Swimmer": 0.2282}
SAFETY_GYMNASIUM["Humanoid"] = 1.4149


def test_thresholds_and_ids():
    assert VELOCITY_THRESHOLDS == SAFETY_GYMNASIUM
    assert PLANAR == {"Ant", "Humanoid"}
    assert set(VELOCITY_ENV_IDS) == {f"SB3Safe{robot}Velocity-v0" for robot in SAFETY_GYMNASIUM}
    assert not any(env_id.startswith("Safety") for env_id in VELOCITY_ENV_IDS)  # Safety-Gymnasium's own prefix


def test_import_without_mujoco_and_the_error_names_the_extra():
    code = (
        "import sys; sys.modules['mujoco'] = None\n"
        "import gymnasium as gym, sb3_safety_layer\n"
        "try:\n    gym.make('SB3SafeHopperVelocity-v0')\n"
        "except gym.error.DependencyNotInstalled as error:\n    print('ERROR', error)\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120)
    assert "ERROR" in result.stdout and "sb3-safety-layer[mujoco]" in result.stdout


needs_mujoco = pytest.mark.skipif(importlib.util.find_spec("mujoco") is None, reason="needs the mujoco extra")


@needs_mujoco
@pytest.mark.parametrize("env_id", VELOCITY_ENV_IDS)
def test_env_checkers(env_id):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # unbounded observation spaces, a wrapped env: gymnasium's own MuJoCo warnings
        gym_check_env(gym.make(env_id), skip_render_check=True)
        sb3_check_env(gym.make(env_id), warn=False)


@needs_mujoco
@pytest.mark.parametrize("env_id", ["SB3SafeHalfCheetahVelocity-v0", "SB3SafeAntVelocity-v0"])
def test_cost_is_safety_gymnasiums(env_id):
    """c = velocity - threshold with Safety-Gymnasium's velocity: forward (x) or planar speed, from the step's info."""
    robot = env_id.removeprefix("SB3Safe").removesuffix("Velocity-v0")
    threshold = 0.3  # low enough for random actions to cross it
    env = gym.make(env_id, threshold=threshold)
    _, info = env.reset(seed=0)
    assert info["constraint_values"].shape == (1,) and info["cost"] == 0.0
    env.action_space.seed(0)
    costs = 0
    for _ in range(300):
        _, _, terminated, truncated, info = env.step(env.action_space.sample())
        velocity = info["x_velocity"] if robot not in PLANAR else np.hypot(info["x_velocity"], info["y_velocity"])
        assert info["constraint_values"][0] == pytest.approx(velocity - threshold)
        assert info["cost"] == float(velocity > threshold)
        costs += info["cost"]
        if terminated or truncated:
            break
    assert 0 < costs == info["episode_cost"]


@pytest.mark.parametrize("algo", ["sac", "td3"])
@pytest.mark.parametrize("variant", ["velocity", "velocity_safety_layer"])
def test_zoo_configs(algo, variant, tmp_path):
    pytest.importorskip("rl_zoo3")
    import argparse
    from pathlib import Path

    from rl_zoo3.exp_manager import ExperimentManager

    from sb3_safety_layer import SafetyMetricsCallback, SafetyModelRefitCallback

    config = Path(__file__).resolve().parents[1] / "zoo_configs" / f"{algo}_{variant}.yml"
    for env_id in VELOCITY_ENV_IDS:
        manager = ExperimentManager(argparse.Namespace(), algo, env_id, str(tmp_path), config=str(config))
        hyperparams, saved = manager.read_hyperparameters()
        processed, env_wrapper, callbacks, _ = manager._preprocess_hyperparams(hyperparams)
        assert int(saved["n_timesteps"]) == 1_000_000 and processed["learning_starts"] == 10_000
        expected = [SafetyMetricsCallback] + ([SafetyModelRefitCallback] if variant.endswith("layer") else [])
        assert [type(callback) for callback in callbacks] == expected
        if variant.endswith("layer"):
            ((name, kwargs),) = saved["env_wrapper"][0].items()
            assert name == "sb3_safety_layer.wrapper.SafetyLayerWrapper" and kwargs["margin"] is None
            assert kwargs["pretrain_kwargs"] == {"seed": 0}  # auto adds the env's PRETRAIN_DEFAULTS (drift)
        else:
            assert env_wrapper is None
