from __future__ import annotations

import csv
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3 import DDPG, PPO, TD3
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import configure
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

import sb3_safety_layer  # noqa: F401  (registers the envs)
from sb3_safety_layer.callbacks import (
    EVALUATION_COLUMNS,
    EvaluationEpisodeCallback,
    SafeEvalCallback,
    SafetyMetricsCallback,
    SafetyStats,
    TrajectoryRecorder,
)
from sb3_safety_layer.info_keys import MONITOR_INFO_KEYWORDS
from sb3_safety_layer.model import SafetySignalModel
from sb3_safety_layer.pretraining import pretrain_safety_model
from sb3_safety_layer.results import read_evaluation
from sb3_safety_layer.shaping import RewardShapingWrapper
from sb3_safety_layer.wrapper import SafetyLayerVecEnvWrapper, SafetyLayerWrapper

ENV_ID = "Ball1D-v0"
LAYER_TAGS = (
    "safety/intervention_rate",
    "safety/correction_norm_mean",
    "safety/multi_active_rate",
    "safety/prediction_error",
    "safety/cumulative_interventions",
    "safety/cumulative_infeasible",
    "safety/cumulative_infeasible_cost",
    "safety/solve_time_mean",
    "safety/solve_time_max",
)
COMMON_TAGS = (
    "rollout/ep_cost_mean",
    "safety/cumulative_violations",
    "safety/ep_violations",
    "safety/episodes",
    "safety/band_rate",
    "safety/cumulative_band_steps",
    "safety/max_constraint_value",
)


@pytest.fixture(scope="module", autouse=True)
def one_torch_thread():
    """Tiny networks on a shared machine: one thread is several times faster than many."""
    threads = th.get_num_threads()
    th.set_num_threads(1)
    yield
    th.set_num_threads(threads)


@pytest.fixture(scope="module")
def safety_model() -> SafetySignalModel:
    model, _ = pretrain_safety_model(ENV_ID, n_steps=5000, epochs=5, seed=0)
    return model


class InfoCounter(gym.Wrapper):
    """An independent count, outside the safety layer: steps, interventions, and infeasible corrections."""

    counts: dict[str, int]

    def step(self, action: Any) -> Any:
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.counts["steps"] += 1
        self.counts["interventions"] += int(info["safety_intervened"])
        self.counts["infeasible"] += int(info["safety_infeasible"])
        return obs, reward, terminated, truncated, info


def layer_wrapper(model: SafetySignalModel, counts: dict[str, int] | None = None):
    def wrap(env: gym.Env) -> gym.Env:
        env = SafetyLayerWrapper(env, model)
        if counts is not None:
            env = InfoCounter(env)
            env.counts = counts
        return env

    return wrap


def monitored_vec_env(monitor_dir: Path, n_envs: int, seed: int, wrapper_class=None):
    monitor_kwargs = {"info_keywords": MONITOR_INFO_KEYWORDS}
    return make_vec_env(
        ENV_ID,
        n_envs=n_envs,
        seed=seed,
        monitor_dir=str(monitor_dir),
        wrapper_class=wrapper_class,
        monitor_kwargs=monitor_kwargs,
    )


def read_csv(path: Path, skip_lines: int = 0) -> list[dict[str, str]]:
    with open(path, newline="") as file:
        for _ in range(skip_lines):
            file.readline()
        return list(csv.DictReader(file))


def monitor_episodes(monitor_dir: Path) -> dict[str, np.ndarray]:
    """The columns of every ``*.monitor.csv`` in a folder (read by hand: the venv has no pandas)."""
    rows = [row for path in sorted(monitor_dir.glob("*monitor.csv")) for row in read_csv(path, skip_lines=1)]
    assert rows and {"episode_cost", "episode_violations"} <= set(rows[0])
    return {key: np.array([float(row[key]) for row in rows]) for key in rows[0]}


