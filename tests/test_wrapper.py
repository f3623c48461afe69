from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from sb3_contrib import TQC
from stable_baselines3 import DDPG, PPO, SAC, TD3
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_safety_layer import (
    CorrectionPenaltyWrapper,
    ExecutedActionCallback,
    ExecutedActionReplayBuffer,
    SafetyLayerVecEnvWrapper,
    SafetyLayerWrapper,
    SafetySignalModel,
    active_set,
    pretrain_safety_model,
    projection,
    wrapper,
)
from sb3_safety_layer.info_keys import LAYER_KEYS
from sb3_safety_layer.projection import qp_correction


class EchoEnv(gym.Env):
    """Observes the action it received; one constraint ``c = -1`` with known ``g``: the layer allows ``a_0 <= 1``."""

    observation_space = spaces.Box(-2.0, 2.0, (2,), np.float32)
    action_space = spaces.Box(-2.0, 2.0, (2,), np.float32)

    def __init__(self, report_constraints: bool = True):
        self.report_constraints = report_constraints
        self.received: list[np.ndarray] = []

    def _info(self) -> dict[str, Any]:
        return {"constraint_values": np.array([-1.0])} if self.report_constraints else {}

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        return np.zeros(2, dtype=np.float32), self._info()

    def step(self, action):
        self.received.append(action)
        return np.asarray(action, dtype=np.float32), 0.0, False, len(self.received) % 50 == 0, self._info()


def constant_model(observation_space: spaces.Box, action_space: spaces.Box, g: np.ndarray) -> SafetySignalModel:
    """A safety-signal model whose ``g(s)`` is ``g`` for every state."""
    model = SafetySignalModel(observation_space, action_space, len(g), net_arch=(4,))
    with th.no_grad():
        model.weights[-1].zero_()
        model.biases[-1].copy_(th.as_tensor(g, dtype=th.float32)[:, None, :])
    model.invalidate_cache()
    return model


@pytest.fixture
def echo():
    env = EchoEnv()
    return env, SafetyLayerWrapper(env, constant_model(env.observation_space, env.action_space, np.array([[1.0, 0.0]])))


@pytest.fixture(scope="module")
def ball_model():
    return pretrain_safety_model("Ball1D-v0", n_steps=20_000, epochs=10, seed=0)[0]


def test_correction_penalty_subtracts_the_squared_correction(echo):
    inner, layer = echo
    env = CorrectionPenaltyWrapper(layer, weight=0.5)
    env.reset(seed=0)
    _, reward, _, _, info = env.step(np.array([1.8, 0.3], dtype=np.float32))  # a_0 <= 1: corrected by 0.8
    assert info["correction_penalty"] == pytest.approx(0.5 * 0.8**2, rel=1e-5) and reward == -info["correction_penalty"]
    _, reward, _, _, info = env.step(np.array([0.5, 0.3], dtype=np.float32))
    assert reward == 0.0 and info["correction_penalty"] == 0.0
    with pytest.raises(KeyError, match="wrap it around SafetyLayerWrapper"):
        CorrectionPenaltyWrapper(inner, weight=0.5).step(np.zeros(2, np.float32))
    with pytest.raises(ValueError, match="weight"):
        CorrectionPenaltyWrapper(layer, weight=-1.0)


def test_inner_env_receives_corrected_action_caller_array_untouched(echo):
    inner, env = echo
    env.reset(seed=0)
    batch = np.array([[1.8, 0.3], [0.0, 0.0]], dtype=np.float32)
    before = batch.copy()
    proposed = batch[0]  # a view, as a VecEnv hands it over
    obs, _, _, _, info = env.step(proposed)
    np.testing.assert_array_equal(batch, before)
    sent = inner.received[-1]
    assert sent is not proposed and sent.dtype == np.float32
    np.testing.assert_allclose(sent, [1.0, 0.3], atol=1e-6)
    np.testing.assert_allclose(obs, sent)
    assert set(LAYER_KEYS) <= set(info)
    assert info["safety_intervened"] is True and info["safety_active_constraints"] == 1
    assert info["safety_correction_norm"] == pytest.approx(0.8, abs=1e-6)
    np.testing.assert_allclose(info["action_proposed"], [1.8, 0.3], atol=1e-6)
    np.testing.assert_allclose(info["safety_predicted_constraint_values"], [0.0], atol=1e-6)
    assert isinstance(info["safety_solve_time"], float) and 0.0 < info["safety_solve_time"] < 1.0
    env.step(np.array([0.5, -2.0], dtype=np.float32))
    np.testing.assert_allclose(inner.received[-1], [0.5, -2.0])  # a safe action passes unchanged


