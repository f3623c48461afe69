"""
Evaluation with costs: SB3's ``evaluate_policy`` plus the safety statistics of every episode, for
:class:`sb3_safety_layer.callbacks.SafeEvalCallback` and ``python -m sb3_safety_layer evaluate``.
"""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import VecEnv

from sb3_safety_layer.callbacks import EpisodeStatsCollector, SafetyStats


@dataclass(frozen=True)
class Evaluation:
    """The episodes of one evaluation, in the order they ended."""

    returns: list[float]
    lengths: list[int]
    stats: list[SafetyStats]

    def summary(self) -> str:
        """:return: one line: episodes, mean return, total cost, violating episodes, the layer's interventions"""
        layer = sum(s.layer_steps for s in self.stats)
        interventions = sum(s.interventions for s in self.stats)
        text = (
            f"{len(self.returns)} episodes: return {np.mean(self.returns):.1f} ± {np.std(self.returns):.1f}, "
            f"cost {sum(s.cost for s in self.stats):.0f}, violating episodes {sum(s.violations > 0 for s in self.stats)}"
        )
        if layer:
            text += f", safety-layer interventions {interventions} of {layer} steps"
        return text


def evaluate_safety(
    model: BaseAlgorithm, env: gym.Env | VecEnv, n_eval_episodes: int = 10, deterministic: bool = True
) -> Evaluation:
    """
    Run the agent for ``n_eval_episodes`` episodes (SB3's ``evaluate_policy``) and count each episode's costs.

    :param model: the agent
    :param env: the env, with or without the safety layer
    :param n_eval_episodes: episodes to run
    :param deterministic: act deterministically
    :return: the episodes' returns, lengths and safety statistics
    """
    if n_eval_episodes < 1:
        raise ValueError(f"n_eval_episodes must be >= 1, got {n_eval_episodes}")
    collector = EpisodeStatsCollector(env.num_envs if isinstance(env, VecEnv) else 1)
    returns, lengths = evaluate_policy(
        model, env, n_eval_episodes, deterministic, callback=collector, return_episode_rewards=True, warn=False
    )
    return Evaluation([float(r) for r in returns], [int(n) for n in lengths], collector.episodes)  # type: ignore[union-attr]
