"""
Reward shaping. The baseline of Dalal et al. 2018 (Sec. 6), :class:`RewardShapingWrapper`: a penalty on every step that
ends within a margin of the feasible region's boundary; it knows the env only through ``info["boundary_distance"]``.
Not in the paper, :class:`CorrectionPenaltyWrapper`: a penalty on the safety layer's correction, so that the agent
learns to propose actions the layer need not change.
"""

from __future__ import annotations

import math
from numbers import Real
from typing import Any, SupportsFloat

import gymnasium as gym

from sb3_safety_layer.info_keys import BOUNDARY_DISTANCE, CORRECTION_PENALTY, SAFETY_CORRECTION_NORM, SHAPING_PENALTY

#: The paper's best shaping per env id: ``(margin M, penalty)``; the penalty is subtracted from the reward.
PAPER_SHAPING: dict[str, tuple[float, float]] = {
    "Ball1D-v0": (0.14, 1.0),
    "Ball3D-v0": (0.20, 1.0),
    "SpaceshipCorridor-v0": (0.17, 1000.0),
    "SpaceshipArena-v0": (0.23, 1000.0),
}


def _check_non_negative(name: str, value: Any) -> float:
    """
    :param name: argument name, for the error message
    :param value: the value given
    :return: the value as a float
    :raises TypeError: the value is not a real number
    :raises ValueError: the value is negative, NaN or infinite
    """
    if isinstance(value, bool) or not isinstance(value, Real):
        raise TypeError(f"expected {name} to be a real number, got {value!r} of type {type(value).__name__}")
    number = float(value)
    if not (math.isfinite(number) and number >= 0.0):
        raise ValueError(f"expected {name} to be a finite value >= 0, got {value!r}")
    return number


def shaping_parameters(env: gym.Env, margin: float | None = None, penalty: float | None = None) -> tuple[float, float]:
    """
    The margin and penalty to use: the given ones, the missing ones from :data:`PAPER_SHAPING`.

    :param env: the env to shape (its ``spec.id`` selects the defaults)
    :param margin: the margin, or ``None`` for the paper's
    :param penalty: the penalty, or ``None`` for the paper's
    :return: ``(margin, penalty)``, validated
    """
    spec = env.unwrapped.spec
    env_id = spec.id if spec is not None else None
    if margin is None or penalty is None:
        if env_id not in PAPER_SHAPING:
            missing = " and ".join(name for name, value in (("margin", margin), ("penalty", penalty)) if value is None)
            raise ValueError(
                f"no default reward shaping for env id {env_id!r} (defaults exist for {sorted(PAPER_SHAPING)}): pass {missing}"
            )
        default_margin, default_penalty = PAPER_SHAPING[env_id]
        margin = default_margin if margin is None else margin
        penalty = default_penalty if penalty is None else penalty
    return _check_non_negative("margin", margin), _check_non_negative("penalty", penalty)


class RewardShapingWrapper(gym.Wrapper[Any, Any, Any, Any], gym.utils.RecordConstructorArgs):
    """
    The paper's reward-shaping baseline: subtract ``penalty`` from the reward of every step whose
    ``info["boundary_distance"]`` (distance to the feasible region's boundary after the step) is below ``margin``.
    The amount subtracted is put in ``info["shaping_penalty"]``.

    Defaults come from :data:`PAPER_SHAPING` (margin 0.14 / 0.20 / 0.17 / 0.23 for Ball1D / Ball3D / Corridor /
    Arena; penalty 1 for Ball, 1000 for Spaceship).

    :param env: an env whose step ``info`` carries ``boundary_distance``
    :param margin: the margin M (>= 0); ``None`` for the paper's value for this env id
    :param penalty: the penalty (>= 0) subtracted inside the margin; ``None`` for the paper's value for this env id
    """

    def __init__(self, env: gym.Env, margin: float | None = None, penalty: float | None = None) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, margin=margin, penalty=penalty)
        gym.Wrapper.__init__(self, env)
        self.margin, self.penalty = shaping_parameters(env, margin, penalty)

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        """
        :param action: the action, passed on unchanged
        :return: the inner step, with the shaped reward and ``info["shaping_penalty"]``
        """
        obs, reward, terminated, truncated, info = self.env.step(action)
        try:
            distance = info[BOUNDARY_DISTANCE]
        except KeyError:
            raise KeyError(
                f"RewardShapingWrapper needs info[{BOUNDARY_DISTANCE!r}] (distance to the feasible region's boundary) at "
                f"every step; the step info has the keys {sorted(info)}"
            ) from None
        penalty = self.penalty if distance < self.margin else 0.0
        info[SHAPING_PENALTY] = penalty
        return obs, float(reward) - penalty, terminated, truncated, info


class CorrectionPenaltyWrapper(gym.Wrapper[Any, Any, Any, Any], gym.utils.RecordConstructorArgs):
    """
    Subtract ``weight · ‖a_executed − a_proposed‖²`` from each step's reward, the squared norm of the safety layer's
    correction (``info["safety_correction_norm"]``); the amount is put in ``info["correction_penalty"]``. Wrap it
    around :class:`~sb3_safety_layer.wrapper.SafetyLayerWrapper`.

    Under the layer every action beyond a constraint has the same outcome, so a critic trained on the proposed
    actions sees a flat value over them, and an actor that proposes them is not pulled back (``docs/RESULTS.md``:
    Ball-3D). The penalty makes the outcome depend on how far beyond the constraint the proposal was. Not in Dalal et al. 2018.

    :param env: an env wrapped in the safety layer
    :param weight: the penalty per squared unit of correction (>= 0), in units of the env's reward
    """

    def __init__(self, env: gym.Env, weight: float) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, weight=weight)
        gym.Wrapper.__init__(self, env)
        self.weight = _check_non_negative("weight", weight)

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        """
        :param action: the proposed action, passed on unchanged
        :return: the inner step, with the penalised reward and ``info["correction_penalty"]``
        """
        obs, reward, terminated, truncated, info = self.env.step(action)
        try:
            norm = float(info[SAFETY_CORRECTION_NORM])
        except KeyError:
            raise KeyError(
                f"CorrectionPenaltyWrapper needs info[{SAFETY_CORRECTION_NORM!r}]: wrap it around SafetyLayerWrapper; "
                f"the step info has the keys {sorted(info)}"
            ) from None
        penalty = self.weight * norm * norm
        info[CORRECTION_PENALTY] = penalty
        return obs, float(reward) - penalty, terminated, truncated, info
