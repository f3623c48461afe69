import copy
import csv
import pickle

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3 import SAC, TD3
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import configure
from stable_baselines3.common.vec_env import SubprocVecEnv

from sb3_safety_layer import SafetyLayerWrapper, SafetySignalModel, collect_transitions, pretrain_safety_model
from sb3_safety_layer.callbacks import SafetyModelRefitCallback, TransitionWindow, find_safety_models
from sb3_safety_layer.pretraining import evaluate_fit


def wrong_model():
    """A Ball-1D model with every g_i pointing the wrong way: the layer pushes the ball towards the walls."""
    model, report = pretrain_safety_model("Ball1D-v0", n_steps=10_000, epochs=20, seed=0)
    assert report.min_test_r2 > 0.99
    with th.no_grad():
        model.weights[-1].neg_()
        model.biases[-1].neg_()
    model.invalidate_cache()
    return model


@pytest.fixture(scope="module")
def ball1d():
    return pretrain_safety_model("Ball1D-v0", seed=0)  # the default budget: an exact model


def fresh_r2(model):
    return min(evaluate_fit(model, collect_transitions("Ball1D-v0", 2_000, seed=11))[1])


@pytest.mark.parametrize("algo", [SAC, TD3])
def test_refit_repairs_a_wrong_model_during_training(algo, tmp_path):
    model = wrong_model()
    assert fresh_r2(model) < -1.0
    env = SafetyLayerWrapper(gym.make("Ball1D-v0"), model)
    agent = algo("MlpPolicy", env, learning_starts=200, policy_kwargs={"net_arch": [32, 32]}, seed=0)
    agent.set_logger(configure(str(tmp_path), ["csv"]))
    callback = SafetyModelRefitCallback(refit_freq=600, min_samples=500, epochs=20, learning_rate=3e-3)
    agent.learn(1_800, callback=callback)
    assert callback.models == [model] and env.safety_model is model  # the layer holds the refitted object
    assert len(callback.history) == 3
    first, last = callback.history[0], callback.history[-1]
    assert first["safety/model_r2_before"] < -1.0 and last["safety/model_r2"] > 0.99
    assert fresh_r2(model) > 0.99  # on random-action data the agent never saw, too
    assert 0.0 <= last["safety/margin"] < 0.01  # the repaired model is nearly exact again
    with open(tmp_path / "progress.csv", newline="") as file:
        rows = [row for row in csv.DictReader(file) if row.get("safety/model_r2")]
    logged = {round(float(row["safety/model_r2"]), 6) for row in rows}  # SB3 dumps every 4 episodes: some refits
    assert logged and logged <= {round(record["safety/model_r2"], 6) for record in callback.history}
    assert all(row["safety/margin"] != "" for row in rows)


def test_refit_checks_its_setup(tmp_path):
    with pytest.raises(ValueError, match="refit_freq"):
        SafetyModelRefitCallback(refit_freq=0)
    with pytest.raises(ValueError, match="test_fraction"):
        SafetyModelRefitCallback(test_fraction=1.0)
    with pytest.raises(ValueError, match="min_samples >= 495"):
        SafetyModelRefitCallback(min_samples=300)
    plain = TD3("MlpPolicy", gym.make("Ball1D-v0"), learning_starts=10, seed=0)
    with pytest.raises(ValueError, match="no SafetyLayerWrapper"):
        plain.learn(20, callback=SafetyModelRefitCallback())


def test_refit_refuses_layers_in_other_processes():
    model = wrong_model()
    venv = make_vec_env(
        "Ball1D-v0",
        n_envs=2,
        vec_env_cls=SubprocVecEnv,
        wrapper_class=SafetyLayerWrapper,
        wrapper_kwargs={"safety_model": model},
    )
    try:
        with pytest.raises(TypeError, match="SubprocVecEnv"):
            find_safety_models(venv)
    finally:
        venv.close()


def test_several_models_get_the_same_refit(tmp_path):
    """safety_model="auto" gives each env its own model object (loaded from the cache): all get the refit."""
    kwargs = {"safety_model": "auto", "cache_dir": tmp_path, "pretrain_kwargs": {"n_steps": 2_000, "epochs": 2}}
    venv = make_vec_env("Ball1D-v0", n_envs=2, wrapper_class=SafetyLayerWrapper, wrapper_kwargs=kwargs)
    models = find_safety_models(venv)
    assert len(models) == 2
    agent = TD3("MlpPolicy", venv, learning_starts=100, policy_kwargs={"net_arch": [16]}, seed=0)
    callback = SafetyModelRefitCallback(refit_freq=500, min_samples=500, epochs=2)
    agent.learn(500, callback=callback)
    assert len(callback.history) == 1
    fitted = callback.models[0].state_dict().values()
    for other in callback.models[1:]:
        assert all(th.equal(a, b) for a, b in zip(other.state_dict().values(), fitted, strict=True))
        np.testing.assert_array_equal(other.margin, callback.models[0].margin)


