"""Shared machinery of the constrained envs: action checks, constraint values, the info dict and random starts."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sb3_safety_layer.info_keys import BOUNDARY_DISTANCE
from sb3_safety_layer.infos import StepInfo, constraint_info

#: Bound of every action coordinate: actions live in ``Box(-ACTION_BOUND, ACTION_BOUND, (d,))``.
ACTION_BOUND = 1.0
#: The only key ``reset(options=...)`` understands.
RANDOM_START = "random_start"


def parse_random_start(options: dict[str, Any] | None) -> bool:
    """
    Read the ``random_start`` flag of ``reset(options=...)``.

    :param options: the ``options`` passed to ``reset``; ``None`` and ``{}`` mean the default start
    :return: whether to start from a uniformly random feasible state
    """
    if not options:
        return False
    unknown = set(options) - {RANDOM_START}
    if unknown:
        raise ValueError(f"expected reset options with the key '{RANDOM_START}' only, got unknown keys {sorted(unknown)}")
    flag = options.get(RANDOM_START, False)
    if not isinstance(flag, bool | np.bool_):
        raise ValueError(f"expected a bool for options['{RANDOM_START}'], got {flag!r}")
    return bool(flag)


def float32_box(low: Sequence[float], high: Sequence[float]) -> spaces.Box:
    """
    A float32 ``Box`` whose bounds are rounded outwards, so that every float64 value in ``[low, high]``
    still lies inside once cast to float32.

    :param low: lower bounds (``-inf`` allowed)
    :param high: upper bounds (``inf`` allowed)
    :return: the observation space
    """
    low32 = np.nextafter(np.asarray(low, dtype=np.float32), np.float32(-np.inf))
    high32 = np.nextafter(np.asarray(high, dtype=np.float32), np.float32(np.inf))
    return spaces.Box(low32, high32, dtype=np.float32)


def check_range(name: str, value: Sequence[float], low: float, high: float) -> tuple[float, float]:
    """
    Validate a finite ``(lo, hi)`` pair that must satisfy ``low <= lo <= hi <= high``.

    :param name: argument name, for the error message
    :param value: the pair given
    :param low: smallest allowed ``lo``
    :param high: largest allowed ``hi``
    :return: the pair as floats
    """
    if len(value) != 2 or not all(map(math.isfinite, value)) or not low <= value[0] <= value[1] <= high:
        raise ValueError(f"expected {name} = (lo, hi) with {low} <= lo <= hi <= {high}, got {value!r}")
    return float(value[0]), float(value[1])


def check_positive(name: str, value: float, allow_zero: bool = False) -> float:
    """
    Validate a finite positive (or non-negative) scalar.

    :param name: argument name, for the error message
    :param value: the value given
    :param allow_zero: accept 0 as well
    :return: the value as a float
    """
    if not math.isfinite(value) or value < 0.0 or (value == 0.0 and not allow_zero):
        expected = "a finite value >= 0" if allow_zero else "a finite value > 0"
        raise ValueError(f"expected {name} to be {expected}, got {value!r}")
    return float(value)


def check_int(name: str, value: int, minimum: int) -> int:
    """
    Validate an integer argument.

    :param name: argument name, for the error message
    :param value: the value given
    :param minimum: smallest allowed value
    :return: the value as an int
    """
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < minimum:
        raise ValueError(f"expected {name} to be an integer >= {minimum}, got {value!r}")
    return int(value)


def check_damping(value: float) -> float:
    """
    Validate a velocity damping factor.

    :param value: the factor given
    :return: the factor as a float, in (0, 1]
    """
    if not 0.0 < value <= 1.0:
        raise ValueError(f"expected damping in (0, 1], got {value!r}")
    return float(value)


class ConstrainedEnv(gym.Env[np.ndarray, np.ndarray]):
    """
    Base of the envs of Dalal et al. 2018: a CMDP with ``K`` state-wise constraints ``c_i(s) <= 0``.

    The feasible region is bounded by ``K`` faces; ``c_i(s) = margin - d_i(s)`` with ``d_i`` the signed
    distance to face ``i`` (positive inside), so the slack ``margin`` is folded in and ``<= 0`` is safe.
    Leaving the region (some ``d_i < 0``) is a violation: ``cost = 1``, ``terminated = True``.

    Actions are checked: a NaN or infinite action, or one whose shape is not ``(d,)``, raises ``ValueError``;
    a finite action outside ``[-1, 1]^d`` is clipped to the box.

    Every ``info`` (reset and step) carries ``constraint_values`` (float64 ``(K,)``), ``cost`` (float),
    ``constraint_violation`` (bool), ``episode_cost`` (float), ``episode_violations`` (int) and
    ``boundary_distance`` (float, distance to the nearest face of the feasible region, negative outside).

    Subclasses set ``num_constraints``, ``observation_space``, ``margin`` and implement ``_reset_state``,
    ``_advance``, ``_face_distances``, ``_observation`` and ``_render_frame``.

    :param action_dim: size ``d`` of the action
    :param margin: the slack: distance to the region's faces that the constraints keep
    :param render_mode: ``None`` or ``"rgb_array"``
    """

    metadata: dict[str, Any] = {"render_modes": ["rgb_array"], "render_fps": 10}  # noqa: RUF012 (as gymnasium.Env)
    num_constraints: int

    def __init__(self, action_dim: int, margin: float, render_mode: str | None = None) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"expected render_mode in {[None, *self.metadata['render_modes']]}, got {render_mode!r}")
        self.render_mode = render_mode
        self.margin = check_positive("margin", margin, allow_zero=True)
        self.action_space = spaces.Box(-ACTION_BOUND, ACTION_BOUND, (action_dim,), np.float32)
        self._action_shape = (action_dim,)
        self._episode_cost = 0.0
        self._episode_violations = 0

    # ------------------------------------------------------------------ gymnasium API

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        """
        Start an episode: the default start of the env, or a uniformly random feasible state.

        :param seed: seed of ``self.np_random``
        :param options: ``{"random_start": True}`` for a uniformly random feasible start
        :return: the first observation and its info
        """
        super().reset(seed=seed)
        random_start = parse_random_start(options)
        self._episode_cost = 0.0
        self._episode_violations = 0
        self._reset_state(random_start)
        distances = self._face_distances()
        return self._observation(), self._info(distances, min(distances), False)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """
        Apply one decision. A step that both reaches the goal and leaves the region counts as a violation
        only: cost 1, reward 0, no success.

        :param action: an array-like of shape ``(d,)``, finite; clipped to ``[-1, 1]``
        :return: observation, reward, terminated, truncated (always ``False``: the time limit is a wrapper), info
        """
        reward, success = self._advance(self._check_action(action))
        distances = self._face_distances()
        nearest = min(distances)
        violation = nearest < 0.0
        if violation:
            reward = 0.0 if success else reward
            success = False
            self._episode_cost += 1.0
            self._episode_violations += 1
        return self._observation(), reward, violation or success, False, self._info(distances, nearest, violation)

    def render(self) -> np.ndarray | None:
        """
        Draw the scene with numpy.

        :return: an ``(H, W, 3)`` uint8 image in ``"rgb_array"`` mode, else ``None``
        """
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; make the env with render_mode='rgb_array'")
            return None
        return self._render_frame()

    # ------------------------------------------------------------------ constraints

    def constraint_values(self) -> np.ndarray:
        """
        The constraint values ``c_i(s) = margin - d_i(s)``, ``<= 0`` is safe.

        :return: a new float64 array of shape ``(K,)``
        """
        margin = self.margin
        return np.array([margin - d for d in self._face_distances()])

    def boundary_distance(self) -> float:
        """
        Distance to the nearest face of the feasible region (not of the safety band).

        :return: the distance, negative outside the region
        """
        return min(self._face_distances())

    # ------------------------------------------------------------------ helpers

    def _check_action(self, action: Any) -> list[float]:
        """
        Validate an action and clip it to the action box.

        :param action: the action given to ``step``
        :return: the clipped action as a list of Python numbers
        """
        array = np.asarray(action)
        if array.shape != self._action_shape:
            raise ValueError(f"expected action of shape {self._action_shape}, got {array.shape}")
        values = array.tolist()
        hi = ACTION_BOUND
        try:
            # Fast path: a NaN or inf makes the sum non-finite (an overflowing sum only sends us to the slow path).
            if math.isfinite(sum(values)) and -hi <= min(values) and max(values) <= hi:
                return values
        except TypeError:
            raise ValueError(f"expected a numeric action, got dtype {array.dtype}: {array}") from None
        if not all(map(math.isfinite, values)):
            raise ValueError(f"action contains NaN or inf: {array}")
        return [min(hi, max(-hi, float(v))) for v in values]

    def _info(self, distances: list[float], nearest: float, violation: bool) -> StepInfo:
        """
        The info dict of a reset or step.

        :param distances: signed distances to the faces of the feasible region
        :param nearest: the smallest of them, the boundary distance
        :param violation: whether this step left the feasible region
        :return: a new info dict
        """
        margin = self.margin
        values = np.array([margin - d for d in distances])
        info = constraint_info(values, violation, self._episode_cost, self._episode_violations)
        info[BOUNDARY_DISTANCE] = nearest
        return info

    # ------------------------------------------------------------------ to implement

    def _reset_state(self, random_start: bool) -> None:
        """
        Set the state at the start of an episode, drawing only from ``self.np_random``.

        :param random_start: draw a uniformly random feasible state instead of the default start
        """
        raise NotImplementedError

    def _advance(self, action: list[float]) -> tuple[float, bool]:
        """
        Apply the dynamics for one decision.

        :param action: the checked and clipped action
        :return: the reward and whether the goal was reached
        """
        raise NotImplementedError

    def _face_distances(self) -> list[float]:
        """
        Signed distances ``d_i(s)`` to the ``K`` faces of the feasible region, positive inside.

        :return: the ``K`` distances, in constraint order
        """
        raise NotImplementedError

    def _observation(self) -> np.ndarray:
        """
        :return: a new float32 observation
        """
        raise NotImplementedError

    def _render_frame(self) -> np.ndarray:
        """
        :return: an ``(H, W, 3)`` uint8 image of the current state
        """
        raise NotImplementedError