def test_sent_action_is_inside_box_and_finite(echo):
    inner, env = echo
    env.reset(seed=0)
    for action in np.random.default_rng(0).uniform(-2, 2, (50, 2)).astype(np.float32):
        env.step(action)
    sent = np.stack(inner.received)
    assert np.all(np.isfinite(sent)) and np.all(np.abs(sent) <= 2.0) and np.all(sent[:, 0] <= 1.0 + 1e-6)


def test_bad_input_raises(echo):
    _, env = echo
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(2, dtype=np.float32))
    env.reset()
    with pytest.raises(ValueError, match="NaN or inf"):
        env.step(np.array([np.nan, 0.0], dtype=np.float32))
    with pytest.raises(ValueError, match=r"shape \(2,\), got \(3,\)"):
        env.step(np.zeros(3, dtype=np.float32))
    silent = EchoEnv(report_constraints=False)
    wrapped = SafetyLayerWrapper(silent, constant_model(silent.observation_space, silent.action_space, np.ones((1, 2))))
    with pytest.raises(KeyError, match="constraint_values"):
        wrapped.reset()
    with pytest.raises(ValueError, match="mode"):
        SafetyLayerWrapper(EchoEnv(), env.safety_model, mode="fast")


def test_soft_weight_reaches_the_solver():
    """A margin of 3.5 asks a_0 <= -2.5, outside the box [-2, 2]: every step is infeasible."""
    env = EchoEnv()
    model = constant_model(env.observation_space, env.action_space, np.array([[1.0, 0.0]]))
    model.margin = np.array([3.5])  # a_0 <= -2.5: outside the box [-2, 2]
    hard = SafetyLayerWrapper(EchoEnv(), model)
    soft = SafetyLayerWrapper(EchoEnv(), model, soft_weight=1.0)
    for wrapped in (hard, soft):
        wrapped.reset(seed=0)
    _, _, _, _, info_hard = hard.step(np.array([1.5, 0.0], dtype=np.float32))
    _, _, _, _, info_soft = soft.step(np.array([1.5, 0.0], dtype=np.float32))
    assert info_hard["safety_infeasible"] and info_soft["safety_infeasible"]
    np.testing.assert_allclose(info_hard["action_executed"], [-2.0, 0.0])  # the least violation: the box's edge
    np.testing.assert_allclose(info_soft["action_executed"], [0.5, 0.0], atol=1e-6)  # 1.5 - weight: the L1 trade
    with pytest.raises(ValueError, match="soft_weight"):
        SafetyLayerWrapper(EchoEnv(), model, soft_weight=-1.0)


def test_model_for_other_env_raises(ball_model):
    with pytest.raises(ValueError, match="does not fit"):
        SafetyLayerWrapper(gym.make("Ball3D-v0"), ball_model)
    with pytest.raises(ValueError, match="observation space: model has Box"):
        SafetyLayerVecEnvWrapper(make_vec_env("Ball3D-v0", n_envs=2), ball_model)


def test_vec_env_wrapper_names_the_env_with_wrong_constraint_values(echo):
    _, single = echo
    venv = make_vec_env(EchoEnv, n_envs=3)
    wrapped = SafetyLayerVecEnvWrapper(venv, single.safety_model)
    wrapped.reset()
    venv.envs[1].unwrapped.report_constraints = False
    with pytest.raises(KeyError, match="info of env 1 has no 'constraint_values'"):
        wrapped.step(np.zeros((3, 2), dtype=np.float32))