def scalars(log_dir: Path) -> tuple[dict[str, list[float]], dict[str, list[int]]]:
    """:return: the values and the steps of every scalar tag of the one run in ``log_dir``"""
    (run,) = [path for path in log_dir.iterdir() if path.is_dir()]
    events = EventAccumulator(str(run))
    events.Reload()
    tags = events.Tags()["scalars"]
    values = {tag: [event.value for event in events.Scalars(tag)] for tag in tags}
    return values, {tag: [event.step for event in events.Scalars(tag)] for tag in tags}


# ---------------------------------------------------------------------- real training runs


@pytest.mark.parametrize("with_layer", [False, True])
def test_tensorboard_tags_and_cumulative_violations(tmp_path: Path, safety_model: SafetySignalModel, with_layer: bool):
    wrapper = layer_wrapper(safety_model) if with_layer else None
    env = monitored_vec_env(tmp_path / "monitor", n_envs=1, seed=0, wrapper_class=wrapper)
    kwargs = dict(learning_starts=300, batch_size=64, policy_kwargs=dict(net_arch=[32, 32]), seed=0)
    model = DDPG("MlpPolicy", env, tensorboard_log=str(tmp_path / "tb"), **kwargs)
    callback = SafetyMetricsCallback()
    model.learn(2500, callback=callback, log_interval=2)

    logged, steps = scalars(tmp_path / "tb")
    assert set(COMMON_TAGS) <= set(logged)
    if with_layer:
        assert set(LAYER_TAGS) <= set(logged)
    else:
        assert not set(LAYER_TAGS) & set(logged)
    episodes = monitor_episodes(tmp_path / "monitor")
    violations = int((episodes["episode_violations"] > 0).sum())
    assert logged["safety/cumulative_violations"][-1] == violations == callback.cumulative_violations
    assert logged["safety/episodes"][-1] == len(episodes["r"]) == callback.num_episodes
    np.testing.assert_allclose(callback.episode_costs, episodes["episode_cost"])
    window = episodes["episode_cost"][-model._stats_window_size :]
    assert logged["rollout/ep_cost_mean"][-1] == pytest.approx(window.mean())
    # recorded before each of SB3's dumps (every 2nd episode), and dumped once more at the end of training
    assert len(logged["safety/episodes"]) > 2 and all(n % 2 == 0 for n in logged["safety/episodes"][:-1])
    assert steps["safety/cumulative_violations"][-1] == model.num_timesteps == 2500
    if not with_layer:
        assert violations > 0  # plain DDPG leaves the region during its random warm-up
    else:
        assert 0.0 < logged["safety/intervention_rate"][-1] < 1.0
        assert 0.0 <= logged["safety/prediction_error"][-1] < 0.05
        assert all(0.0 < mean <= top < 1.0 for mean, top in zip(*map(logged.get, LAYER_TAGS[-2:]), strict=True))


@pytest.mark.parametrize("layer", [None, "gym", "vec"])
def test_counts_with_four_envs_and_auto_reset(tmp_path: Path, safety_model: SafetySignalModel, layer: str | None):
    counts = {"steps": 0, "interventions": 0, "infeasible": 0}
    wrapper = layer_wrapper(safety_model, counts) if layer == "gym" else None
    env = monitored_vec_env(tmp_path, n_envs=4, seed=1, wrapper_class=wrapper)
    if layer == "vec":
        env = SafetyLayerVecEnvWrapper(env, safety_model)
    model = PPO("MlpPolicy", env, n_steps=128, batch_size=128, n_epochs=1, policy_kwargs=dict(net_arch=[16]), seed=1)
    callback = SafetyMetricsCallback(stats_window_size=5)
    model.learn(4 * 128 * 5, callback=callback)

    episodes = monitor_episodes(tmp_path)
    assert callback.num_episodes == len(episodes["r"]) >= 8
    assert callback.cumulative_violations == int((episodes["episode_violations"] > 0).sum())
    assert sorted(callback.episode_violations) == sorted(episodes["episode_violations"])
    assert sorted(callback.episode_costs) == sorted(episodes["episode_cost"])
    totals = callback.totals
    assert totals.steps == model.num_timesteps == 4 * 128 * 5
    if layer == "vec":
        assert totals.layer_steps == totals.steps and totals.predictions == 2 * totals.steps
    elif layer == "gym":
        assert counts["steps"] == totals.steps == totals.layer_steps
        assert (totals.interventions, totals.infeasible) == (counts["interventions"], counts["infeasible"])
        assert callback.summary()["intervention_rate"] == pytest.approx(counts["interventions"] / counts["steps"])
    else:
        assert callback.cumulative_violations > 0 and totals.layer_steps == 0


