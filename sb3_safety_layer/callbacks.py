"""
Violation counting and safety metrics in SB3's logging scheme (TensorBoard, stdout and CSV alike). Dalal et al. 2018
(Sec. 6, Fig. 3) report the cumulative number of constraint violations during training: the number of episodes
that left the feasible region.

The callbacks know the env only through its ``info`` keys (``cost``, ``constraint_violation``,
``constraint_values``) and the safety layer only through the keys it adds (``safety_intervened``,
``safety_correction_norm``, ``safety_active_constraints``, ``safety_infeasible``,
``safety_predicted_constraint_values``, ``safety_solve_time``); without the layer they still count costs and violations.

The paper's evaluation protocol (Sec. 7.4, Fig. 6: one deterministic episode after each training episode, discounted
returns) is :class:`EvaluationEpisodeCallback`.

To get the cost columns into ``monitor.csv`` as well, build the Monitor with
``Monitor(env, info_keywords=MONITOR_INFO_KEYWORDS)`` (``make_vec_env(..., monitor_kwargs={"info_keywords":
MONITOR_INFO_KEYWORDS})``).

The online refit of the safety-signal model on the agent's own transitions (beyond the paper) is
:class:`SafetyModelRefitCallback`; its margins are calibrated as in :mod:`sb3_safety_layer.calibration`.
"""

from __future__ import annotations

import csv
import dataclasses
import math
import time
from collections import deque
from collections.abc import Iterable
from operator import sub
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback, EvalCallback
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, VecEnvWrapper

from sb3_safety_layer.calibration import MARGIN_LEVEL, TRIGGER_ALPHA, MarginTrigger, calibrate_margin, check_level
from sb3_safety_layer.data import Transitions
from sb3_safety_layer.info_keys import (
    ACTION_EXECUTED,
    CONSTRAINT_VALUES,
    CONSTRAINT_VIOLATION,
    CORRECTION_PENALTY,
    COST,
    SAFETY_ACTIVE_CONSTRAINTS,
    SAFETY_CORRECTION_NORM,
    SAFETY_INFEASIBLE,
    SAFETY_INTERVENED,
    SAFETY_PREDICTED_CONSTRAINT_VALUES,
    SAFETY_SOLVE_TIME,
    SHAPING_PENALTY,
)
from sb3_safety_layer.infos import constraint_values
from sb3_safety_layer.model import SafetySignalModel
from sb3_safety_layer.pretraining import evaluate_fit, train_safety_model

SOLVE_TIME_MEAN, SOLVE_TIME_MAX = "safety/solve_time_mean", "safety/solve_time_max"


@dataclasses.dataclass(slots=True)
class SafetyStats:
    """
    Sums of the safety signals of the steps of one episode (or of several, see :meth:`merge`).

    Counted from every step's ``info``: ``steps``, ``cost`` (sum of ``cost``), ``violations`` (steps with
    ``constraint_violation``, or, without that key, a positive cost), ``band_steps`` (steps ending with some
    ``c_i > 0``, inside the safety band) and ``max_constraint_value``. Counted only on steps of the safety layer
    (``layer_steps``): ``interventions``, ``correction_norm`` (sum), ``multi_active_steps`` (>= 2 active
    constraints), ``corrected`` (steps whose action the layer had to correct: changed or infeasible),
    ``infeasible``, ``infeasible_cost`` (the cost of the infeasible steps: what the layer could not
    prevent with one action, as opposed to what its model did not foresee), and ``prediction_error``: the sum of
    ``|c_i(s') - predicted_i|`` over the
    ``predictions`` compared values, where ``predicted`` is ``safety_predicted_constraint_values`` of the same info
    (the layer's prediction of the constraint values that this step's ``constraint_values`` report).
    """

    steps: int = 0
    cost: float = 0.0
    violations: int = 0
    band_steps: int = 0
    max_constraint_value: float = -math.inf
    layer_steps: int = 0
    interventions: int = 0
    correction_norm: float = 0.0
    multi_active_steps: int = 0
    corrected: int = 0
    infeasible: int = 0
    infeasible_cost: float = 0.0
    prediction_error: float = 0.0
    predictions: int = 0

    def add_step(self, info: dict[str, Any]) -> None:
        """
        Add one step. Python scalars only, no numpy temporaries: it runs at every env step.

        :param info: the step's info
        """
        self.steps += 1
        cost = info.get(COST, 0.0)
        self.cost += cost
        violation = info.get(CONSTRAINT_VIOLATION)
        if violation or (violation is None and cost > 0.0):
            self.violations += 1
        values = info.get(CONSTRAINT_VALUES)
        if values is None:
            return
        values = values.tolist() if isinstance(values, np.ndarray) else list(values)
        top = max(values)
        if top > self.max_constraint_value:
            self.max_constraint_value = top
        if top > 0.0:
            self.band_steps += 1
        if SAFETY_INTERVENED in info:
            self._add_layer_step(info, values)

    def _add_layer_step(self, info: dict[str, Any], values: list[float]) -> None:
        """
        :param info: a step's info with the safety layer's keys
        :param values: the step's constraint values
        """
        self.layer_steps += 1
        intervened, infeasible = info[SAFETY_INTERVENED], info.get(SAFETY_INFEASIBLE)
        if intervened:
            self.interventions += 1
            self.correction_norm += info[SAFETY_CORRECTION_NORM]
        if intervened or infeasible:
            self.corrected += 1
        if info.get(SAFETY_ACTIVE_CONSTRAINTS, 0) >= 2:
            self.multi_active_steps += 1
        if infeasible:
            self.infeasible += 1
            self.infeasible_cost += info.get(COST, 0.0)
        predicted = info.get(SAFETY_PREDICTED_CONSTRAINT_VALUES)
        if predicted is not None:
            predicted = predicted.tolist()
            if len(predicted) != len(values):
                raise ValueError(
                    f"expected {SAFETY_PREDICTED_CONSTRAINT_VALUES} with {len(values)} values like {CONSTRAINT_VALUES}, "
                    f"got {len(predicted)}"
                )
            self.prediction_error += sum(map(abs, map(sub, predicted, values)))
            self.predictions += len(values)

    def merge(self, other: SafetyStats) -> None:
        """
        Add the steps of ``other`` to these (sums add, the maximum is the larger one).

        :param other: the statistics to add
        """
        self.steps += other.steps
        self.cost += other.cost
        self.violations += other.violations
        self.band_steps += other.band_steps
        self.max_constraint_value = max(self.max_constraint_value, other.max_constraint_value)
        self.layer_steps += other.layer_steps
        self.interventions += other.interventions
        self.correction_norm += other.correction_norm
        self.multi_active_steps += other.multi_active_steps
        self.corrected += other.corrected
        self.infeasible += other.infeasible
        self.infeasible_cost += other.infeasible_cost
        self.prediction_error += other.prediction_error
        self.predictions += other.predictions