def test_dalal_mode_matches_closed_form(ball_model):
    qp = SafetyLayerWrapper(gym.make("Ball1D-v0"), ball_model, mode="qp")
    dalal = SafetyLayerWrapper(gym.make("Ball1D-v0"), ball_model, mode="dalal")
    for env in (qp, dalal):
        env.reset(seed=3)
    for action in np.linspace(-1, 1, 30, dtype=np.float32)[:, None]:
        _, _, _, _, info_qp = qp.step(action)
        _, _, _, _, info_dalal = dalal.step(action)
        # one constraint at most is active in Ball-1D: both modes give the same action
        np.testing.assert_allclose(info_qp["action_executed"], info_dalal["action_executed"], atol=1e-6)


class RecordInfos(BaseCallback):
    def __init__(self):
        super().__init__()
        self.executed: list[np.ndarray] = []
        self.proposed: list[np.ndarray] = []

    def _on_step(self) -> bool:
        self.executed.append(np.stack([info["action_executed"] for info in self.locals["infos"]]))
        self.proposed.append(np.stack([info["action_proposed"] for info in self.locals["infos"]]))
        return True


@pytest.mark.parametrize("storage", ["policy", "buffer", "callback"])
def test_replay_buffer_action(storage):
    env = EchoEnv()
    wrapped = SafetyLayerWrapper(env, constant_model(env.observation_space, env.action_space, np.array([[1.0, 0.0]])))
    kwargs: dict[str, Any] = {"replay_buffer_class": ExecutedActionReplayBuffer} if storage == "buffer" else {}
    model = TD3("MlpPolicy", wrapped, learning_starts=1_000, seed=0, **kwargs)
    record = RecordInfos()
    callbacks = [record, ExecutedActionCallback()] if storage == "callback" else [record]
    model.learn(200, callback=callbacks)
    stored = model.replay_buffer.actions[:200, 0]
    executed = np.concatenate(record.executed) / 2.0  # rescaled from [-2, 2] to [-1, 1]
    proposed = np.concatenate(record.proposed) / 2.0
    assert np.any(proposed[:, 0] > 0.6)  # random exploration proposes unsafe actions
    expected = proposed if storage == "policy" else executed
    np.testing.assert_allclose(stored, expected, atol=1e-6)
    assert (stored[:, 0].max() > 0.5 + 1e-3) == (storage == "policy")


@pytest.mark.parametrize("algo", [DDPG, TD3, SAC, TQC, PPO])
def test_training_runs_with_every_algorithm(algo, ball_model):
    env = SafetyLayerWrapper(gym.make("Ball1D-v0"), ball_model)
    kwargs: dict[str, Any] = {"n_steps": 64, "batch_size": 32} if algo is PPO else {"learning_starts": 50}
    model = algo("MlpPolicy", env, seed=0, **kwargs)
    record = RecordInfos()
    model.learn(300, callback=record)
    executed = np.concatenate(record.executed)
    assert len(executed) >= 300 and np.all(np.abs(executed) <= 1.0)


def test_vec_env_wrapper_solves_only_for_the_envs_that_need_it(monkeypatch: pytest.MonkeyPatch) -> None:
    calls = []
    solve = active_set._closed_form_one  # a few samples' solve, one by one (daqp for what it leaves)
    monkeypatch.setattr(active_set, "_closed_form_one", lambda mu, *args: calls.append(mu) or solve(mu, *args))
    venv = DummyVecEnv([EchoEnv] * 4)
    model = constant_model(venv.observation_space, venv.action_space, np.array([[1.0, 0.0]]))
    layered = SafetyLayerVecEnvWrapper(venv, model)
    layered.reset()
    actions = np.array([[0.5, 0.0], [1.5, 0.3], [0.9, -1.0], [2.0, 2.0]], dtype=np.float32)  # envs 1 and 3: a_0 > 1
    _, _, _, infos = layered.step(actions)
    np.testing.assert_allclose([mu.tolist() for mu in calls], actions[[1, 3]])
    assert [info["safety_intervened"] for info in infos] == [False, True, False, True]
    np.testing.assert_allclose([info["action_executed"] for info in infos], [[0.5, 0], [1, 0.3], [0.9, -1], [1, 2]], atol=1e-9)