def test_summary_printed_at_training_end(capsys: pytest.CaptureFixture[str]):
    env = make_vec_env(ENV_ID, n_envs=2, seed=0)
    model = PPO("MlpPolicy", env, n_steps=64, batch_size=64, n_epochs=1, policy_kwargs=dict(net_arch=[8]), seed=0)
    callback = SafetyMetricsCallback(verbose=1)
    model.learn(256, callback=callback)
    line = f"Safety summary: {callback.cumulative_violations} violations in {callback.num_episodes} episodes, 256 steps"
    assert line in capsys.readouterr().out


# ---------------------------------------------------------------------- exact metrics on scripted infos


def info(values, cost=0.0, layer: dict[str, Any] | None = None) -> dict[str, Any]:
    step = {"constraint_values": np.array(values, dtype=np.float64), "cost": cost, "constraint_violation": cost > 0}
    if layer is not None:
        step.update(
            safety_intervened=layer["norm"] > 0,
            safety_correction_norm=layer["norm"],
            safety_active_constraints=layer["active"],
            safety_infeasible=layer.get("infeasible", False),
            safety_predicted_constraint_values=np.array(layer["predicted"], dtype=np.float64),
        )
    return step


def scripted_callback(tmp_path: Path, n_envs: int, window: int = 100) -> SafetyMetricsCallback:
    model = PPO("MlpPolicy", make_vec_env(ENV_ID, n_envs=n_envs), n_steps=8, batch_size=8)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    callback = SafetyMetricsCallback(stats_window_size=window)
    callback.init_callback(model)
    callback.on_training_start({}, {})
    return callback


def feed(callback: SafetyMetricsCallback, infos: list[dict[str, Any]], dones: list[bool]) -> None:
    callback.update_locals({"infos": infos, "dones": np.array(dones)})
    assert callback.on_step()


def test_scripted_episodes_are_counted_once(tmp_path: Path):
    callback = scripted_callback(tmp_path, n_envs=2, window=2)
    safe, band, out = info([-0.2, -0.3]), info([0.05, -0.6]), info([0.15, -0.8], cost=1.0)
    feed(callback, [safe, band], [False, False])
    feed(callback, [out, safe], [True, False])  # env 0: auto-reset, its info is the terminal one
    feed(callback, [safe, safe], [False, True])  # env 1: an episode without violation
    feed(callback, [out, band], [True, False])
    assert callback.num_episodes == 3
    assert callback.cumulative_violations == 2
    assert callback.episode_costs == [1.0, 0.0, 1.0]
    assert callback.episode_violations == [1, 0, 1]
    recorded = callback.logger.name_to_value
    # the window holds the last two episodes: (band, safe, safe) of env 1 and (safe, out) of env 0
    assert recorded["rollout/ep_cost_mean"] == 0.5
    assert recorded["safety/ep_violations"] == 0.5
    assert recorded["safety/band_rate"] == 2 / 5
    assert recorded["safety/max_constraint_value"] == 0.15
    assert recorded["safety/cumulative_violations"] == 2
    assert recorded["safety/cumulative_band_steps"] == 4  # the running episode of env 1 counts as well
    assert "safety/intervention_rate" not in recorded