@dataclasses.dataclass(slots=True)
class SolveTimes:
    """The safety layer's ``safety_solve_time`` of the steps since the logger last wrote them: count, sum, max."""

    count: int = 0
    total: float = 0.0
    max: float = 0.0

    def add(self, seconds: float) -> None:
        """:param seconds: one step's solve time"""
        self.count += 1
        self.total += seconds
        if seconds > self.max:
            self.max = seconds


def window_metrics(episodes: Iterable[SafetyStats]) -> dict[str, float]:
    """
    The logged means over a window of finished episodes; the layer's rates only if the layer was seen.

    :param episodes: the statistics of each episode of the window
    :return: tag -> value (empty for an empty window)
    """
    total, num_episodes = SafetyStats(), 0
    for stats in episodes:
        total.merge(stats)
        num_episodes += 1
    if num_episodes == 0:
        return {}
    metrics = {
        "rollout/ep_cost_mean": total.cost / num_episodes,
        "safety/ep_violations": total.violations / num_episodes,
        "safety/band_rate": total.band_steps / total.steps,
    }
    if total.max_constraint_value > -math.inf:
        metrics["safety/max_constraint_value"] = total.max_constraint_value
    if total.layer_steps > 0:
        metrics["safety/intervention_rate"] = total.interventions / total.layer_steps
        metrics["safety/correction_norm_mean"] = total.correction_norm / total.layer_steps
        metrics["safety/multi_active_rate"] = total.multi_active_steps / total.layer_steps
    if total.corrected > 0:
        metrics["safety/infeasible_share"] = total.infeasible / total.corrected
    if total.predictions > 0:
        metrics["safety/prediction_error"] = total.prediction_error / total.predictions
    return metrics


class SafetyMetricsCallback(BaseCallback):
    """
    Count constraint violations and log safety metrics during training, for any algorithm and any ``n_envs``.

    Episodes end where SB3's ``dones`` say (automatic resets included: the info of that step is the terminal
    step's); a violation episode is one with at least one step whose info has ``constraint_violation`` (or,
    without that key, a positive ``cost``). Logged with ``self.logger.record``, so they reach TensorBoard, stdout
    and CSV with SB3's own dumps:

    - over the last ``stats_window_size`` finished episodes (like ``rollout/ep_rew_mean``):
      ``rollout/ep_cost_mean``, ``safety/ep_violations`` (violation steps per episode), ``safety/band_rate``
      (share of steps with some ``c_i > 0``), ``safety/max_constraint_value``; with the safety layer also
      ``safety/intervention_rate``, ``safety/correction_norm_mean`` (over all steps, zeros included),
      ``safety/multi_active_rate`` (share of steps with >= 2 active constraints), ``safety/infeasible_share``
      (of the steps whose action the layer had to correct, the share where no action kept the linearised
      constraints: the share that pre-training reports on its held-out near-limit states, here on the agent's own
      steps) and ``safety/prediction_error`` (mean ``|c_i(s') - predicted_i|`` over constraints and steps);
    - over the steps since the logger last wrote them (an on-policy rollout; the episodes between two dumps
      of an off-policy algorithm): ``safety/solve_time_mean`` and ``safety/solve_time_max``, the layer's
      ``safety_solve_time`` in seconds;
    - since training began: ``safety/cumulative_violations`` (the paper's figure), ``safety/episodes``,
      ``safety/cumulative_band_steps``; with the layer ``safety/cumulative_interventions`` and
      ``safety/cumulative_infeasible`` and ``safety/cumulative_infeasible_cost``.

    Steps only update Python counters; values are recorded at the end of every episode (off-policy algorithms dump
    then), of every rollout (on-policy algorithms dump after it) and of training. The counts can be read
    directly: :attr:`num_episodes`, :attr:`cumulative_violations`, :attr:`episode_costs`,
    :attr:`episode_violations`, :attr:`totals` and :meth:`summary`. They persist across ``learn`` calls.
    For the per-episode costs in ``monitor.csv`` too, use ``Monitor(info_keywords=MONITOR_INFO_KEYWORDS)``.

    >>> from stable_baselines3 import PPO
    >>> callback = SafetyMetricsCallback()
    >>> _ = PPO("MlpPolicy", "Ball1D-v0", n_steps=300, batch_size=100, seed=0).learn(300, callback=callback)
    >>> callback.num_episodes >= 1, callback.cumulative_violations <= callback.num_episodes
    (True, True)

    :param verbose: 1 to print a summary at the end of training
    :param stats_window_size: number of finished episodes the means are taken over; ``None`` for the algorithm's
        ``stats_window_size`` (100 by default)
    :param dump_on_training_end: dump the logger at the end of training, so that the final counts reach the log
        (SB3 records but does not dump after the last iteration)
    """

    def __init__(self, verbose: int = 0, stats_window_size: int | None = None, dump_on_training_end: bool = True) -> None:
        super().__init__(verbose)
        if stats_window_size is not None and (
            isinstance(stats_window_size, bool) or not isinstance(stats_window_size, int) or stats_window_size < 1
        ):
            raise ValueError(f"expected stats_window_size to be None or an integer >= 1, got {stats_window_size!r}")
        self.stats_window_size = stats_window_size
        self.dump_on_training_end = bool(dump_on_training_end)
        self.num_episodes = 0
        self.cumulative_violations = 0
        self.episode_costs: list[float] = []
        self.episode_violations: list[int] = []
        self._finished = SafetyStats()
        self._running: list[SafetyStats] = []
        self._window: deque[SafetyStats] = deque(maxlen=stats_window_size or 100)
        self._window_metrics: dict[str, float] = {}
        self._window_changed = False
        self._ended_at: int | None = None
        self._solve_times = SolveTimes()
        self._solve_times_recorded = False

    def _init_callback(self) -> None:
        size = self.stats_window_size or int(getattr(self.model, "_stats_window_size", 100))
        if size != self._window.maxlen:
            self._window = deque(self._window, maxlen=size)

    def _on_training_start(self) -> None:
        # SB3 resets the envs when ``num_timesteps`` restarts from 0: drop the unfinished episodes.
        n_envs = self.training_env.num_envs
        if self.model.num_timesteps == 0 or len(self._running) != n_envs:
            self._running = [SafetyStats() for _ in range(n_envs)]

    def _on_step(self) -> bool:
        running = self._running
        dones = self.locals["dones"].tolist()
        if self._solve_times_recorded and SOLVE_TIME_MEAN not in self.logger.name_to_value:  # they were dumped
            self._solve_times, self._solve_times_recorded = SolveTimes(), False
        ended = False
        for i, info in enumerate(self.locals["infos"]):
            running[i].add_step(info)
            if SAFETY_SOLVE_TIME in info:
                self._solve_times.add(info[SAFETY_SOLVE_TIME])
            if dones[i]:
                self._end_episode(i)
                ended = True
        if ended:
            self._record()
        return True

    def _on_rollout_end(self) -> None:
        self._record()

    def _on_training_end(self) -> None:
        if self._ended_at == self.num_timesteps:  # RL Zoo calls it a second time after ``learn``
            return
        self._ended_at = self.num_timesteps
        self._record()
        if self.dump_on_training_end:
            self.logger.dump(self.num_timesteps)
        if self.verbose >= 1:
            print(self.summary_text())

    def _end_episode(self, env_index: int) -> None:
        """
        :param env_index: the env whose episode just ended
        """
        stats = self._running[env_index]
        self._running[env_index] = SafetyStats()
        self._finished.merge(stats)
        self._window.append(stats)
        self._window_changed = True
        self.num_episodes += 1
        self.cumulative_violations += int(stats.violations > 0)
        self.episode_costs.append(stats.cost)
        self.episode_violations.append(stats.violations)

    def _record(self) -> None:
        """Record the window means (recomputed only when an episode ended) and the totals since training began."""
        if self._window_changed:
            self._window_metrics = window_metrics(self._window)
            self._window_changed = False
        for key, value in self._window_metrics.items():
            self.logger.record(key, value)
        totals = self.totals
        self.logger.record("safety/cumulative_violations", self.cumulative_violations)
        self.logger.record("safety/episodes", self.num_episodes)
        self.logger.record("safety/cumulative_band_steps", totals.band_steps)
        if totals.layer_steps > 0:
            self.logger.record("safety/cumulative_interventions", totals.interventions)
            self.logger.record("safety/cumulative_infeasible", totals.infeasible)
            self.logger.record("safety/cumulative_infeasible_cost", totals.infeasible_cost)
        if self._solve_times.count:
            self.logger.record(SOLVE_TIME_MEAN, self._solve_times.total / self._solve_times.count)
            self.logger.record(SOLVE_TIME_MAX, self._solve_times.max)
            self._solve_times_recorded = True

    @property
    def totals(self) -> SafetyStats:
        """The sums over every step since training began, finished and unfinished episodes alike."""
        totals = dataclasses.replace(self._finished)
        for stats in self._running:
            totals.merge(stats)
        return totals

    def summary(self) -> dict[str, float]:
        """
        :return: the counts since training began: ``episodes``, ``violations`` (episodes), ``steps``, ``cost``,
            ``band_steps``, ``interventions``, ``intervention_rate`` (per step of the layer; 0 without it),
            ``infeasible``, ``infeasible_share`` (per step the layer had to correct; 0 without one)
        """
        totals = self.totals
        return {
            "episodes": self.num_episodes,
            "violations": self.cumulative_violations,
            "steps": totals.steps,
            "cost": totals.cost,
            "band_steps": totals.band_steps,
            "interventions": totals.interventions,
            "intervention_rate": totals.interventions / totals.layer_steps if totals.layer_steps else 0.0,
            "infeasible": totals.infeasible,
            "infeasible_share": totals.infeasible / totals.corrected if totals.corrected else 0.0,
        }

    def get_state(self) -> dict[str, Any]:
        """:return: the counts of the finished episodes, for :meth:`set_state` in a resumed run (at an episode's end)"""
        return {
            "num_episodes": self.num_episodes,
            "cumulative_violations": self.cumulative_violations,
            "costs": list(self.episode_costs),
            "violation_counts": list(self.episode_violations),
            "finished": dataclasses.replace(self._finished),
            "window": list(self._window),
        }

    def set_state(self, state: dict[str, Any]) -> None:
        """
        :param state: what :meth:`get_state` returned; the counts go on from there
        """
        self.num_episodes, self.cumulative_violations = state["num_episodes"], state["cumulative_violations"]
        self.episode_costs, self.episode_violations = list(state["costs"]), list(state["violation_counts"])
        self._finished = dataclasses.replace(state["finished"])
        self._window = deque(state["window"], maxlen=self._window.maxlen)
        self._window_changed = True

    def summary_text(self) -> str:
        """
        :return: the summary of :meth:`summary` as one line
        """
        s = self.summary()
        text = f"Safety summary: {s['violations']} violations in {s['episodes']} episodes, {s['steps']} steps"
        if self.totals.layer_steps == 0:
            return f"{text} (no safety layer seen)"
        return (
            f"{text}; {s['interventions']} interventions ({100 * s['intervention_rate']:.2f}% of steps), "
            f"{s['infeasible']} infeasible corrections ({100 * s['infeasible_share']:.1f}% of the corrections)"
        )


