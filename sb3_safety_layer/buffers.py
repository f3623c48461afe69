"""
Which action the replay buffer learns from. SB3's off-policy algorithms store the policy's action (with its
exploration noise) before ``env.step``; the safety layer then executes a corrected one.

- Policy action (SB3's default): the critic learns ``Q(s, μ(s))`` of the *proposed* action, as the paper does;
  the layer is part of the environment. Right when the layer is always on, at training and at deployment.
- Executed action (:class:`ExecutedActionReplayBuffer` or :class:`ExecutedActionCallback`): the critic learns
  the value of what really happened, which is exact data for off-policy learning. Right when the layer may be
  removed later or when corrections are large; the actor then learns from actions it did not propose.

On-policy algorithms (PPO, A2C) need the log-probability of the stored action under the policy, so they must
keep the policy action: use neither there.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.buffers import NStepReplayBuffer, ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback

from sb3_safety_layer.info_keys import ACTION_EXECUTED


def executed_actions(infos: list[dict[str, Any]], action_space: spaces.Box) -> np.ndarray:
    """
    The executed actions of one vectorised step, rescaled to [-1, 1] as SB3 stores actions.

    :param infos: the step's infos, one per env, each with ``action_executed``
    :param action_space: the env's action space
    :return: array of shape (n_envs, *action_space.shape)
    """
    try:
        actions = np.stack([np.asarray(info[ACTION_EXECUTED], dtype=np.float64) for info in infos])
    except KeyError:
        raise KeyError(
            f"an info has no '{ACTION_EXECUTED}' key: storing the executed action needs the env wrapped in SafetyLayerWrapper"
        ) from None
    actions = actions.reshape(len(infos), *action_space.shape)
    low, high = action_space.low, action_space.high
    return 2.0 * (actions - low) / (high - low) - 1.0


class ExecutedActionReplayBuffer(ReplayBuffer):
    """
    A replay buffer that stores the action the safety layer executed (``info[ACTION_EXECUTED]``, rescaled to
    [-1, 1]) instead of the policy's. Use it with ``replay_buffer_class=ExecutedActionReplayBuffer``.
    """

    def add(
        self,
        obs: np.ndarray,
        next_obs: np.ndarray,
        action: np.ndarray,
        reward: np.ndarray,
        done: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        assert isinstance(self.action_space, spaces.Box)
        super().add(obs, next_obs, executed_actions(infos, self.action_space), reward, done, infos)


class ExecutedActionNStepReplayBuffer(ExecutedActionReplayBuffer, NStepReplayBuffer):
    """
    :class:`ExecutedActionReplayBuffer` with SB3's n-step returns (``NStepReplayBuffer``): the critic's target sums
    the next ``n_steps`` rewards (up to the episode's end) before it bootstraps. Use it with
    ``replay_buffer_class=ExecutedActionNStepReplayBuffer, replay_buffer_kwargs={"n_steps": n, "gamma": gamma}``.
    """


class ExecutedActionCallback(BaseCallback):
    """
    The same as :class:`ExecutedActionReplayBuffer` for configs that can only name callbacks (RL Zoo YAML):
    after each transition is stored, its action in ``model.replay_buffer`` is replaced by the executed one.

    SB3 calls ``on_step`` after ``env.step`` and before storing the transition, so each call rewrites the
    transition of the previous step, and the end of each rollout rewrites the last one.

    :param verbose: verbosity level
    """

    def __init__(self, verbose: int = 0):
        super().__init__(verbose)
        self._pending: list[dict[str, Any]] | None = None

    def _on_training_start(self) -> None:
        if not isinstance(getattr(self.model, "replay_buffer", None), ReplayBuffer):
            raise TypeError(f"ExecutedActionCallback needs an off-policy algorithm with a replay buffer, got {self.model}")
        self._pending = None

    def _on_step(self) -> bool:
        self._rewrite_last()
        self._pending = self.locals["infos"]
        return True

    def _on_rollout_end(self) -> None:
        self._rewrite_last()

    def _rewrite_last(self) -> None:
        if self._pending is None:
            return
        buffer = self.model.replay_buffer  # type: ignore[attr-defined]
        buffer.actions[(buffer.pos - 1) % buffer.buffer_size] = executed_actions(self._pending, buffer.action_space)
        self._pending = None