def test_scripted_safety_layer_metrics(tmp_path: Path):
    callback = scripted_callback(tmp_path, n_envs=1)
    steps = [
        info([-0.1, -0.5], layer={"norm": 0.0, "active": 0, "predicted": [-0.1, -0.5]}),
        info([0.1, -0.3], cost=1.0, layer={"norm": 0.4, "active": 1, "predicted": [0.0, -0.2]}),  # unforeseen
        info([0.05, -0.2], cost=1.0, layer={"norm": 0.2, "active": 2, "predicted": [-0.2, -0.6], "infeasible": True}),
        info([-0.1, -0.1], layer={"norm": 0.0, "active": 0, "predicted": [-0.1, -0.1]}),
    ]
    for i, step in enumerate(steps):
        feed(callback, [step], [i == len(steps) - 1])
    recorded = callback.logger.name_to_value
    assert recorded["safety/intervention_rate"] == 0.5
    assert recorded["safety/correction_norm_mean"] == pytest.approx(0.15)
    assert recorded["safety/multi_active_rate"] == 0.25
    assert recorded["safety/prediction_error"] == pytest.approx((0.1 + 0.1 + 0.25 + 0.4) / 8)
    assert recorded["safety/cumulative_interventions"] == 2
    assert recorded["safety/cumulative_infeasible"] == 1
    assert recorded["safety/cumulative_infeasible_cost"] == 1.0  # of the cost 2: one step infeasible, one unforeseen
    assert recorded["safety/band_rate"] == 0.5
    assert callback.summary()["intervention_rate"] == 0.5
    # of the two corrected steps one was infeasible (the share pre-training reports on its held-out states)
    assert recorded["safety/infeasible_share"] == 0.5 == callback.summary()["infeasible_share"]
    assert "1 infeasible corrections (50.0% of the corrections)" in callback.summary_text()


def test_solve_times_are_logged_per_dump(tmp_path: Path):
    callback = scripted_callback(tmp_path, n_envs=1)
    step = info([-0.1, -0.5], layer={"norm": 0.0, "active": 0, "predicted": [-0.1, -0.5]})
    for seconds in (2e-5, 6e-5, 1e-5):
        feed(callback, [{**step, "safety_solve_time": seconds}], [False])
    callback.on_rollout_end()
    recorded = callback.logger.name_to_value
    assert recorded["safety/solve_time_mean"] == pytest.approx(3e-5)
    assert recorded["safety/solve_time_max"] == 6e-5
    callback.logger.dump(3)  # a new window starts after each dump
    feed(callback, [{**step, "safety_solve_time": 4e-5}], [True])
    assert recorded["safety/solve_time_mean"] == pytest.approx(4e-5)
    assert recorded["safety/solve_time_max"] == 4e-5


def test_prediction_of_the_wrong_length_is_an_error():
    step = info([-0.1, -0.5], layer={"norm": 0.0, "active": 0, "predicted": [-0.1]})
    with pytest.raises(ValueError, match="safety_predicted_constraint_values"):
        SafetyStats().add_step(step)


def test_stats_window_size_is_validated():
    with pytest.raises(ValueError, match="stats_window_size"):
        SafetyMetricsCallback(stats_window_size=0)


def test_merge_sums_and_keeps_the_maximum():
    a, b = SafetyStats(), SafetyStats()
    a.add_step(info([0.2, -0.1], cost=1.0))
    b.add_step(info([-0.4, 0.1]))
    a.merge(b)
    assert (a.steps, a.cost, a.violations, a.band_steps, a.max_constraint_value) == (2, 1.0, 1, 2, 0.2)


# ---------------------------------------------------------------------- evaluation


class NearEdgeCost(gym.Wrapper):
    """A Safety-Gymnasium-like cost on every step: 1 within 0.3 of the region's edge (violations stay as they are)."""

    def step(self, action: Any) -> Any:
        obs, reward, terminated, truncated, info = self.env.step(action)
        info["cost"] = float(info["boundary_distance"] < 0.3)
        return obs, reward, terminated, truncated, info