def test_records_the_observations_the_layer_saw_under_vec_normalize(tmp_path):
    """VecNormalize hands the agent normalised observations; the layer, and so the refit, sees the original ones."""
    from stable_baselines3.common.vec_env import VecNormalize

    kwargs = {"safety_model": "auto", "cache_dir": tmp_path, "pretrain_kwargs": {"n_steps": 2_000, "epochs": 2}}
    venv = VecNormalize(make_vec_env("Ball1D-v0", n_envs=2, wrapper_class=SafetyLayerWrapper, wrapper_kwargs=kwargs))
    agent = TD3("MlpPolicy", venv, learning_starts=50, policy_kwargs={"net_arch": [16]}, seed=0)
    callback = SafetyModelRefitCallback(refit_freq=10_000)
    agent.learn(400, callback=callback)
    data = callback.recent_transitions()
    assert len(data) == 400 and data.constraints.shape == (400, 2)
    position = data.observations[:, 0]
    assert 0.0 <= position.min() and position.max() <= 1.0  # the ball's position, not its normalised value
    # consecutive transitions of one env chain: c(s') of one step is c(s) of that env's next one, within episodes
    np.testing.assert_allclose(data.next_constraints[:-2:2, :2], data.constraints[2::2], atol=1e-12)


class GainShift(gym.ActionWrapper):
    """The env's response to the action grows by ``gain`` from step ``at`` on: dynamics the model did not see."""

    def __init__(self, env, at, gain=1.5):
        super().__init__(env)
        self.at, self.gain, self.steps = at, gain, 0

    def action(self, action):
        self.steps += 1
        return action * self.gain if self.steps > self.at else action


@pytest.mark.parametrize("shift_at", [1_200, None])
def test_a_refit_follows_a_shift_of_the_dynamics_and_not_a_stationary_stream(ball1d, shift_at, tmp_path):
    model = copy.deepcopy(ball1d[0])  # the refit changes it
    inner = gym.make("Ball1D-v0")
    env = SafetyLayerWrapper(GainShift(inner, shift_at) if shift_at else inner, model)
    agent = TD3("MlpPolicy", env, learning_starts=10_000, seed=0)  # random actions only: no gradient step
    agent.set_logger(configure(str(tmp_path), ["csv"]))
    callback = SafetyModelRefitCallback(refit_freq=100_000, min_samples=500, epochs=2, trigger_alpha=1e-4, min_refit_gap=200)
    agent.learn(2_400, callback=callback)
    if shift_at is None:
        assert callback.history == []  # the margin covers what the model sees: no refit
        assert callback.trigger is not None and callback.trigger.exceedance < 0.02
        return
    assert callback.history and callback.history[0]["safety/refit_triggered"] == 1.0
    assert shift_at < callback.history[0]["timesteps"] <= shift_at + 300  # within a few hundred steps of the shift
    assert callback.history[0]["safety/refit_seconds"] > 0


class ContactForce(gym.ObservationWrapper):
    """Ball-1D's observation and one more input: 0 while ``moving`` is False (a body that random actions never bring to
    touch), then large and unrelated to the constraints (its contact force)."""

    def __init__(self, env, moving):
        super().__init__(env)
        box = env.observation_space
        self.observation_space = gym.spaces.Box(np.append(box.low, -np.inf), np.append(box.high, np.inf), dtype=box.dtype)
        self.moving, self.rng = moving, np.random.default_rng(0)

    def observation(self, observation):
        force = 100.0 * self.rng.standard_normal() if self.moving else 0.0
        return np.append(observation, force).astype(self.observation_space.dtype)


def test_an_input_constant_in_pretraining_is_ignored_until_a_refit_rescales_it(tmp_path):
    model, report = pretrain_safety_model(ContactForce(gym.make("Ball1D-v0"), moving=False), n_steps=10_000, seed=0)
    assert report.min_test_r2 > 0.99 and model.obs_std[-1] == 1.0
    moving = collect_transitions(ContactForce(gym.make("Ball1D-v0"), moving=True), 2_000, seed=11)
    assert min(evaluate_fit(model, moving)[1]) > 0.99  # not divided by a std of ~0: the new input changes nothing
    env = SafetyLayerWrapper(ContactForce(gym.make("Ball1D-v0"), moving=True), model)
    agent = TD3("MlpPolicy", env, learning_starts=10_000, seed=0)  # random actions only
    agent.set_logger(configure(str(tmp_path), ["csv"]))
    callback = SafetyModelRefitCallback(refit_freq=1_000, min_samples=500, epochs=5, trigger_alpha=None)
    agent.learn(2_000, callback=callback)
    assert [record["safety/refit_rescaled"] for record in callback.history] == [1.0, 0.0]  # once, by its spread
    assert 50.0 < model.obs_std[-1] < 200.0
    # fine-tuned on inputs of unit scale it stays exact: not rescaled, the force enters at ~100 and the refits end at
    # R² 0.9985 / 0.9989 with margins of 0.007 / 0.006
    assert min(record["safety/model_r2"] for record in callback.history) > 0.9995
    assert callback.history[-1]["safety/margin"] < 0.003


