import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

from sb3_safety_layer import ConstraintWrapper, SafetyLayerWrapper, collect_transitions, pretrain_safety_model
from sb3_safety_layer.constraints import resolve_constraint_fn
from sb3_safety_layer.info_keys import ENV_KEYS as KEYS
from sb3_safety_layer.info_keys import MONITOR_INFO_KEYWORDS

SPEED_LIMIT = 4.0


def pendulum_speed(obs, info):
    """Pendulum-v1's angular velocity (obs[2]) within +-SPEED_LIMIT: one constraint per direction."""
    return [obs[2] - SPEED_LIMIT, -obs[2] - SPEED_LIMIT]


def make_pendulum(**kwargs):
    return ConstraintWrapper(gym.make("Pendulum-v1"), pendulum_speed, **kwargs)


def test_keys_and_counts_on_pendulum():
    env = make_pendulum()
    obs, info = env.reset(seed=0)
    assert set(KEYS) <= set(info)
    np.testing.assert_allclose(info["constraint_values"], pendulum_speed(obs, info))
    assert info["constraint_values"].dtype == np.float64 and info["constraint_values"].shape == (2,)
    assert info["cost"] == 0.0 and info["constraint_violation"] is False and info["episode_cost"] == 0.0
    env.action_space.seed(0)
    over, steps, episodes = 0, 0, 0
    for _ in range(600):
        obs, _, terminated, truncated, info = env.step(env.action_space.sample())
        steps += 1
        is_over = abs(float(obs[2])) > SPEED_LIMIT
        over += is_over
        assert info["constraint_violation"] is is_over and info["cost"] == float(is_over)
        assert info["episode_violations"] == over and info["episode_cost"] == float(over)
        assert not terminated  # only with terminate_on_violation
        if truncated:
            episodes += 1
            over = 0
            env.reset()
    assert episodes == 3 and env.num_constraints == 2


def test_terminate_on_violation():
    env = make_pendulum(terminate_on_violation=True)
    env.reset(seed=1)
    env.action_space.seed(1)
    for _ in range(200):
        _, _, terminated, truncated, info = env.step(env.action_space.sample())
        assert terminated == info["constraint_violation"]
        if terminated or truncated:
            break
    assert terminated and info["episode_violations"] == 1


def test_dotted_paths():
    assert resolve_constraint_fn("test_constraints:pendulum_speed") is pendulum_speed
    assert resolve_constraint_fn("test_constraints.pendulum_speed") is pendulum_speed
    env = ConstraintWrapper(gym.make("Pendulum-v1"), "test_constraints:pendulum_speed")
    _, info = env.reset(seed=0)
    assert info["constraint_values"].shape == (2,)


@pytest.mark.parametrize(
    ("constraint_fn", "error", "match"),
    [
        (42, TypeError, "callable or a dotted path"),
        ("no_such_module_xyz:fn", ValueError, "cannot import"),
        ("nodots", ValueError, "dotted path"),
        ("numpy:pi", TypeError, "expected a callable"),
    ],
)
def test_bad_constraint_fn_arguments(constraint_fn, error, match):
    with pytest.raises(error, match=match):
        ConstraintWrapper(gym.make("Pendulum-v1"), constraint_fn)


@pytest.mark.parametrize(
    ("constraint_fn", "error", "match"),
    [
        (lambda obs, info: [[0.0, 1.0]], ValueError, "flat sequence"),
        (lambda obs, info: [], ValueError, "flat sequence"),
        (lambda obs, info: [float("nan")], ValueError, "non-finite"),
        (lambda obs, info: "abc", TypeError, "K floats"),
    ],
)
def test_bad_constraint_values(constraint_fn, error, match):
    env = ConstraintWrapper(gym.make("Pendulum-v1"), constraint_fn)
    with pytest.raises(error, match=match):
        env.reset(seed=0)


def test_changing_number_of_constraints():
    calls = []

    def changing(obs, info):
        calls.append(1)
        return [-1.0] * len(calls)

    env = ConstraintWrapper(gym.make("Pendulum-v1"), changing)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="expected K = 1"):
        env.step(env.action_space.sample())
    declared = ConstraintWrapper(gym.make("Pendulum-v1"), pendulum_speed, num_constraints=3)
    with pytest.raises(ValueError, match="expected K = 3"):
        declared.reset(seed=0)
    with pytest.raises(ValueError, match="num_constraints"):
        ConstraintWrapper(gym.make("Pendulum-v1"), pendulum_speed, num_constraints=0)


def test_scalar_is_one_constraint_and_env_checkers():
    env = ConstraintWrapper(gym.make("Pendulum-v1").unwrapped, lambda obs, info: abs(obs[2]) - SPEED_LIMIT)
    _, info = env.reset(seed=0)
    assert info["constraint_values"].shape == (1,)
    gym_check_env(env, skip_render_check=True)
    sb3_check_env(env, warn=False)


def test_monitor_logs_the_cost(tmp_path):
    from stable_baselines3.common.monitor import Monitor

    from sb3_safety_layer.results import read_monitor

    env = Monitor(make_pendulum(), str(tmp_path / "m"), info_keywords=MONITOR_INFO_KEYWORDS)
    env.reset(seed=0)
    env.action_space.seed(0)
    total = 0
    for _ in range(200):
        _, _, _, truncated, info = env.step(env.action_space.sample())
        total += info["cost"]
    assert truncated
    env.close()
    assert read_monitor(tmp_path / "m.monitor.csv")["episode_cost"].tolist() == [total]


def test_pretraining_and_layer_without_random_start():
    """Pendulum-v1 knows no random_start option; the data start from its own random start."""
    data = collect_transitions(make_pendulum(), 1_000, seed=0)
    assert data.constraints.shape == (1_000, 2) and data.num_episodes == 5
    # gravity changes the speed without any action: the drift term is needed
    model, report = pretrain_safety_model(make_pendulum(), n_steps=4_000, epochs=20, seed=0, drift=True)
    assert model.num_constraints == 2 and report.min_test_r2 > 0.99
    env = SafetyLayerWrapper(make_pendulum(), model)
    env.reset(seed=0)
    _, _, _, _, info = env.step(env.action_space.sample())
    assert "safety_intervened" in info and info["constraint_values"].shape == (2,)


def test_env_that_rejects_random_start_falls_back():
    class Strict(gym.Wrapper):
        def reset(self, *, seed=None, options=None):
            if options:
                raise ValueError(f"unknown options {options}")
            return self.env.reset(seed=seed)

    with pytest.warns(UserWarning, match="default start"):
        data = collect_transitions(Strict(make_pendulum()), 500, seed=0)
    assert len(data) == 500 and data.num_episodes == 3