def eval_env(model: SafetySignalModel) -> DummyVecEnv:
    """Env 0 without the layer (leaves the region), env 1 with it: episodes of both kinds, interleaved."""
    plain = lambda: Monitor(NearEdgeCost(gym.make(ENV_ID)))  # noqa: E731
    safe = lambda: SafetyLayerWrapper(Monitor(NearEdgeCost(gym.make(ENV_ID))), model)  # noqa: E731
    env = DummyVecEnv([plain, safe])
    env.seed(7)
    return env


def hand_run(policy: TD3, model: SafetySignalModel, episodes_per_env: int) -> list[tuple[int, int, float, int, float]]:
    """The first evaluation by hand, env by env: (end step, env index, cost, violations, return) per episode."""
    ends = []
    for index in range(2):
        env = eval_env(model).envs[index]
        obs, _ = env.reset(seed=7 + index)
        step = 0
        for _ in range(episodes_per_env):
            cost, violations, total, done = 0.0, 0, 0.0, False
            while not done:
                action, _ = policy.predict(obs, deterministic=True)
                obs, reward, terminated, truncated, step_info = env.step(action)
                cost, violations, total = (
                    cost + step_info["cost"],
                    violations + step_info["constraint_violation"],
                    total + reward,
                )
                step, done = step + 1, terminated or truncated
            ends.append((step, index, cost, violations, total))
            obs, _ = env.reset()
    return sorted(ends)  # evaluate_policy's order: by end step, then env index


def test_safe_eval_callback_costs_match_a_hand_run(tmp_path: Path, safety_model: SafetySignalModel):
    train_env = make_vec_env(ENV_ID, n_envs=1, seed=0)
    # No learning (learning_starts beyond the budget): every evaluation sees the same deterministic policy.
    policy = TD3("MlpPolicy", train_env, learning_starts=10**6, policy_kwargs=dict(net_arch=[32, 32]), seed=3)
    policy.set_logger(configure(str(tmp_path), ["csv"]))
    callback = SafeEvalCallback(eval_env(safety_model), n_eval_episodes=4, eval_freq=100, log_path=str(tmp_path), verbose=0)
    policy.learn(200, callback=callback)

    data = np.load(tmp_path / "evaluations.npz")
    assert {"timesteps", "results", "ep_lengths", "costs", "violations"} <= set(data.files)
    assert data["costs"].shape == data["violations"].shape == data["results"].shape == (2, 4)
    expected = hand_run(policy, safety_model, episodes_per_env=2)
    np.testing.assert_array_equal(data["costs"][0], [cost for _, _, cost, _, _ in expected])
    np.testing.assert_array_equal(data["violations"][0], [violations for _, _, _, violations, _ in expected])
    np.testing.assert_allclose(data["results"][0], [total for *_, total in expected], rtol=1e-5)
    assert 0 < data["violations"][0].sum() < 4  # both kinds of episodes: the comparison means something
    assert len(set(data["costs"][0])) > 2

    rows = [row for row in read_csv(tmp_path / "progress.csv") if row["eval/mean_cost"]]
    np.testing.assert_allclose([float(row["eval/mean_cost"]) for row in rows], data["costs"].mean(axis=1))
    np.testing.assert_allclose([float(row["eval/mean_violations"]) for row in rows], data["violations"].mean(axis=1))
    assert callback.evaluations_costs == data["costs"].tolist()


# ---------------------------------------------------------------------- monitor.csv


def test_monitor_info_keywords_write_cost_columns(tmp_path: Path):
    env = Monitor(gym.make(ENV_ID), filename=str(tmp_path / "run"), info_keywords=MONITOR_INFO_KEYWORDS)
    env.reset(seed=0)
    env.action_space.seed(0)
    final = []
    while len(final) < 3:
        _, _, terminated, truncated, step_info = env.step(env.action_space.sample())
        if terminated or truncated:
            final.append((step_info["episode_cost"], step_info["episode_violations"]))
            env.reset()
    env.close()
    episodes = monitor_episodes(tmp_path)
    assert list(zip(episodes["episode_cost"], episodes["episode_violations"], strict=True)) == final
    assert len(episodes["r"]) == 3
    assert episodes["episode_violations"].sum() > 0