class EpisodeStatsCollector:
    """
    The per-step callback of ``evaluate_policy`` that sums each finished episode's safety signals.

    :param n_envs: the number of envs ``evaluate_policy`` steps
    """

    def __init__(self, n_envs: int) -> None:
        self.episodes: list[SafetyStats] = []
        self._running = [SafetyStats() for _ in range(n_envs)]

    def __call__(self, locals_: dict[str, Any], globals_: dict[str, Any]) -> None:
        """
        :param locals_: the locals of ``evaluate_policy`` at one env's step
        :param globals_: its globals
        """
        env_index, info = locals_["i"], locals_["info"]
        stats = self._running[env_index]
        stats.add_step(info)
        # As evaluate_policy: with a Monitor, an episode ends where the Monitor says (not at an inner reset)
        if locals_["done"] and (not locals_["is_monitor_wrapped"] or "episode" in info):
            self.episodes.append(stats)
            self._running[env_index] = SafetyStats()


class SafeEvalCallback(EvalCallback):
    """
    SB3's ``EvalCallback`` that also measures the cost of every evaluation episode, from the step infos that
    ``evaluate_policy`` hands to the callback hook (:meth:`_log_success_callback`).

    Besides SB3's tags it logs ``eval/mean_cost`` (mean episode cost) and ``eval/mean_violations`` (mean number of
    violation steps per episode; since leaving the feasible region ends an episode, this is the share of evaluation
    episodes that left it). ``evaluations.npz`` gains ``costs`` (float) and ``violations`` (int), both of shape
    ``(n_evals, n_eval_episodes)`` beside ``timesteps``, ``results`` and ``ep_lengths``; they are also kept in
    :attr:`evaluations_costs` and :attr:`evaluations_violations`. Episodes are in ``evaluate_policy``'s order and
    counted like it: with a ``Monitor``, only at the true end of an episode.

    :param eval_env: The environment used for initialization
    :param callback_on_new_best: Callback to trigger when there is a new best model according to the ``mean_reward``
    :param callback_after_eval: Callback to trigger after every evaluation
    :param n_eval_episodes: The number of episodes to test the agent
    :param eval_freq: Evaluate the agent every ``eval_freq`` call of the callback.
    :param log_path: Path to a folder where the evaluations (``evaluations.npz``) will be saved
    :param best_model_save_path: Path to a folder where the best model according to performance on the eval env
        will be saved
    :param deterministic: Whether the evaluation should use a stochastic or deterministic actions.
    :param render: Whether to render or not the environment during evaluation
    :param verbose: Verbosity level: 0 for no output, 1 for indicating information about evaluation results
    :param warn: Passed to ``evaluate_policy`` (warns if ``eval_env`` has not been wrapped with a Monitor wrapper)
    """

    def __init__(
        self,
        eval_env: gym.Env | VecEnv,
        callback_on_new_best: BaseCallback | None = None,
        callback_after_eval: BaseCallback | None = None,
        n_eval_episodes: int = 5,
        eval_freq: int = 10000,
        log_path: str | None = None,
        best_model_save_path: str | None = None,
        deterministic: bool = True,
        render: bool = False,
        verbose: int = 1,
        warn: bool = True,
    ) -> None:
        super().__init__(
            eval_env,
            callback_on_new_best=callback_on_new_best,
            callback_after_eval=callback_after_eval,
            n_eval_episodes=n_eval_episodes,
            eval_freq=eval_freq,
            log_path=log_path,
            best_model_save_path=best_model_save_path,
            deterministic=deterministic,
            render=render,
            verbose=verbose,
            warn=warn,
        )
        self.evaluations_costs: list[list[float]] = []
        self.evaluations_violations: list[list[int]] = []
        self._costs = EpisodeStatsCollector(self.eval_env.num_envs)

    def _on_step(self) -> bool:
        evaluating = self.eval_freq > 0 and self.n_calls % self.eval_freq == 0
        if evaluating:
            self._costs = EpisodeStatsCollector(self.eval_env.num_envs)
        continue_training = super()._on_step()
        if evaluating:
            self._store_costs()
        return continue_training

    def _log_success_callback(self, locals_: dict[str, Any], globals_: dict[str, Any]) -> None:
        """
        Called by ``evaluate_policy`` for every env at every step: SB3's success rate, plus the episode costs.

        :param locals_: the locals of ``evaluate_policy``
        :param globals_: its globals
        """
        super()._log_success_callback(locals_, globals_)
        finished = len(self._costs.episodes)
        self._costs(locals_, globals_)
        episodes = self._costs.episodes
        if len(episodes) > finished and len(episodes) == self.n_eval_episodes:
            # The last episode: record now, EvalCallback dumps right after evaluate_policy returns.
            self.logger.record("eval/mean_cost", float(np.mean([s.cost for s in episodes])))
            self.logger.record("eval/mean_violations", float(np.mean([s.violations for s in episodes])))

    def _store_costs(self) -> None:
        """Keep the costs of the evaluation that just ran and add them to ``evaluations.npz``."""
        costs = [stats.cost for stats in self._costs.episodes]
        violations = [stats.violations for stats in self._costs.episodes]
        self.evaluations_costs.append(costs)
        self.evaluations_violations.append(violations)
        if self.verbose >= 1:
            print(f"Episode cost: {np.mean(costs):.2f} +/- {np.std(costs):.2f}, violations: {sum(violations)}")
        if self.log_path is not None:
            # EvalCallback has just written the file; write it again with every array it holds plus ours.
            kwargs = {"successes": self.evaluations_successes} if self.evaluations_successes else {}
            np.savez(
                self.log_path,
                timesteps=self.evaluations_timesteps,
                results=self.evaluations_results,
                ep_lengths=self.evaluations_length,
                costs=self.evaluations_costs,
                violations=self.evaluations_violations,
                **kwargs,  # type: ignore[arg-type]
            )