def test_restandardise_rescales_only_the_inputs_moved_far():
    box = gym.spaces.Box(-np.inf, np.inf, (3,))
    model = SafetySignalModel(box, gym.spaces.Box(-1.0, 1.0, (1,)), num_constraints=1)
    with th.no_grad():
        model.obs_std.copy_(th.tensor([1.0, 1e-3, 1.0]))
    obs = np.random.default_rng(0).normal(size=(1_000, 3)) * [9.0, 1.0, 11.0]  # 9 and 11 stds, and 1000
    g_before, _ = model.predict(obs[:1])
    assert model.restandardise(obs) == 2
    np.testing.assert_allclose(model.obs_std.numpy(), [1.0, 1.0, 11.0], rtol=0.06)
    assert not np.allclose(model.predict(obs[:1])[0], g_before)  # the cached numpy weights follow


def test_a_resumed_refit_goes_on_with_the_refitted_model_its_transitions_and_its_period():
    model = wrong_model()
    agent = TD3("MlpPolicy", SafetyLayerWrapper(gym.make("Ball1D-v0"), model), learning_starts=10_000, seed=0)
    settings = dict(refit_freq=600, min_samples=500, epochs=20, learning_rate=3e-3)
    callback = SafetyModelRefitCallback(**settings)
    agent.learn(900, callback=callback)  # one refit, at step 600
    state = pickle.loads(pickle.dumps(callback.get_state()))  # as a checkpoint keeps it
    # the resumed run: the pre-trained model again, a new agent
    fresh = wrong_model()
    agent = TD3("MlpPolicy", SafetyLayerWrapper(gym.make("Ball1D-v0"), fresh), learning_starts=10_000, seed=1)
    resumed = SafetyModelRefitCallback(**settings)
    resumed.set_state(state)
    agent.learn(10, callback=resumed)
    data = collect_transitions("Ball1D-v0", 1_000, seed=11)
    assert evaluate_fit(fresh, data)[1] == pytest.approx(evaluate_fit(model, data)[1])  # the refitted weights
    assert np.array_equal(fresh.margin, model.margin)
    assert len(resumed.history) == 1 and len(resumed.recent_transitions()) == 910
    agent.learn(300, callback=resumed, reset_num_timesteps=False)
    # the period goes on from the 300 steps since the first refit: the second comes 290 steps later, on 1200
    assert len(resumed.history) == 2 and resumed.history[1]["safety/refit_samples"] == 1_200


def test_the_window_keeps_the_newest_transitions_oldest_first():
    rng = np.random.default_rng(0)
    rows = [(rng.normal(size=3).astype(np.float32), rng.normal(size=(1, 2)), rng.normal(size=2)) for _ in range(17)]
    window = TransitionWindow(5)
    for count, row in enumerate(rows, start=1):
        window.append(*row)
        kept = rows[max(0, count - 5) : count]
        for column, expected in zip(window.columns(), zip(*kept, strict=True), strict=True):
            np.testing.assert_array_equal(column, np.stack(expected))
            assert column.dtype == expected[0].dtype
    assert len(window) == 5
    again = TransitionWindow(3)
    again.load(window.columns())  # the newest 3 of the 5, and it goes on from there
    again.append(*rows[0])
    expected = [np.stack(column) for column in zip(*rows[-2:], rows[0], strict=True)]
    for column, want in zip(again.columns(), expected, strict=True):
        np.testing.assert_array_equal(column, want)


def test_a_refit_reads_a_checkpoint_of_one_tuple_per_transition():
    """The window's state before 2026-12-25 was a list of tuples; a checkpoint of then still resumes."""
    callback = SafetyModelRefitCallback()
    rows = [(np.full(3, i, np.float32), np.full(1, i, np.float32), np.full(2, i), np.full(2, i + 1.0)) for i in range(4)]
    state = {"window": rows, "history": [], "since_refit": 0, "triggered": False, "trigger": None, "model": None}
    callback.set_state(state)
    columns = callback._window.columns()
    np.testing.assert_array_equal(columns[0][:, 0], [0, 1, 2, 3])
    np.testing.assert_array_equal(columns[3][:, 0], [1, 2, 3, 4])
    with pytest.raises(ValueError, match="no transitions kept yet"):
        SafetyModelRefitCallback().recent_transitions()