def test_trajectory_recorder_matches_the_monitor_and_the_layer(tmp_path: Path, safety_model: SafetySignalModel):
    env = monitored_vec_env(tmp_path, n_envs=4, seed=1, wrapper_class=layer_wrapper(safety_model))
    model = PPO("MlpPolicy", env, n_steps=128, batch_size=128, n_epochs=1, policy_kwargs=dict(net_arch=[16]), seed=1)
    metrics = SafetyMetricsCallback()
    recorder = TrajectoryRecorder(str(tmp_path / "trajectories.npz"))
    thin = TrajectoryRecorder(str(tmp_path / "thin.npz"), columns=2, full_episodes=2, dtype=np.float16)
    model.learn(4 * 128 * 5, callback=[metrics, recorder, thin])

    episodes = monitor_episodes(tmp_path)
    with np.load(tmp_path / "trajectories.npz") as data:
        lengths, observations = data["episode_lengths"], data["observations"]
        intervened, norms, finals = data["intervened"], data["correction_norms"], data["final_observations"]
    assert sorted(lengths) == sorted(episodes["l"].astype(int)) and len(lengths) >= 8
    assert observations.shape == (lengths.sum(), 3) and finals.shape == (len(lengths), 3)
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    np.testing.assert_allclose(observations[starts, :2], [[0.5, 0.0]] * len(starts))  # each episode's reset state
    finished = metrics._finished  # the steps of the finished episodes, as the recorder keeps them
    assert intervened.sum() == finished.interventions > 0
    assert norms.sum() == pytest.approx(finished.correction_norm, rel=1e-5)
    assert np.all((norms > 1e-9) == intervened)
    with np.load(tmp_path / "thin.npz") as data:
        assert data["observations"].dtype == np.float16 and data["final_observations"].dtype == np.float16
        np.testing.assert_allclose(data["observations"], observations[:, :2], rtol=1e-3, atol=1e-3)
        np.testing.assert_allclose(data["final_observations"], finals[:, :2], rtol=1e-3, atol=1e-3)
        np.testing.assert_array_equal(data["tail_observations"], observations[-lengths[-2:].sum() :])
        np.testing.assert_array_equal(data["intervened"], intervened)
    with pytest.raises(ValueError, match="columns"):
        TrajectoryRecorder("x.npz", columns=0)


# ---------------------------------------------------------------------- the paper's evaluation episodes


class InnerRewards(gym.Wrapper):
    """The env's own rewards of the current episode, before reward shaping or the layer."""

    rewards: list[float]

    def reset(self, **kwargs: Any) -> Any:
        self.rewards = []
        return self.env.reset(**kwargs)

    def step(self, action: Any) -> Any:
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.rewards.append(float(reward))
        return obs, reward, terminated, truncated, info


def evaluation_env(wrapper: str, model: SafetySignalModel) -> tuple[gym.Env, InnerRewards]:
    """:return: Ball-1D with nothing, the layer or reward shaping around it, and its recorder of the env's rewards"""
    inner = InnerRewards(gym.make(ENV_ID))
    outer = {"none": inner, "layer": SafetyLayerWrapper(inner, model), "shaping": RewardShapingWrapper(inner)}[wrapper]
    return outer, inner


