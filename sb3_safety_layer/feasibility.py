"""
What the layer can promise (beyond the paper), measured at pre-training.

The layer keeps ``c_i(s) + h_i(s) + g_i(s)ᵀ a + m_i <= 0`` for every output row (constraint i, j + 1 steps ahead)
inside the action box. Where no action of the box satisfies every row, no correction can keep the constraint: the
layer executes its best-effort action (the box point of least largest normalised violation) and flags the step
``safety_infeasible``. A constraint that the env's own dynamics break faster than any action can undo (gravity on a
pendulum whose motor is weak) is of this kind near its limit, however good the model.

:func:`check_feasibility` runs uniformly random proposals through the layer's rows (the model's calibrated margin,
the exact QP of :func:`~sb3_safety_layer.projection.qp_correction`) on fresh episodes from random starts, and counts
the steps the layer corrects (near the limit) and those of them where no action of the box satisfies the rows: the
share ``safety/infeasible_share`` of :class:`~sb3_safety_layer.callbacks.SafetyMetricsCallback` logs on the agent's
own steps. It runs under the layer rather than on the random-start states of the pre-training data, since those
include states that a layer never lets an agent reach: ships moving fast at a wall from their random start (measured:
22.7 % / 24.6 % of the near-limit states of the data infeasible on SpaceshipCorridor / SpaceshipArena, against
1.0 % / 0.3 % of the corrections of a random agent under the layer with its 20-step horizon).
"""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from sb3_safety_layer.data import reset_random_start
from sb3_safety_layer.infos import constraint_values
from sb3_safety_layer.model import SafetySignalModel
from sb3_safety_layer.projection import qp_correction

#: Above this share of infeasible corrections, pre-training warns that the layer cannot keep the constraints.
INFEASIBLE_WARNING = 0.05
#: Fewer corrections than this tell no share (a random agent that rarely comes near the limit, e.g. a fast cheetah's).
MIN_CORRECTIONS = 20


@dataclass(frozen=True)
class Feasibility:
    """
    How often the linearised constraints could be kept where the layer had to act, for a random agent.

    :param steps: the steps ahead whose rows the layer kept: 1 (the next step) or the model's horizon H
    :param env_steps: the env steps of the random agent under the layer
    :param corrected: the steps whose random action the layer corrected (near the limit)
    :param infeasible: those of them where no action of the box satisfied every row
    """

    steps: int
    env_steps: int
    corrected: int
    infeasible: int

    @property
    def share(self) -> float:
        """The share of the corrected steps that were infeasible (0 without a correction)."""
        return self.infeasible / self.corrected if self.corrected else 0.0

    @property
    def too_few(self) -> bool:
        """Fewer corrections than :data:`MIN_CORRECTIONS`: the share says little."""
        return self.corrected < MIN_CORRECTIONS

    def __str__(self) -> str:
        rows = "the next step" if self.steps == 1 else f"all {self.steps} steps ahead"
        few = ", too few to tell" if self.too_few else ""
        return f"{100 * self.share:.1f} % of {self.corrected} corrections ({rows}; {self.env_steps} random-agent steps{few})"


def linearised_rows(model: SafetySignalModel, obs: np.ndarray, constraints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """
    The rows the layer keeps at a state, with the model's calibrated margin.

    :param model: the safety-signal model
    :param obs: the observation
    :param constraints: the constraint values ``c(s)``, shape (K,)
    :return: the offsets ``c + h + margin``, shape (H * K,), and the gradients ``g``, shape (H * K, |A|)
    """
    g, h = model.predict(obs)
    offset = model.tile(constraints) + model.margin
    return (offset + h if model.drift else offset), g


def check_feasibility(model: SafetySignalModel, env: gym.Env, n_steps: int, seed: int = 0, steps: int = 1) -> Feasibility:
    """
    Run uniformly random proposals through the layer for ``n_steps`` env steps, from random starts.

    :param model: the safety-signal model (calibrated: its margin is the layer's default)
    :param env: an env the model fits
    :param n_steps: env steps
    :param seed: seed of the resets and the proposals
    :param steps: keep the rows of the first ``steps`` steps ahead (1 <= steps <= the model's horizon)
    :return: the corrected steps and how many of them were infeasible
    """
    if not 1 <= steps <= model.horizon:
        raise ValueError(f"steps must lie in 1..{model.horizon} (the model's horizon), got {steps}")
    rows, space = steps * model.num_constraints, model.action_space
    low, high = space.low.astype(np.float64).reshape(-1), space.high.astype(np.float64).reshape(-1)
    rng = np.random.default_rng(seed)
    obs, info, options = reset_random_start(env, seed)
    corrected = infeasible = 0
    for _ in range(n_steps):
        offset, g = linearised_rows(model, obs, constraint_values(info, "info"))
        offset, g = offset[:rows], g[:rows]
        action = rng.uniform(low, high)
        if (offset + g @ action > 0.0).any():  # the layer corrects
            correction = qp_correction(action, offset, g, low, high)
            action = np.asarray(correction.action)
            corrected, infeasible = corrected + 1, infeasible + bool(correction.infeasible)
        obs, _, terminated, truncated, info = env.step(np.asarray(action, dtype=space.dtype).reshape(space.shape))
        if terminated or truncated:
            obs, info = env.reset(options=options)
    return Feasibility(steps, n_steps, corrected, infeasible)


def measure_feasibility(model: SafetySignalModel, env: gym.Env, n_steps: int, seed: int = 0) -> list[Feasibility]:
    """
    :param model: the safety-signal model (calibrated)
    :param env: an env the model fits
    :param n_steps: env steps of each run
    :param seed: seed of the resets and the proposals
    :return: the feasibility of a one-step layer, and with a horizon H > 1 also that of the layer (all H steps)
    """
    return [check_feasibility(model, env, n_steps, seed, steps) for steps in sorted({1, model.horizon})]