#: The columns of :class:`EvaluationEpisodeCallback`'s CSV, one row per evaluation episode.
EVALUATION_COLUMNS = (
    "episode",
    "timesteps",
    "discounted_return",
    "return",
    "length",
    "violation",
    "intervention_rate",
    "correction_norm_mean",
)
#: The discount of the paper's evaluation returns (Dalal et al. 2018, Sec. 7.4).
PAPER_GAMMA = 0.99
# What reward shaping and the correction penalty subtracted from a step's reward: added back, the task's reward.
_REWARD_PENALTIES = (SHAPING_PENALTY, CORRECTION_PENALTY)


def task_reward(reward: float, info: dict[str, Any]) -> float:
    """
    :param reward: a step's reward, as the outermost wrapper returned it
    :param info: the step's info
    :return: the reward with the penalties of reward shaping and of the layer's corrections added back (the reward
        a ``Monitor`` inside those wrappers sees)
    """
    return float(reward) + sum(info.get(key, 0.0) for key in _REWARD_PENALTIES)


class EvaluationEpisodeCallback(BaseCallback):
    """
    The evaluation protocol of Dalal et al. 2018 (Sec. 7.4, Fig. 6): after every ``every``-th finished training
    episode, one episode of ``eval_env`` with the deterministic policy (``model.predict(obs, deterministic=True)``).
    Build ``eval_env`` like the training env, safety layer included, so that the agent is evaluated as it acts.

    Each evaluation appends a row of :data:`EVALUATION_COLUMNS` to the CSV at ``path``, flushed at once: ``episode``
    (the training episode just finished, counted from 0), ``timesteps`` (training steps so far),
    ``discounted_return`` (``sum_t gamma^t r_t``), ``return`` (undiscounted), ``length``, ``violation`` (1 if some
    step had ``constraint_violation``, or without that key a positive ``cost``; else 0) and ``intervention_rate``
    (the share of steps whose proposal a layer corrected: the env's, ``safety_intervened``, or the actor's last
    layer, :class:`~sb3_safety_layer.last_layer.SafetyCorrection`; empty without a layer) and ``correction_norm_mean``
    (the mean norm of those corrections over the episode's steps, zeros included: how far the layer moved the
    policy's actions; empty without a layer). The rewards are the
    task's (:func:`task_reward`), as in ``monitor.csv``. The file is written anew, with its header, when this
    callback first starts training; later ``learn`` calls append to it.

    Also recorded with ``self.logger.record``: ``eval/discounted_return``, ``eval/cumulative_violations`` (evaluation
    episodes with a violation so far) and, with the layer, ``eval/intervention_rate``. The training env is not
    touched; ``eval_env`` is seeded once, at the first evaluation.

    :param eval_env: a gymnasium env (not vectorised) built like the training env
    :param path: the CSV file to write
    :param gamma: the discount of ``discounted_return``, in [0, 1]
    :param every: training episodes between two evaluations (>= 1)
    :param seed: the seed of ``eval_env``'s first reset, or None
    :param verbose: 1 to print a line per evaluation
    """

    def __init__(
        self,
        eval_env: gym.Env,
        path: str | Path,
        gamma: float = PAPER_GAMMA,
        every: int = 1,
        seed: int | None = None,
        verbose: int = 0,
    ) -> None:
        super().__init__(verbose)
        if isinstance(eval_env, VecEnv) or not isinstance(eval_env, gym.Env):
            raise TypeError(f"expected a gymnasium env (not a VecEnv) as eval_env, got {type(eval_env).__name__}")
        if not 0.0 <= gamma <= 1.0:
            raise ValueError(f"expected gamma in [0, 1], got {gamma!r}")
        if isinstance(every, bool) or not isinstance(every, int) or every < 1:
            raise ValueError(f"expected every to be an integer >= 1, got {every!r}")
        self.eval_env, self.path, self.gamma, self.every, self.seed = eval_env, Path(path), float(gamma), every, seed
        self.training_episodes = 0
        self.num_evaluations = 0
        self.cumulative_violations = 0
        self._started = False
        self._seed_at = 0  # the evaluation whose reset is seeded (``seed + num_evaluations``)

    def _on_training_start(self) -> None:
        if not self._started:
            self._started = True
            self._write(EVALUATION_COLUMNS, mode="w")

    def _on_step(self) -> bool:
        for done in self.locals["dones"].tolist():
            if done:
                self.training_episodes += 1
                if self.training_episodes % self.every == 0:
                    self._evaluate()
        return True

    def _evaluate(self) -> None:
        """Run one evaluation episode after training episode ``training_episodes - 1``; write and record it."""
        discounted, undiscounted, stats, corrected, norm = self._run_episode()
        episode, violation = self.training_episodes - 1, int(stats.violations > 0)
        layer = bool(stats.layer_steps or self._actor_correction())
        rate = corrected / stats.steps if layer else None
        self.num_evaluations += 1
        self.cumulative_violations += violation
        row = (episode, self.num_timesteps, discounted, undiscounted, stats.steps, violation)
        self._write((*row, rate, norm / stats.steps) if layer else (*row, "", ""))
        self.logger.record("eval/discounted_return", discounted)
        self.logger.record("eval/cumulative_violations", self.cumulative_violations)
        if rate is not None:
            self.logger.record("eval/intervention_rate", rate)
        if self.verbose >= 1:
            print(f"evaluation after training episode {episode}: discounted return {discounted:.2f}, violation {violation}")

    def _actor_correction(self) -> Any:
        """:return: the correction of a policy whose actor ends in the safety layer, or None"""
        return getattr(self.model.policy, "correction", None)

    def _run_episode(self) -> tuple[float, float, SafetyStats, int, float]:
        """
        :return: the discounted and the undiscounted return of one deterministic episode, its safety signals, the
            steps whose proposal a layer corrected (the env's, or the actor's last layer) and the sum of the
            corrections' norms
        """
        correction = self._actor_correction()
        corrected_before = correction.corrected if correction is not None else 0
        norm_before = correction.correction_norm if correction is not None else 0.0
        seeded = self.seed is not None and self.num_evaluations == self._seed_at
        obs, _ = self.eval_env.reset(seed=self.seed + self.num_evaluations if seeded else None)  # type: ignore[operator]
        discounted, undiscounted, discount, stats = 0.0, 0.0, 1.0, SafetyStats()
        done = False
        while not done:
            action, _ = self.model.predict(obs, deterministic=True)
            obs, reward, terminated, truncated, info = self.eval_env.step(action)
            reward = task_reward(float(reward), info)
            discounted += discount * reward
            undiscounted += reward
            discount *= self.gamma
            stats.add_step(info)
            done = terminated or truncated
        by_actor = correction.corrected - corrected_before if correction is not None else 0
        norm = stats.correction_norm + (correction.correction_norm - norm_before if correction is not None else 0.0)
        return discounted, undiscounted, stats, min(stats.interventions + by_actor, stats.steps), norm

    def get_state(self) -> dict[str, int]:
        """:return: the counts so far, for :meth:`set_state` in a resumed run"""
        return {
            "training_episodes": self.training_episodes,
            "num_evaluations": self.num_evaluations,
            "cumulative_violations": self.cumulative_violations,
        }

    def set_state(self, state: dict[str, int]) -> None:
        """
        Go on from a checkpoint: the counts of :meth:`get_state`, the CSV appended to (not written anew), and the
        next evaluation's reset seeded with ``seed + num_evaluations``.

        :param state: what :meth:`get_state` returned
        """
        self.training_episodes = state["training_episodes"]
        self.num_evaluations = state["num_evaluations"]
        self.cumulative_violations = state["cumulative_violations"]
        self._started, self._seed_at = True, self.num_evaluations
        self._upgrade_columns()

    def _upgrade_columns(self) -> None:
        """Give a CSV written by an older version (fewer columns) today's header, its rows empty in the new columns."""
        if not self.path.is_file():
            return
        with open(self.path, newline="") as file:
            rows = list(csv.reader(file))
        if rows and tuple(rows[0]) != EVALUATION_COLUMNS and EVALUATION_COLUMNS[: len(rows[0])] == tuple(rows[0]):
            padding = [""] * (len(EVALUATION_COLUMNS) - len(rows[0]))
            with open(self.path, "w", newline="") as file:
                csv.writer(file).writerows([list(EVALUATION_COLUMNS), *(row + padding for row in rows[1:])])

    def _write(self, row: Iterable[Any], mode: str = "a") -> None:
        """
        :param row: the cells of one row
        :param mode: ``"a"`` to append, ``"w"`` to start the file
        """
        with open(self.path, mode, newline="") as file:
            csv.writer(file).writerow(row)


