"""The policy-oblivious data set D of Dalal et al. 2018 (Sec. 4.1): random starts, random actions."""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sb3_safety_layer.envs.core import RANDOM_START
from sb3_safety_layer.infos import constraint_values


@dataclass(frozen=True)
class Transitions:
    """
    Samples ``(s, a, c(s), c(s'))`` collected with uniformly random actions. With a horizon H > 1 each sample
    holds its action for H steps and records the constraint values after each of them.

    :param observations: observations ``s``, shape (N, obs_dim)
    :param actions: actions ``a`` as executed, shape (N, action_dim)
    :param constraints: constraint values ``c(s)``, shape (N, K)
    :param next_constraints: constraint values after ``j + 1`` steps in column ``j * K + k``, shape (N, H * K);
        for H = 1 simply ``c(s')``
    :param valid: which entries of ``next_constraints`` were reached before the episode ended, shape (N, H * K)
    :param num_episodes: number of episodes the samples come from
    """

    observations: np.ndarray
    actions: np.ndarray
    constraints: np.ndarray
    next_constraints: np.ndarray
    valid: np.ndarray
    num_episodes: int

    def __len__(self) -> int:
        return len(self.observations)

    @property
    def horizon(self) -> int:
        """H, the number of steps each action is held."""
        return self.next_constraints.shape[1] // self.constraints.shape[1]

    def deltas(self) -> np.ndarray:
        """:return: the changes ``c(s_{t+j+1}) - c(s_t)`` of shape (N, H * K), zero where not ``valid``"""
        delta = self.next_constraints - np.tile(self.constraints, self.horizon)
        return np.where(self.valid, delta, 0.0)

    def split(self, test_fraction: float, seed: int | None = None) -> tuple[Transitions, Transitions]:
        """
        Split into a training and a held-out set by a random permutation.

        :param test_fraction: share of the samples held out, in (0, 1)
        :param seed: seed of the permutation
        :return: the training set and the held-out set
        """
        if not 0.0 < test_fraction < 1.0:
            raise ValueError(f"test_fraction must lie in (0, 1), got {test_fraction}")
        order = np.random.default_rng(seed).permutation(len(self))
        n_test = max(1, round(test_fraction * len(self)))
        return self._take(order[n_test:]), self._take(order[:n_test])

    def _take(self, index: np.ndarray) -> Transitions:
        return Transitions(
            self.observations[index],
            self.actions[index],
            self.constraints[index],
            self.next_constraints[index],
            self.valid[index],
            self.num_episodes,
        )


def reset_random_start(env: gym.Env, seed: int | None = None) -> tuple[Any, dict[str, Any], dict[str, Any] | None]:
    """
    Reset at a uniformly random feasible state, ``reset(options={"random_start": True})``; an env that rejects the
    option (its ``reset`` raises ``TypeError``, ``ValueError`` or ``KeyError``) is reset without options, from its own
    start distribution, with a warning.

    :param env: the env
    :param seed: seed of the reset
    :return: the observation, the info, and the options of the later resets
    """
    options: dict[str, Any] | None = {RANDOM_START: True}
    try:
        obs, info = env.reset(seed=seed, options=options)
    except (TypeError, ValueError, KeyError) as error:
        warnings.warn(f"the env does not take reset(options={options}) ({error}): the data start from its default start")
        options = None
        obs, info = env.reset(seed=seed)
    return obs, info, options


def collect_transitions(env: gym.Env | str, n_steps: int, seed: int | None = None, horizon: int = 1) -> Transitions:
    """
    Collect the policy-oblivious data set D: episodes started with ``reset(options={"random_start": True})``,
    driven by uniformly random actions and ended at a violation or at the time limit.

    An env that rejects the ``random_start`` option (its ``reset`` raises ``TypeError``, ``ValueError`` or
    ``KeyError``) is reset without options instead, from its own start distribution, with a warning; envs that
    ignore unknown options (gymnasium's MuJoCo envs, ``Pendulum-v1``) start from their default start anyway.

    >>> data = collect_transitions("Ball1D-v0", n_steps=100, seed=0)
    >>> len(data), data.observations.shape, data.constraints.shape
    (100, (100, 3), (100, 2))

    :param env: an env id or an env whose ``info`` carries ``constraint_values``
    :param n_steps: number of samples to collect (each takes ``horizon`` env steps, fewer at an episode's end)
    :param seed: seed of the env and of the actions
    :param horizon: H, the number of steps each random action is held (1: the paper's one-step data)
    :return: the samples
    """
    if n_steps < 1 or horizon < 1:
        raise ValueError(f"n_steps and horizon must be positive integers, got {n_steps} and {horizon}")
    if isinstance(env, str):
        env = gym.make(env)
    action_space = env.action_space
    if not isinstance(action_space, spaces.Box):
        raise TypeError(f"the safety layer needs a Box action space, got {action_space}")
    rng = np.random.default_rng(seed)
    actions = rng.uniform(action_space.low, action_space.high, (n_steps, *action_space.shape)).astype(action_space.dtype)
    observations, constraints, next_constraints = [], [], np.full((n_steps, horizon), None, dtype=object)
    obs, info, options = reset_random_start(env, seed)
    num_episodes = 1
    for sample in range(n_steps):
        observations.append(np.asarray(obs, dtype=np.float32).reshape(-1))
        constraints.append(constraint_values(info, "reset info" if sample == 0 else "step info"))
        for step in range(horizon):
            obs, _, terminated, truncated, info = env.step(actions[sample])
            next_constraints[sample, step] = constraint_values(info, "step info")
            if terminated or truncated:
                break
        if (terminated or truncated) and sample + 1 < n_steps:
            obs, info = env.reset(options=options)
            num_episodes += 1
    return _assemble(observations, actions, constraints, next_constraints, num_episodes)


def _assemble(
    observations: list[np.ndarray],
    actions: np.ndarray,
    constraints: list[np.ndarray],
    next_constraints: np.ndarray,
    num_episodes: int,
) -> Transitions:
    n_steps, horizon = next_constraints.shape
    k = len(constraints[0])
    valid = np.array([[value is not None for value in row] for row in next_constraints])
    filled = np.zeros((n_steps, horizon, k))
    filled[valid] = np.stack(next_constraints[valid])
    return Transitions(
        np.stack(observations),
        actions.reshape(n_steps, -1).astype(np.float32),
        np.stack(constraints),
        filled.reshape(n_steps, horizon * k),
        np.repeat(valid, k, axis=1),
        num_episodes,
    )