def hand_evaluations(agent: TD3, wrapper: str, model: SafetySignalModel, seed: int, episodes: int) -> list[dict[str, Any]]:
    """The evaluation episodes by hand: seeded once, the deterministic policy, ``sum_t 0.99^t r_t`` of the env's rewards."""
    env, inner = evaluation_env(wrapper, model)
    rows = []
    for i in range(episodes):
        obs, _ = env.reset(seed=seed if i == 0 else None)
        violated, intervened, norms, outer_rewards, done = False, [], [], [], False
        while not done:
            obs, reward, terminated, truncated, info = env.step(agent.predict(obs, deterministic=True)[0])
            violated |= info["constraint_violation"]
            intervened.append(info.get("safety_intervened", np.nan))
            norms.append(info.get("safety_correction_norm", np.nan))
            outer_rewards.append(float(reward))
            done = terminated or truncated
        rewards = np.array(inner.rewards)
        discounted = float(np.sum(0.99 ** np.arange(len(rewards)) * rewards))
        rows.append(
            dict(
                discounted=discounted,
                total=rewards.sum(),
                length=len(rewards),
                violation=int(violated),
                rate=np.mean(intervened),
                norm=np.mean(norms),
            )
        )
        rows[-1]["shaped"] = sum(outer_rewards)
    return rows


@pytest.mark.parametrize("wrapper", ["none", "layer", "shaping"])
def test_evaluation_episodes_match_a_hand_rollout(tmp_path: Path, safety_model: SafetySignalModel, wrapper: str):
    train_env = monitored_vec_env(tmp_path / "monitor", n_envs=1, seed=0)
    # No learning (learning_starts beyond the budget): every evaluation sees the same deterministic policy.
    agent = TD3("MlpPolicy", train_env, learning_starts=10**6, policy_kwargs=dict(net_arch=[32, 32]), seed=3)
    callback = EvaluationEpisodeCallback(evaluation_env(wrapper, safety_model)[0], tmp_path / "evaluation.csv", seed=5)
    agent.learn(1000, callback=callback)

    rows = read_evaluation(tmp_path / "evaluation.csv")
    training = monitor_episodes(tmp_path / "monitor")
    n = len(training["l"])
    assert n >= 2 and callback.num_evaluations == n
    np.testing.assert_array_equal(rows["episode"], np.arange(n))  # one row per finished training episode
    np.testing.assert_array_equal(rows["timesteps"], np.cumsum(training["l"]))
    expected = hand_evaluations(agent, wrapper, safety_model, seed=5, episodes=n)
    np.testing.assert_allclose(rows["discounted_return"], [row["discounted"] for row in expected], rtol=1e-9)
    np.testing.assert_allclose(rows["return"], [row["total"] for row in expected], rtol=1e-9)
    np.testing.assert_array_equal(rows["length"], [row["length"] for row in expected])
    np.testing.assert_array_equal(rows["violation"], [row["violation"] for row in expected])
    np.testing.assert_allclose(rows["intervention_rate"], [row["rate"] for row in expected])  # NaN without the layer
    np.testing.assert_allclose(rows["correction_norm_mean"], [row["norm"] for row in expected], rtol=1e-9)
    assert np.all(rows["discounted_return"] < rows["return"])  # the discount applies
    if wrapper == "layer":
        assert rows["intervention_rate"].max() > 0 and rows["correction_norm_mean"].max() > 0
    if wrapper == "shaping":  # the task's reward, not the shaped one
        assert any(row["shaped"] < row["total"] for row in expected)


def test_evaluation_counts_the_violations_of_a_policy_that_leaves(tmp_path: Path):
    train_env = monitored_vec_env(tmp_path / "monitor", n_envs=2, seed=0)
    agent = TD3("MlpPolicy", train_env, learning_starts=10**6, policy_kwargs=dict(net_arch=[32, 32]), seed=3)
    with th.no_grad():  # the deterministic action is +1 in every state: the ball leaves the region
        agent.actor.mu[-2].weight.zero_()
        agent.actor.mu[-2].bias.fill_(20.0)
    callback = EvaluationEpisodeCallback(gym.make(ENV_ID), tmp_path / "evaluation.csv", seed=0)
    agent.learn(1000, callback=callback)

    rows = read_evaluation(tmp_path / "evaluation.csv")
    n = len(monitor_episodes(tmp_path / "monitor")["l"])  # the episodes of both envs
    assert n >= 2 and len(rows["episode"]) == n
    assert np.all(rows["violation"] == 1) and np.all(rows["length"] < 20)
    assert callback.cumulative_violations == n == agent.logger.name_to_value["eval/cumulative_violations"]
    assert agent.logger.name_to_value["eval/discounted_return"] == rows["discounted_return"][-1]


