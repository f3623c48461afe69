"""
What pre-training tells a user of their own constraint: the model's form chosen by the data, the share of the layer's
corrections that no action could make (and the same share logged in training), and the warnings naming the fix.
"""

import dataclasses
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from stable_baselines3 import SAC

from sb3_safety_layer import ConstraintWrapper, SafetyLayerWrapper, SafetyMetricsCallback, pretrain_safety_model
from sb3_safety_layer.feasibility import INFEASIBLE_WARNING, MIN_CORRECTIONS, Feasibility, check_feasibility
from sb3_safety_layer.pretraining import R2_WARNING, PretrainReport, pretrain_warnings

SPEED_LIMIT = 4.0  # Pendulum-v1's angular speed obs[2]; gravity accelerates it by up to 15 rad/s², the motor by 6
BUDGET = dict(n_steps=4_000, epochs=20, seed=0)


def speed(obs, info):
    return obs[2] - SPEED_LIMIT


def pendulum(max_torque: float | None = None) -> gym.Env:
    """Pendulum-v1 with the speed limit of issue 21; a larger ``max_torque`` widens the action box (2 by default)."""
    env = gym.make("Pendulum-v1")
    if max_torque is not None:
        env.unwrapped.max_torque = max_torque
        env.unwrapped.action_space = spaces.Box(-max_torque, max_torque, (1,), np.float32)
    return ConstraintWrapper(env, speed)


def pretrain(env: gym.Env, **kwargs):
    """:return: the model, the report and the messages of the warnings pre-training gave"""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        model, report = pretrain_safety_model(env, **{**BUDGET, **kwargs})
    return model, report, [str(warning.message) for warning in caught]


@pytest.fixture(scope="module")
def pendulum_fit():
    return pretrain(pendulum())


def test_the_data_choose_the_drift_term_where_the_constraint_needs_it(pendulum_fit):
    model, report, _ = pendulum_fit
    # gravity changes the speed whatever the action: the paper's model explains little of it
    assert min(report.no_drift_test_r2) < 0.5
    assert model.drift and report.drift and report.min_test_r2 >= R2_WARNING
    assert model.predict(np.array([0.0, 1.0, 0.0], dtype=np.float32))[1][0] > 0.1  # pendulum at 90°: it falls
    assert "drift=True, chosen by the data" in str(report)


def test_a_low_r2_warns_and_names_the_fix():
    model, report, messages = pretrain(pendulum(), drift=False)
    assert not model.drift and report.min_test_r2 < R2_WARNING
    (low,) = [message for message in messages if message.startswith("held-out R2 below")]
    assert "constraint 0" in low and "drift=True" in low and "--drift" in low and "\n" not in low
    assert low in report.warnings


def test_a_high_infeasible_share_warns_and_says_what_to_do(pendulum_fit):
    _, report, messages = pendulum_fit
    (one_step,) = report.feasibility
    assert one_step.steps == 1 and one_step.corrected > 20 and report.infeasible_share > 0.3
    (message,) = [message for message in messages if "cannot always keep" in message]
    for remedy in ("a limit inside the true one", "horizon", "a larger action box", "safety_infeasible"):
        assert remedy in message
    assert "no action in the box kept the linearised constraints" in str(report)


def test_too_few_corrections_tell_no_share():
    quiet = Feasibility(steps=1, env_steps=1000, corrected=MIN_CORRECTIONS - 1, infeasible=MIN_CORRECTIONS - 1)
    assert quiet.share == 1.0 and quiet.too_few and "too few to tell" in str(quiet)
    report = PretrainReport(None, True, 1, 1, 1, [0.0], [0.0], [1.0], [1.0], feasibility=[quiet])
    assert pretrain_warnings(report) == []  # one correction in a thousand steps is no reason to warn
    report.feasibility = [dataclasses.replace(quiet, corrected=MIN_CORRECTIONS, infeasible=MIN_CORRECTIONS)]
    assert "cannot always keep" in pretrain_warnings(report)[0]


def test_a_larger_action_box_keeps_the_constraint():
    # a motor of 8 instead of 2 (3 * 8 = 24 rad/s² against gravity's 15 at most): the layer can always brake
    model, report, messages = pretrain(pendulum(max_torque=8.0))
    assert model.drift and report.feasibility[0].corrected > 20
    assert report.infeasible_share < INFEASIBLE_WARNING
    assert not [message for message in messages if "cannot always keep" in message]


def test_the_horizon_in_use_is_checked_beside_one_step():
    model, report, _ = pretrain(gym.make("SpaceshipCorridor-v0"), n_steps=3_000, drift=True, horizon=5)
    one_step, horizon = report.feasibility
    assert (one_step.steps, horizon.steps) == (1, 5)
    # thrust moves a ship by 0.01 a step: one step ahead the layer notices a wall too late, five steps ahead less so
    assert horizon.share < one_step.share
    with pytest.raises(ValueError, match=r"steps must lie in 1\.\.5"):
        check_feasibility(model, gym.make("SpaceshipCorridor-v0"), 10, steps=6)


def test_training_logs_the_same_share(pendulum_fit, tmp_path):
    model, _, _ = pendulum_fit

    class Count(gym.Wrapper):  # an independent count from the layer's infos
        corrected = infeasible = 0

        def step(self, action):
            obs, reward, terminated, truncated, info = self.env.step(action)
            Count.corrected += info["safety_intervened"] or info["safety_infeasible"]
            Count.infeasible += info["safety_infeasible"]
            return obs, reward, terminated, truncated, info

    env = Count(SafetyLayerWrapper(pendulum(), model))
    agent = SAC("MlpPolicy", env, learning_starts=400, seed=0, policy_kwargs=dict(net_arch=[16]))
    metrics = SafetyMetricsCallback(dump_on_training_end=False)  # the last values stay in the logger
    agent.learn(400, callback=metrics)  # two episodes of random actions through the layer
    share = metrics.summary()["infeasible_share"]
    assert Count.corrected > 10 and share == Count.infeasible / Count.corrected and share > 0.3
    assert agent.logger.name_to_value["safety/infeasible_share"] == pytest.approx(share)