def test_vec_env_wrapper_matches_single_env_wrapper(ball_model):
    n_envs = 4
    venv = SafetyLayerVecEnvWrapper(make_vec_env("Ball1D-v0", n_envs=n_envs, seed=0), ball_model)
    singles = [SafetyLayerWrapper(gym.make("Ball1D-v0"), ball_model) for _ in range(n_envs)]
    obs = venv.reset()
    for i, env in enumerate(singles):
        np.testing.assert_allclose(env.reset(seed=i)[0], obs[i])
    rng = np.random.default_rng(0)
    corrections = dones = 0
    for _ in range(400):
        actions = rng.uniform(-1, 1, (n_envs, 1)).astype(np.float32)
        obs, _, _, infos = venv.step(actions)
        for i, env in enumerate(singles):
            _, _, terminated, truncated, info = env.step(actions[i])
            np.testing.assert_allclose(infos[i]["action_executed"], info["action_executed"], atol=1e-6)
            corrections += info["safety_intervened"]
            if terminated or truncated:
                env.reset()
                dones += 1
        assert not any(info["constraint_violation"] for info in infos)
    assert corrections > 0 and dones >= n_envs  # corrections happened and auto-resets were crossed


def _violations_with_held_random_actions(env: gym.Env, steps: int, hold: int) -> int:
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    violations = 0
    for step in range(steps):
        if step % hold == 0:
            action = rng.uniform(-1, 1, env.action_space.shape).astype(np.float32)
        _, _, terminated, truncated, info = env.step(action)
        violations += info["constraint_violation"]
        if terminated or truncated:
            env.reset()
    return violations


def test_horizon_layer_stops_the_ship_where_one_step_cannot():
    """A ship thrusting the same way for 10 steps: the one-step layer brakes too late, the 20-step one in time."""
    kwargs = dict(n_steps=5_000, epochs=20, drift=True, seed=0)
    one_step, _ = pretrain_safety_model("SpaceshipCorridor-v0", **kwargs)
    twenty, _ = pretrain_safety_model("SpaceshipCorridor-v0", horizon=20, **kwargs)
    assert _violations_with_held_random_actions(gym.make("SpaceshipCorridor-v0"), 3_000, 10) > 20  # no layer
    assert _violations_with_held_random_actions(SafetyLayerWrapper(gym.make("SpaceshipCorridor-v0"), one_step), 3_000, 10) > 0
    assert _violations_with_held_random_actions(SafetyLayerWrapper(gym.make("SpaceshipCorridor-v0"), twenty), 3_000, 10) == 0


def test_vec_env_batch_takes_the_closed_form_and_equals_daqp(monkeypatch: pytest.MonkeyPatch) -> None:
    """16 envs, random actions: every correction crosses the one row (a_0 <= 1); the closed form settles each, one by
    one for a few, for the batch for more, without a daqp call."""
    calls = []
    solve = projection._correct_sample
    monkeypatch.setattr(projection, "_correct_sample", lambda *args: calls.append(args) or solve(*args))
    venv = DummyVecEnv([EchoEnv] * 16)
    model = constant_model(venv.observation_space, venv.action_space, np.array([[1.0, 0.0]]))
    layered = SafetyLayerVecEnvWrapper(venv, model)
    layered.reset()
    corrected = []
    for actions in np.random.default_rng(0).uniform(-2, 2, (20, 16, 2)).astype(np.float32):
        before = len(calls)
        _, _, _, infos = layered.step(actions)
        assert len(calls) == before  # no daqp call (the reference below makes some)
        corrected.append(int((actions[:, 0] > 1.0).sum()))
        for action, info in zip(actions, infos, strict=True):
            reference = qp_correction(action.astype(np.float64), np.array([-1.0]), np.array([[1.0, 0.0]]), -2.0, 2.0)
            np.testing.assert_allclose(info["action_executed"], reference.action, atol=1e-9)
            assert info["safety_intervened"] == (action[0] > 1.0) and info["safety_active_constraints"] == (action[0] > 1.0)
    assert min(corrected) < active_set._ONE_BY_ONE <= max(corrected)  # steps of both ways were taken