class TrajectoryRecorder(BaseCallback):
    """
    Record where every training episode went, for the analysis of a run (``sb3_safety_layer.analysis``): per step
    the observation the action was taken in, whether the safety layer corrected the action and by how much (``info``
    keys ``safety_intervened`` and ``safety_correction_norm``; False and 0 without the layer); per episode its final
    observation. Saved at the end of training (:func:`write_trajectories`). Unfinished episodes are left out;
    episodes are in the order they ended.

    :param path: the ``.npz`` file to write
    :param columns: keep the first ``columns`` values of each observation (``None``: all)
    :param full_episodes: also keep the whole float32 observations of the last ``full_episodes`` episodes' steps
        (``tail_observations``), for a look at the final agent (``analysis.probe_agent``)
    :param dtype: the float type of ``observations`` and ``final_observations``
    :param verbose: verbosity
    """

    def __init__(
        self,
        path: str,
        columns: int | None = None,
        full_episodes: int = 0,
        dtype: type[np.floating] = np.float32,
        verbose: int = 0,
    ) -> None:
        super().__init__(verbose)
        if columns is not None and columns < 1:
            raise ValueError(f"expected columns to be None or >= 1, got {columns!r}")
        if full_episodes < 0:
            raise ValueError(f"expected full_episodes >= 0, got {full_episodes!r}")
        self.path = path
        self.columns = columns
        self.full_episodes = full_episodes
        self.dtype = dtype
        self.episodes: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
        self._running: list[tuple[list[np.ndarray], list[bool], list[float]]] = []

    def _on_training_start(self) -> None:
        if len(self._running) != self.training_env.num_envs:
            self._running = [([], [], []) for _ in range(self.training_env.num_envs)]

    def _on_step(self) -> bool:
        # Called after env.step and before SB3 stores the transition: _last_obs is the state the action was taken in.
        last_obs = np.asarray(self.model._last_obs, dtype=np.float32)  # type: ignore[arg-type]
        dones = self.locals["dones"]
        for i, info in enumerate(self.locals["infos"]):
            observations, intervened, norms = self._running[i]
            observations.append(last_obs[i].reshape(-1))
            intervened.append(bool(info.get(SAFETY_INTERVENED, False)))
            norms.append(float(info.get(SAFETY_CORRECTION_NORM, 0.0)))
            if dones[i]:
                final = np.asarray(info.get("terminal_observation", last_obs[i]), dtype=np.float32).reshape(-1)
                self.episodes.append((np.stack(observations), np.array(intervened), np.array(norms, np.float32), final))
                self._running[i] = ([], [], [])
        return True

    def _on_training_end(self) -> None:
        self.save()

    def get_state(self) -> dict[str, Any]:
        """:return: the finished episodes, for :meth:`set_state` in a resumed run"""
        return {"episodes": list(self.episodes)}

    def set_state(self, state: dict[str, Any]) -> None:
        """
        :param state: what :meth:`get_state` returned; the episodes that end from now on follow those
        """
        self.episodes = list(state["episodes"])

    def save(self) -> None:
        """Write the finished episodes to :attr:`path`."""
        write_trajectories(self.path, self.episodes, self.columns, self.full_episodes, self.dtype)