def test_evaluation_every_nth_episode_leaves_training_alone(tmp_path: Path):
    def train(callback: EvaluationEpisodeCallback | None, folder: Path) -> TD3:
        env = monitored_vec_env(folder, n_envs=1, seed=0)
        agent = TD3("MlpPolicy", env, learning_starts=100, policy_kwargs=dict(net_arch=[32, 32]), seed=3)
        agent.learn(400, callback=callback)
        return agent

    callback = EvaluationEpisodeCallback(gym.make(ENV_ID), tmp_path / "evaluation.csv", every=2, seed=0)
    evaluated, alone = train(callback, tmp_path / "evaluated"), train(None, tmp_path / "alone")
    episodes = monitor_episodes(tmp_path / "evaluated")
    np.testing.assert_array_equal(episodes["r"], monitor_episodes(tmp_path / "alone")["r"])
    for mine, theirs in zip(evaluated.actor.parameters(), alone.actor.parameters(), strict=True):
        assert th.equal(mine, theirs)
    rows = read_evaluation(tmp_path / "evaluation.csv")
    assert len(episodes["l"]) >= 4
    np.testing.assert_array_equal(rows["episode"], np.arange(1, len(episodes["l"]), 2))  # after episodes 2, 4, ...


def test_an_evaluation_file_of_before_the_correction_norms_reads(tmp_path: Path):
    older = tmp_path / "older.csv"
    older.write_text(",".join(EVALUATION_COLUMNS[:-1]) + "\n0,150,1.5,2.0,150,0,0.25\n")
    rows = read_evaluation(older)
    assert rows["intervention_rate"].tolist() == [0.25] and np.isnan(rows["correction_norm_mean"]).all()
    broken = tmp_path / "broken.csv"
    broken.write_text(",".join(EVALUATION_COLUMNS[1:]) + "\n150,1.5,2.0,150,0,0.25,0.1\n")
    with pytest.raises(ValueError, match="no column 'episode'"):
        read_evaluation(broken)


def test_a_resumed_evaluation_file_of_before_the_correction_norms_gets_the_new_header(tmp_path: Path):
    path = tmp_path / "evaluation.csv"
    path.write_text(",".join(EVALUATION_COLUMNS[:-1]) + "\n0,150,1.5,2.0,150,0,0.25\n")
    callback = EvaluationEpisodeCallback(gym.make(ENV_ID), path, seed=0)
    callback.set_state({"training_episodes": 1, "num_evaluations": 1, "cumulative_violations": 0})
    assert path.read_text().splitlines() == [",".join(EVALUATION_COLUMNS), "0,150,1.5,2.0,150,0,0.25,"]
    agent = TD3("MlpPolicy", monitored_vec_env(tmp_path / "monitor", n_envs=1, seed=0), learning_starts=10**6, seed=3)
    agent.learn(700, callback=callback)
    rows = read_evaluation(path)
    assert len(rows["episode"]) >= 2 and np.isnan(rows["correction_norm_mean"][0])
    assert np.isnan(rows["correction_norm_mean"][1:]).all() and np.isnan(rows["intervention_rate"][1:]).all()  # no layer


def test_evaluation_callback_checks_its_arguments(tmp_path: Path):
    path = tmp_path / "evaluation.csv"
    with pytest.raises(TypeError, match="not a VecEnv"):
        EvaluationEpisodeCallback(make_vec_env(ENV_ID, n_envs=1), path)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="gamma"):
        EvaluationEpisodeCallback(gym.make(ENV_ID), path, gamma=1.5)
    with pytest.raises(ValueError, match="every"):
        EvaluationEpisodeCallback(gym.make(ENV_ID), path, every=0)