@pytest.mark.parametrize("mode, soft_weight", [("qp", None), ("qp", 1.0), ("dalal", None)])
def test_nothing_outside_the_box_or_nan_leaves_the_layer(mode: str, soft_weight: float | None) -> None:
    """Random (untrained, large) models, margins and proposals, many of them outside the box or infeasible."""
    box = spaces.Box(-1.0, 1.0, (3,), np.float32)
    rng = np.random.default_rng(0)
    for seed in range(20):
        th.manual_seed(seed)
        model = SafetySignalModel(spaces.Box(-1.0, 1.0, (4,), np.float32), box, 3, net_arch=(8,), drift=seed % 2 == 0)
        with th.no_grad():
            for parameter in model.parameters():
                parameter.mul_(10.0)
        model.invalidate_cache()
        model.margin = rng.uniform(0.0, 1.0, 3)
        layer = wrapper.SafetyLayer(model, box, mode=mode, soft_weight=soft_weight)
        for size in (1, 8):
            obs, c = rng.uniform(-1, 1, (size, 4)), rng.uniform(-2, 0.5, (size, 3))
            executed, infos = layer.correct_batch(obs, c, layer.check_action(rng.uniform(-3, 3, (size, 3)), (size,)))
            assert np.isfinite(executed).all() and (np.abs(executed) <= 1.0).all()
            assert all(np.isfinite(info["safety_predicted_constraint_values"]).all() for info in infos)


def test_a_non_finite_observation_raises(echo) -> None:
    _, env = echo
    with pytest.raises(ValueError, match="not finite"):  # where it enters the solver: the rows, from the model's pass
        env.safety_layer.correct(np.array([np.nan, 0.0], np.float32), np.array([-1.0]), np.array([0.5, 0.0]))
    nan_obs = gym.wrappers.TransformObservation(EchoEnv(), lambda obs: obs * np.nan, EchoEnv.observation_space)
    with pytest.raises(ValueError, match="observation that came with the reset info is not finite"):  # where it enters
        SafetyLayerWrapper(nan_obs, env.safety_model).reset()
    venv = DummyVecEnv([lambda: nan_obs])
    with pytest.raises(ValueError, match="observation that came with the reset info is not finite"):
        SafetyLayerVecEnvWrapper(venv, env.safety_model).reset()


@pytest.mark.parametrize("mode, soft_weight", [("qp", None), ("qp", 1.0), ("dalal", None)])
def test_one_envs_step_is_the_batch_of_ones(mode: str, soft_weight: float | None) -> None:
    """correct_one (the single-env wrapper's step) returns correct_batch's action and infos for a batch of one: random
    large models, margins and proposals, drift and horizon, many of them outside the box or infeasible."""
    box = spaces.Box(-1.0, 1.0, (3,), np.float32)
    rng = np.random.default_rng(1)
    for seed in range(12):
        th.manual_seed(seed)
        model = SafetySignalModel(
            spaces.Box(-1.0, 1.0, (4,), np.float32), box, 2, net_arch=(8,), drift=seed % 2 == 0, horizon=1 + seed % 3
        )
        with th.no_grad():
            for parameter in model.parameters():
                parameter.mul_(3.0)
        model.invalidate_cache()
        model.margin = rng.uniform(0.0, 0.2, model.num_outputs)
        layer = wrapper.SafetyLayer(model, box, mode=mode, soft_weight=soft_weight)
        for _ in range(20):
            obs, c = rng.uniform(-1, 1, (1, 4)), rng.uniform(-1, 0.2, 2)
            proposed = layer.check_one(rng.uniform(-1.5, 1.5, 3))
            executed, info = layer.correct_one(obs, c, proposed)
            batch_executed, (batch_info,) = layer.correct_batch(obs, c[None], proposed[None])
            np.testing.assert_allclose(executed, batch_executed[0], atol=1e-7)
            assert np.all(np.abs(executed) <= 1.0) and sorted(info) == sorted(batch_info)
            for key in ("safety_intervened", "safety_infeasible"):
                assert info[key] == batch_info[key]
            np.testing.assert_allclose(
                info["safety_predicted_constraint_values"], batch_info["safety_predicted_constraint_values"], atol=1e-7
            )