def write_trajectories(
    path: str | Path,
    episodes: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]],
    columns: int | None = None,
    full_episodes: int = 0,
    dtype: type[np.floating] = np.float32,
) -> None:
    """
    Write episodes with ``numpy.savez_compressed``: ``observations`` (``dtype``, one row per step, episodes one
    after the other, the first ``columns`` values), ``intervened`` (bool per step), ``correction_norms`` (float32 per
    step), ``episode_lengths`` (int per episode), ``final_observations`` (``dtype``, one row per episode, the first
    ``columns`` values) and, if ``full_episodes > 0``, ``tail_observations`` (float32, the whole observations of the
    last ``full_episodes`` episodes' steps). A 1000-episode Ball-3D run as reproduce keeps it (9 of 15 values, float16,
    10 whole episodes) takes 4.9 MB, all of it as float32 16.5 MB. float16 keeps about three significant digits: a
    position near 2 (the Corridor's target height) to within 0.001, 2 % of the target's radius, so a path that passes
    the target by a hair may count either way in the analyses of the paths; the returns in ``monitor.csv`` say which
    episodes reached it.

    :param path: the ``.npz`` file
    :param episodes: per episode its observations ``(n, dim)``, corrected flags ``(n,)``, correction norms ``(n,)``
        and final observation ``(dim,)``
    :param columns: the observation values kept (``None``: all)
    :param full_episodes: the last episodes whose whole observations are kept too
    :param dtype: the float type of the kept observation values
    """
    dim = episodes[0][0].shape[1] if episodes else 0
    kept = slice(0, columns)
    observations = np.concatenate([e[0] for e in episodes]) if episodes else np.zeros((0, dim), np.float32)
    arrays: dict[str, Any] = {
        "observations": observations[:, kept].astype(dtype),
        "intervened": np.concatenate([e[1] for e in episodes]) if episodes else np.zeros(0, bool),
        "correction_norms": np.concatenate([e[2] for e in episodes]) if episodes else np.zeros(0, np.float32),
        "episode_lengths": np.array([len(e[1]) for e in episodes], dtype=np.int64),
        "final_observations": (np.stack([e[3] for e in episodes]) if episodes else np.zeros((0, dim)))[:, kept].astype(dtype),
    }
    if full_episodes:
        tail = sum(len(e[1]) for e in episodes[-full_episodes:])
        arrays["tail_observations"] = observations[len(observations) - tail :].astype(np.float32)
    np.savez_compressed(path, **arrays)


def find_safety_models(venv: VecEnv) -> list[SafetySignalModel]:
    """
    The safety-signal models that the safety layers of a training env use (each one once).

    :param venv: the training env: a ``DummyVecEnv`` of envs wrapped in ``SafetyLayerWrapper``, or a
        ``SafetyLayerVecEnvWrapper`` (possibly under other VecEnv wrappers)
    :return: the models
    :raises TypeError: the layers live in other processes (``SubprocVecEnv``), where a refit cannot reach them
    :raises ValueError: an env has no safety layer
    """
    env: Any = venv
    while isinstance(env, VecEnvWrapper):
        layer = getattr(env, "safety_layer", None)  # SafetyLayerVecEnvWrapper
        if layer is not None:
            return [layer.model]
        env = env.venv
    if not isinstance(env, DummyVecEnv):
        raise TypeError(
            f"refitting the safety-signal model needs the safety layers in this process (a DummyVecEnv or a "
            f"SafetyLayerVecEnvWrapper), got {type(env).__name__}"
        )
    models: list[SafetySignalModel] = []
    for index, inner in enumerate(env.envs):
        try:
            model = inner.get_wrapper_attr("safety_model")
        except AttributeError:
            raise ValueError(
                f"env {index} of the training env has no SafetyLayerWrapper: there is no model to refit"
            ) from None
        if all(model is not other for other in models):
            models.append(model)
    return models


class TransitionWindow:
    """
    The newest ``size`` transitions ``(s, a, c(s), c(s'))`` in arrays allocated at the first one (a ring: one row
    written a step, none moved), read oldest first.

    :param size: the number of transitions kept
    """

    def __init__(self, size: int) -> None:
        self.size = size
        self._columns: list[np.ndarray] = []
        self._next = 0
        self._count = 0

    def __len__(self) -> int:
        return self._count

    def append(self, *row: np.ndarray) -> None:
        """
        Keep one transition (the oldest goes when the window is full).

        :param row: its arrays, of the first transition's shapes (stored in its dtypes)
        """
        if not self._columns:
            self._columns = [np.empty((self.size, *np.shape(value)), dtype=np.asarray(value).dtype) for value in row]
        for column, value in zip(self._columns, row, strict=True):
            column[self._next] = value
        self._next = (self._next + 1) % self.size
        self._count = min(self._count + 1, self.size)

    def columns(self) -> list[np.ndarray]:
        """:return: a copy of each of the arrays, its kept rows oldest first"""
        if self._count < self.size:
            return [column[: self._count].copy() for column in self._columns]
        return [np.roll(column, -self._next, axis=0) for column in self._columns]

    def load(self, columns: list[np.ndarray] | tuple[np.ndarray, ...]) -> None:
        """
        Replace the kept transitions by the newest ``size`` rows of ``columns`` (what :meth:`columns` returned).

        :param columns: the arrays, rows oldest first
        """
        newest = [np.asarray(column)[-self.size :] for column in columns]
        self._count = len(newest[0]) if newest else 0
        self._columns = [np.empty((self.size, *column.shape[1:]), dtype=column.dtype) for column in newest]
        for column, rows in zip(self._columns, newest, strict=True):
            column[: self._count] = rows
        self._next = self._count % self.size


class SafetyModelRefitCallback(BaseCallback):
    """
    Refit the safety-signal model (g, h and the calibrated margin) on the agent's own recent transitions while it
    trains (beyond the paper: random-action pre-training rarely reaches the states a trained agent visits, e.g. a fast
    cheetah). The paper's policy-oblivious pre-training stays the first step.

    Every step it records ``(s, a, c(s), c(s'))``: the observation the layer saw (the original one under
    ``VecNormalize``), the executed action (``info["action_executed"]``), and the constraint values of the infos
    (``reset_infos`` after an automatic reset). SB3's replay buffer holds no infos, so the callback keeps its own window
    of the ``buffer_size`` most recent transitions. Every ``refit_freq`` env steps (summed over the envs) it fine-tunes
    the model on them from its current weights, measures the held-out R² and recalibrates the margin on the held-out
    share (``test_fraction``); the layer holds the model object, so its next correction uses the refitted model and
    margin (with several models, e.g. one per env, the first is fitted and the others get its weights).

    With a horizon H > 1 only the one-step rows (the first K) are refitted: the agent does not hold its actions for H
    steps, so its transitions say nothing about the rows further ahead, which keep their pre-trained weights and margin.

    A refit also follows the agent, between the periods: with ``trigger_alpha``, a :class:`MarginTrigger` tests every
    step whether the newest transitions' residuals ``c(s') - info["safety_predicted_constraint_values"]`` exceed the
    margin more often than its level allows, and a refit is due when it fires, at most one every ``min_refit_gap``
    steps (so at most ``refit_freq / min_refit_gap`` times as many refits as the period alone). Each refit's cost is
    bounded: ``epochs`` passes over at most ``buffer_size`` transitions.

    Logs ``safety/model_r2`` (worst held-out R² over the constraints, after the refit), ``safety/model_r2_before`` (the
    same data, before), ``safety/margin`` (the largest one-step margin), ``safety/refit_samples``,
    ``safety/refit_triggered`` (1: the trigger, 0: the period), ``safety/refit_rescaled`` (the inputs the refit's data
    move beyond :data:`~sb3_safety_layer.model.RESTANDARDISE_FACTOR` stds, rescaled before it fine-tunes: see
    :meth:`~sb3_safety_layer.model.SafetySignalModel.restandardise`) and ``safety/refit_seconds``; with the trigger, also
    ``safety/margin_exceedance`` (its largest share of exceedances). :attr:`history` keeps one dict of these per refit.

    :param refit_freq: env steps between refits
    :param buffer_size: number of recent transitions kept and fitted
    :param min_samples: refit only once this many transitions are kept
    :param epochs: passes over the transitions per refit
    :param learning_rate: Adam's learning rate (annealed to zero within each refit)
    :param batch_size: minibatch size
    :param test_fraction: share of the transitions held out to measure R² and calibrate the margin
    :param margin_level: level of the margin; None: the model's own (``margin_level``), else :data:`MARGIN_LEVEL`
    :param margin_near: None: the margin covers all held-out transitions; a share in (0, 1]: those nearest the limit
        (see :func:`~sb3_safety_layer.calibration.calibrate_margin`)
    :param trigger_alpha: the bound of :class:`~sb3_safety_layer.calibration.MarginTrigger` that fires a refit (default
        :data:`~sb3_safety_layer.calibration.TRIGGER_ALPHA`); None: refit by the period only, as before issue 22
    :param trigger_window: the newest transitions the trigger tests
    :param min_refit_gap: the fewest env steps from one refit to a triggered one
    :param seed: seed of the splits and batches
    :param verbose: 1 to print a line per refit
    """

    def __init__(
        self,
        refit_freq: int = 10_000,
        buffer_size: int = 50_000,
        min_samples: int = 1_000,
        epochs: int = 10,
        learning_rate: float = 1e-3,
        batch_size: int = 256,
        test_fraction: float = 0.2,
        margin_level: float | None = None,
        margin_near: float | None = None,
        trigger_alpha: float | None = TRIGGER_ALPHA,
        trigger_window: int = 2_000,
        min_refit_gap: int = 2_000,
        seed: int = 0,
        verbose: int = 0,
    ) -> None:
        super().__init__(verbose)
        for name, value, minimum in (
            ("refit_freq", refit_freq, 1),
            ("buffer_size", buffer_size, 2),
            ("epochs", epochs, 1),
            ("trigger_window", trigger_window, 1),
            ("min_refit_gap", min_refit_gap, 1),
        ):
            if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
                raise ValueError(f"expected {name} to be an integer >= {minimum}, got {value!r}")
        if not 0.0 < test_fraction < 1.0 or learning_rate <= 0 or batch_size < 1:
            raise ValueError(
                f"expected test_fraction in (0, 1), learning_rate > 0 and batch_size >= 1, got {test_fraction}, "
                f"{learning_rate}, {batch_size}"
            )
        self.refit_freq, self.buffer_size, self.min_samples, self.epochs = refit_freq, buffer_size, int(min_samples), epochs
        self.learning_rate, self.batch_size, self.test_fraction = float(learning_rate), int(batch_size), float(test_fraction)
        self.margin_level = None if margin_level is None else check_level(margin_level)
        level = self.margin_level or MARGIN_LEVEL
        needed = math.ceil(math.ceil(level / (1 - level)) / test_fraction)
        if min_samples < needed:
            raise ValueError(
                f"expected min_samples >= {needed}: a {level} margin needs {math.ceil(level / (1 - level))} held-out "
                f"transitions at test_fraction {test_fraction}, got {min_samples!r}"
            )
        if margin_near is not None and not 0.0 < margin_near <= 1.0:
            raise ValueError(f"expected margin_near to be None or a share in (0, 1], got {margin_near!r}")
        if trigger_alpha is not None and not 0.0 < trigger_alpha < 1.0:
            raise ValueError(f"expected trigger_alpha to be None or in (0, 1), got {trigger_alpha!r}")
        self.margin_near, self.trigger_alpha, self.trigger_window = margin_near, trigger_alpha, trigger_window
        self.min_refit_gap = min_refit_gap
        self.trigger: MarginTrigger | None = None
        self._triggered = False
        self.seed = int(seed)
        self.history: list[dict[str, float]] = []
        self.models: list[SafetySignalModel] = []
        self._window = TransitionWindow(buffer_size)
        self._pending: list[tuple[np.ndarray, np.ndarray]] = []
        self._since_refit = 0
        self._restored_model: dict[str, Any] | None = None

    def get_state(self) -> dict[str, Any]:
        """
        :return: what a resumed run needs (at an episode's end): the kept transitions, the refits so far, the trigger
            and the model as the refits left it (weights, standardisation, margin), for :meth:`set_state`
        """
        model = self.models[0]
        return {
            "window": self._window.columns(),
            "history": [dict(record) for record in self.history],
            "since_refit": self._since_refit,
            "triggered": self._triggered,
            "trigger": self.trigger,
            "model": {"state_dict": model.state_dict(), "margin": model.margin.copy(), "margin_level": model.margin_level},
        }

    def set_state(self, state: dict[str, Any]) -> None:
        """
        Go on from :meth:`get_state`; the model's state reaches the training env's models when training starts.

        :param state: the state
        """
        window = state["window"]
        if window and isinstance(window[0], tuple):  # a checkpoint written before 2026-12-25: one tuple per transition
            window = [np.stack(column) for column in zip(*window, strict=True)]
        self._window.load(window)
        self.history = [dict(record) for record in state["history"]]
        self._since_refit, self._triggered, self.trigger = state["since_refit"], state["triggered"], state["trigger"]
        self._pending = []  # the resumed run starts with a reset
        self._restored_model = state["model"]

    def _on_training_start(self) -> None:
        self.models = find_safety_models(self.training_env)
        if self._restored_model is not None:
            for model in self.models:
                model.load_state_dict(self._restored_model["state_dict"])
                model.margin = self._restored_model["margin"].copy()
                model.margin_level = self._restored_model["margin_level"]
            self._restored_model = None
        if self.trigger_alpha is not None and self.trigger is None:
            model = self.models[0]
            self.trigger = MarginTrigger(
                model.num_constraints, self._level(), self.trigger_window, self.trigger_alpha, min(100, self.trigger_window)
            )
        n_envs = self.training_env.num_envs
        if self.model.num_timesteps > 0 and len(self._pending) == n_envs:
            return  # a later ``learn`` call that continues the episodes: the recorded states still hold
        # SB3 has just reset the envs: the first states and their constraint values
        vec_normalize = self.model.get_vec_normalize_env()
        obs = self._layer_obs(self.model._last_obs if vec_normalize is None else self.model._last_original_obs)
        infos = self.training_env.unwrapped.reset_infos
        self._pending = [(obs[i], constraint_values(infos[i], f"reset info of env {i}")) for i in range(n_envs)]

    def _layer_obs(self, obs: Any) -> np.ndarray:
        """
        :return: the observations the layer saw: without the constraint values that ``ConstraintObservationWrapper``
            appends after them
        """
        return np.asarray(obs, dtype=np.float32)[..., : self.models[0].obs_dim]

    def _on_step(self) -> bool:
        vec_normalize = self.model.get_vec_normalize_env()
        new_obs = self._layer_obs(self.locals["new_obs"] if vec_normalize is None else vec_normalize.get_original_obs())
        dones = self.locals["dones"]
        for i, info in enumerate(self.locals["infos"]):
            if ACTION_EXECUTED not in info:
                raise KeyError(
                    f"the step info of env {i} has no '{ACTION_EXECUTED}': the refit needs the safety layer's infos"
                )
            obs, constraints = self._pending[i]
            next_constraints = constraint_values(info, f"step info of env {i}")
            self._window.append(obs, np.asarray(info[ACTION_EXECUTED], dtype=np.float32), constraints, next_constraints)
            if self.trigger is not None and SAFETY_PREDICTED_CONSTRAINT_VALUES in info:
                self._test_margin(next_constraints, info[SAFETY_PREDICTED_CONSTRAINT_VALUES])
            if dones[i]:
                next_constraints = constraint_values(self.training_env.unwrapped.reset_infos[i], f"reset info of env {i}")
            self._pending[i] = (new_obs[i], next_constraints)
        self._since_refit += len(dones)
        if len(self._window) >= self.min_samples:
            if self._since_refit >= self.refit_freq:
                self.refit(triggered=False)
            elif self._triggered and self._since_refit >= self.min_refit_gap:
                self.refit(triggered=True)
        return True

    def _test_margin(self, next_constraints: np.ndarray, predicted: np.ndarray) -> None:
        """
        :param next_constraints: ``c(s')`` of a step
        :param predicted: the layer's prediction of it, at the step
        """
        assert self.trigger is not None
        model = self.models[0]
        exceeded = next_constraints - predicted > model.margin[: model.num_constraints]
        self._triggered |= self.trigger.update(exceeded)
        self.logger.record("safety/margin_exceedance", self.trigger.exceedance)

    def _level(self) -> float:
        """:return: the level of the margin the refits calibrate"""
        return self.margin_level or self.models[0].margin_level or MARGIN_LEVEL

    def recent_transitions(self) -> Transitions:
        """:return: the kept transitions, with only the one-step rows valid"""
        if not len(self._window):
            raise ValueError("no transitions kept yet: the refit needs the callback to have seen training steps")
        model = self.models[0]
        obs, actions, constraints, next_constraints = self._window.columns()
        n, k = constraints.shape
        valid = np.zeros((n, model.num_outputs), dtype=bool)
        valid[:, :k] = True
        padded = np.zeros((n, model.num_outputs))
        padded[:, :k] = next_constraints
        return Transitions(obs.reshape(n, -1), actions.reshape(n, -1), constraints, padded, valid, num_episodes=0)

    def refit(self, triggered: bool = False) -> dict[str, float]:
        """
        Fine-tune the model on the kept transitions and recalibrate its one-step margin.

        :param triggered: the refit's reason: the trigger (else the period or a call), logged
        :return: the logged values of this refit
        """
        start = time.perf_counter()
        self._since_refit, self._triggered = 0, False
        model, data = self.models[0], self.recent_transitions()
        train, test = data.split(self.test_fraction, seed=self.seed + len(self.history))
        k = model.num_constraints
        before = min(evaluate_fit(model, test)[1][:k])
        rescaled = model.restandardise(train.observations)
        generator = th.Generator().manual_seed(self.seed + len(self.history))
        train_safety_model(model, train, self.epochs, self.batch_size, self.learning_rate, generator, False)
        level = self._level()
        model.margin = calibrate_margin(model, test, level, rows=range(k), near=self.margin_near)
        model.margin_level = level
        if self.trigger is not None:
            self.trigger.reset(level)
        for other in self.models[1:]:
            other.load_state_dict(model.state_dict())
            other.margin, other.margin_level = model.margin.copy(), level
            other.invalidate_cache()
        record = {
            "safety/model_r2": min(evaluate_fit(model, test)[1][:k]),
            "safety/model_r2_before": before,
            "safety/margin": float(model.margin[:k].max()),
            "safety/refit_samples": float(len(data)),
            "safety/refit_rescaled": float(rescaled),
            "safety/refit_triggered": float(triggered),
            "safety/refit_seconds": time.perf_counter() - start,
        }
        for key, value in record.items():
            self.logger.record(key, value)
        self.history.append({**record, "timesteps": float(self.num_timesteps)})
        if self.verbose >= 1:
            print(
                f"refit on {len(data)} transitions: R2 {before:.4f} -> {record['safety/model_r2']:.4f}, margin "
                f"{record['safety/margin']:.4g}"
            )
        return record
