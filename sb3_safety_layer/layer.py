"""
The safety layer of Dalal et al. 2018 (Sec. 4.2): :class:`SafetyLayer` corrects proposed actions with the
safety-signal model's linearised constraints and the action box, one array operation for a batch of envs. Both
wrappers (:mod:`sb3_safety_layer.wrapper`) and the policies whose actor ends in the layer use it.

It imports only the model and the solver: a model comes ready-made, from a file, or from a named source of
:data:`MODEL_SOURCES` (``"auto"``: pre-train and cache), imported on first use, so that the per-step runtime
imports no pre-training or training code.
"""

from __future__ import annotations

import math
import pkgutil
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env import VecEnv

from sb3_safety_layer.active_set import correct_in_place, solve_one
from sb3_safety_layer.info_keys import (
    ACTION_EXECUTED,
    ACTION_PROPOSED,
    SAFETY_ACTIVE_CONSTRAINTS,
    SAFETY_CORRECTION_NORM,
    SAFETY_INFEASIBLE,
    SAFETY_INTERVENED,
    SAFETY_PREDICTED_CONSTRAINT_VALUES,
    SAFETY_SOLVE_TIME,
)
from sb3_safety_layer.model import SafetySignalModel
from sb3_safety_layer.projection import all_finite, feasible_sample, needs_correction

MODES = ("qp", "dalal")
_FLOAT64 = np.dtype(np.float64)


def check_margin(margin: float | Sequence[float], model: SafetySignalModel) -> np.ndarray:
    """
    Turn a ``margin=`` argument into one value per output row of ``model``.

    :param margin: one value for every row, one per constraint (repeated over the horizon), or one per output row
    :param model: the safety-signal model
    :return: the margin, float64 (H * K,)
    :raises ValueError: a negative or non-finite value, or a length that is neither 1, K nor H * K
    """
    values = np.array(margin, dtype=np.float64).reshape(-1)
    if not np.all(np.isfinite(values)) or np.any(values < 0.0):
        raise ValueError(f"margin must be finite and >= 0, got {margin!r}")
    k, rows = model.num_constraints, model.num_outputs
    if values.size == 1:
        return np.full(rows, values[0])
    if values.size == k:
        return model.tile(values)
    if values.size == rows:
        return values
    raise ValueError(f"margin must be a float, K = {k} values or H * K = {rows} values, got {values.size} values")


class LayerStep(NamedTuple):
    """
    One step of the layer for a batch, what its infos report.

    :param proposed: the proposed actions (B, d), float64
    :param executed: the executed actions (B, d), float64, finite and inside the box
    :param predicted: the model's prediction of the next constraint values at the executed actions (B, K)
    :param corrected: the samples that needed a correction
    :param counts: their numbers of active rows
    :param flags: their infeasibility flags
    :param seconds: each sample's share of the correction's time
    """

    proposed: np.ndarray
    executed: np.ndarray
    predicted: np.ndarray
    corrected: list[int]
    counts: list[int]
    flags: list[bool]
    seconds: float


class SafetyLayer:
    """
    The action correction shared by both wrappers: ``a* = argmin ½‖a − μ(s)‖²`` subject to the linearised
    constraints ``c_i(s) + h_i(s) + g_i(s)ᵀ a <= -margin`` (Eq. (4)-(6) of Dalal et al. 2018), and the action box.

    A batch of envs is one array operation (:meth:`step_batch`): one model pass, one feasibility test, then only the
    samples that need a correction go to :func:`~sb3_safety_layer.active_set.correct_in_place` (a few one by one to the
    closed form of one active row, daqp for what it leaves; more as one batch). One env's step (:meth:`correct_one`)
    answers the common case on the spot and corrects with :func:`~sb3_safety_layer.active_set.solve_one` (that closed
    form on Python floats, else daqp).

    >>> import numpy as np
    >>> from gymnasium import spaces
    >>> from sb3_safety_layer import SafetySignalModel
    >>> from sb3_safety_layer.info_keys import LAYER_KEYS
    >>> box = spaces.Box(-1.0, 1.0, (2,), np.float32)
    >>> layer = SafetyLayer(SafetySignalModel(box, box, num_constraints=1), box)
    >>> action, (info,) = layer.correct(np.zeros(2), np.array([-1.0]), np.array([0.5, 0.5]))
    >>> sorted(info) == sorted(LAYER_KEYS) and bool(np.all(np.abs(action) <= 1.0))
    True

    :param safety_model: the pre-trained safety-signal model
    :param action_space: the inner env's action space
    :param mode: ``"qp"`` for the exact solution with every constraint and the action bounds, or ``"dalal"``
        for the paper's closed form (Eq. (8)-(9): the single largest multiplier), followed by clipping
    :param margin: extra slack (>= 0) demanded of the linearised constraints: None for the model's calibrated
        margin (``safety_model.margin``, read at every step, so a refit's new margin applies at once), one value for
        every row, one per constraint, or one per output row (constraint i, j + 1 steps ahead at ``j * K + i``)
    :param soft_weight: ``"qp"`` mode, steps where no action satisfies every row: None (default) for the box point
        nearest to μ among those of least largest violation (a hard constraint's answer), or the weight (> 0) of an
        L1 penalty on the violations (see :func:`~sb3_safety_layer.projection.qp_correction`)
    """

    def __init__(
        self,
        safety_model: SafetySignalModel,
        action_space: spaces.Box,
        mode: str = "qp",
        margin: float | Sequence[float] | None = None,
        soft_weight: float | None = None,
    ):
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        if soft_weight is not None and not soft_weight > 0:
            raise ValueError(f"soft_weight must be None or > 0, got {soft_weight!r}")
        if safety_model.action_dim != int(np.prod(action_space.shape)):
            raise ValueError(
                f"the safety-signal model acts on {safety_model.action_dim} action dimensions, "
                f"the action space is {action_space}"
            )
        self.model = safety_model
        self.action_space = action_space
        self.mode = mode
        self.soft_weight = soft_weight
        self._margin = None if margin is None else check_margin(margin, safety_model)
        self._low = action_space.low.astype(np.float64).reshape(-1)
        self._high = action_space.high.astype(np.float64).reshape(-1)
        self._bounds = self._low.tolist(), self._high.tolist()  # for one sample's feasibility test on Python floats
        self._flat = len(action_space.shape) == 1

    @property
    def margin(self) -> np.ndarray:
        """The margin of each output row in use: the given one, or the model's calibrated one."""
        return self.model.margin if self._margin is None else self._margin

    def check_action(self, action: Any, batch_shape: tuple[int, ...] = ()) -> np.ndarray:
        """
        The one check of the proposed actions, where they enter the layer (a wrapper's ``step``).

        :param action: the proposed action(s)
        :param batch_shape: leading dimensions expected before the action's own shape: () for one env's, (B,) for a VecEnv's
        :return: a float64 copy of the action(s) as a batch (B, d), B = 1 without ``batch_shape``
        :raises ValueError: the action has the wrong shape or is not finite
        """
        proposed = np.array(action, dtype=np.float64)
        expected = (*batch_shape, *self.action_space.shape)
        if proposed.shape != expected:
            raise ValueError(f"expected an action of shape {expected}, got {proposed.shape}")
        if not all_finite(proposed):
            raise ValueError(f"the proposed action contains NaN or inf: {action}")
        return proposed if self._flat and len(batch_shape) == 1 else proposed.reshape(math.prod(batch_shape), -1)

    def check_one(self, action: Any) -> np.ndarray:
        """
        :meth:`check_action` for one env's action.

        :param action: the proposed action
        :return: a float64 copy, flat (d,)
        :raises ValueError: the action has the wrong shape or is not finite
        """
        proposed = np.array(action, dtype=np.float64)
        if proposed.shape != self.action_space.shape:
            raise ValueError(f"expected an action of shape {self.action_space.shape}, got {proposed.shape}")
        if not all_finite(proposed):
            raise ValueError(f"the proposed action contains NaN or inf: {action}")
        return proposed if self._flat else proposed.reshape(-1)

    def correct_one(self, obs: np.ndarray, constraints: np.ndarray, proposed: np.ndarray) -> tuple[np.ndarray, dict[str, Any]]:
        """
        The layer's step for one env (trusted inputs): :meth:`correct_batch` for a batch of one, with the common
        case (nothing to correct) answered on the spot.

        :param obs: the observation as a batch of one (1, obs_dim), float64
        :param constraints: the constraint values (K,), float64
        :param proposed: the checked proposed action (d,), float64
        :return: the executed action (d,), float64, finite and inside the box, and the step's info entries
        """
        model, margin = self.model, self.margin
        g, h = model.predict_rows(obs)
        g = g[0]
        start = time.perf_counter()
        offset = model.tile(constraints) + margin
        if h is not None:
            offset += h[0]
        values = g @ proposed
        values += offset
        if feasible_sample(values, proposed.tolist(), *self._bounds):
            executed, distance, count, flag = proposed.copy(), 0.0, 0, False
        else:
            executed, values, count, flag = solve_one(
                proposed, offset, g, values, self._low, self._high, self.mode, self.soft_weight
            )
            distance = math.dist(executed.tolist(), proposed.tolist())
        seconds = time.perf_counter() - start
        k = model.num_constraints  # the next step's prediction: the first K outputs
        prediction = values - margin if model.horizon == 1 else values[:k] - margin[:k]
        return executed, self._info(proposed, executed, prediction, distance, count, flag, seconds)

    def to_space_one(self, executed: np.ndarray) -> np.ndarray:
        """
        :param executed: one executed action (d,), float64, inside the box
        :return: the same in the action space's dtype and shape, a new array
        """
        action = executed.astype(self.action_space.dtype)
        return action if self._flat else action.reshape(self.action_space.shape)

    def correct(
        self, obs: np.ndarray, constraints: np.ndarray, proposed: np.ndarray
    ) -> tuple[np.ndarray, list[dict[str, Any]]]:
        """
        Correct one action or a batch of them (trusted: see :meth:`check_action`).

        :param obs: observation(s), shape (obs_dim,) or (B, obs_dim)
        :param constraints: current constraint values ``c(s)``, shape (K,) or (B, K)
        :param proposed: checked proposed action(s), shape (d,) or (B, d), float64
        :return: the executed action(s) in the action space's shape and dtype, finite and inside its box, and the
            info entries of each sample (one dict for one action); ``safety_solve_time`` is the correction's time,
            shared equally by the samples of a batch
        """
        single = proposed.ndim == 1
        if single:
            obs, constraints, proposed = obs.reshape(1, -1), constraints.reshape(1, -1), proposed.reshape(1, -1)
        executed, infos = self.correct_batch(obs, constraints, proposed)
        action = self.to_space(executed)
        return (action[0] if single else action), infos

    def to_space(self, executed: np.ndarray) -> np.ndarray:
        """
        :param executed: executed actions (B, d), float64, inside the box
        :return: the same in the action space's dtype and shape (B, *shape), a new array (float32 rounding keeps
            them inside the box: its bounds are float32 numbers and rounding is monotonic)
        """
        action = executed.astype(self.action_space.dtype)
        shape = (len(executed), *self.action_space.shape)
        return action if action.shape == shape else action.reshape(shape)

    def correct_batch(
        self, obs: np.ndarray, constraints: np.ndarray, proposed: np.ndarray
    ) -> tuple[np.ndarray, list[dict[str, Any]]]:
        """
        The layer's step for a batch of envs, as array operations over the batch (trusted inputs).

        :param obs: observations (B, obs_dim)
        :param constraints: constraint values (B, K)
        :param proposed: checked proposed actions (B, d), float64
        :return: the executed actions (B, d), float64, finite and inside the box, and each sample's info entries
        """
        step = self.step_batch(obs, constraints, proposed)
        return step.executed, self.infos(step)

    def step_batch(self, obs: np.ndarray, constraints: np.ndarray, proposed: np.ndarray) -> LayerStep:
        """
        :meth:`correct_batch` without building the infos (the VecEnv wrapper writes them into the envs' own).

        :param obs: observations (B, obs_dim)
        :param constraints: constraint values (B, K)
        :param proposed: checked proposed actions (B, d), float64
        :return: the step: the executed actions (B, d), float64, finite and inside the box, and what the infos report
        """
        offset, g = self.linearised(obs, constraints)
        start = time.perf_counter()
        values = (g @ proposed[:, :, None])[:, :, 0]
        values += offset
        todo, executed = needs_correction(values, proposed, self._low, self._high), proposed.copy()
        counts: list[int] = []
        flags: list[bool] = []
        if todo:  # their rows of executed and values become the corrected actions and the values there
            counts, flags = correct_in_place(
                proposed, offset, g, values, todo, self._low, self._high, executed, self.mode, self.soft_weight
            )
        values -= self.margin  # the prediction of every row
        k = self.model.num_constraints  # the next step's prediction: the first K outputs
        predicted = values if self.model.horizon == 1 else values[:, :k]
        return LayerStep(proposed, executed, predicted, todo, counts, flags, (time.perf_counter() - start) / len(proposed))

    def infos(self, step: LayerStep) -> list[dict[str, Any]]:
        """
        :param step: a step of :meth:`step_batch`
        :return: each sample's info entries (views into the batch's arrays; scalars only computed where corrected)
        """
        infos: list[dict[str, Any]] = [{} for _ in range(len(step.executed))]
        self.write_infos(step, infos)
        return infos

    def write_infos(self, step: LayerStep, infos: list[dict[str, Any]]) -> None:
        """
        Write a step's :data:`~sb3_safety_layer.info_keys.LAYER_KEYS` into each sample's info dict.

        :param step: a step of :meth:`step_batch`
        :param infos: one dict per sample (the envs' own infos, or new ones)
        """
        share = step.seconds
        for info, mu, a, prediction in zip(infos, step.proposed, step.executed, step.predicted, strict=True):
            info[ACTION_PROPOSED] = mu
            info[ACTION_EXECUTED] = a
            info[SAFETY_INTERVENED] = False
            info[SAFETY_CORRECTION_NORM] = 0.0
            info[SAFETY_ACTIVE_CONSTRAINTS] = 0
            info[SAFETY_INFEASIBLE] = False
            info[SAFETY_PREDICTED_CONSTRAINT_VALUES] = prediction
            info[SAFETY_SOLVE_TIME] = share
        for i, count, flag in zip(step.corrected, step.counts, step.flags, strict=True):
            distance, info = math.dist(step.executed[i].tolist(), step.proposed[i].tolist()), infos[i]
            info[SAFETY_INTERVENED] = distance > 1e-9
            info[SAFETY_CORRECTION_NORM] = distance
            info[SAFETY_ACTIVE_CONSTRAINTS] = count
            info[SAFETY_INFEASIBLE] = flag

    def linearised(self, obs: np.ndarray, constraints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """
        :param obs: observations (B, obs_dim)
        :param constraints: constraint values (B, K)
        :return: the rows ``offset + g a <= 0`` of each sample, one model pass for the batch: offsets
            ``c + h + margin`` (B, H * K) and gradients ``g`` (B, H * K, d)
        """
        g, h = self.model.predict_rows(obs, _FLOAT64)
        offset = self.model.tile(constraints) + self.margin
        if h is not None:
            offset += h
        return offset, g

    @staticmethod
    def _info(
        mu: np.ndarray, a: np.ndarray, prediction: np.ndarray, distance: float, count: int, flag: bool, seconds: float
    ) -> dict[str, Any]:
        """:return: one sample's info entries (:data:`~sb3_safety_layer.info_keys.LAYER_KEYS`)"""
        return {
            ACTION_PROPOSED: mu,
            ACTION_EXECUTED: a,
            SAFETY_INTERVENED: distance > 1e-9,
            SAFETY_CORRECTION_NORM: distance,
            SAFETY_ACTIVE_CONSTRAINTS: count,
            SAFETY_INFEASIBLE: flag,
            SAFETY_PREDICTED_CONSTRAINT_VALUES: prediction,
            SAFETY_SOLVE_TIME: seconds,
        }


#: ``safety_model=`` names that build a model instead of loading a file: name -> ``"module:function"`` of a
#: ``source(env, **kwargs) -> SafetySignalModel``, imported only when the name is used (as gymnasium imports an
#: env's entry point), so the layer does not depend on pre-training. ``"auto"``: pre-train on first use and cache
#: on disk (:func:`sb3_safety_layer.pretraining.auto_safety_model`). A user may add their own.
MODEL_SOURCES: dict[str, str] = {"auto": "sb3_safety_layer.pretraining:auto_safety_model"}


def load_safety_model(
    safety_model: SafetySignalModel | str | Path, env: gym.Env | VecEnv | None, **source_kwargs: Any
) -> SafetySignalModel:
    """
    Turn the ``safety_model`` argument of the wrappers into a model that fits ``env``.

    >>> import gymnasium as gym
    >>> env = gym.make("Ball1D-v0")
    >>> model = SafetySignalModel(env.observation_space, env.action_space, num_constraints=2)
    >>> load_safety_model(model, env) is model
    True

    :param safety_model: a model, the path of a saved one, or a name of :data:`MODEL_SOURCES` (``"auto"``)
    :param env: the env the model must fit, or None to skip the check
    :param source_kwargs: keyword arguments of the named source (``"auto"``: ``pretrain_kwargs``, ``cache_dir``)
    :return: the model
    :raises TypeError: ``safety_model`` is none of these
    :raises ValueError: the model does not fit ``env``
    """
    if isinstance(safety_model, str) and safety_model in MODEL_SOURCES:
        source: Callable[..., SafetySignalModel] = pkgutil.resolve_name(MODEL_SOURCES[safety_model])
        safety_model = source(env, **source_kwargs)
    if isinstance(safety_model, SafetySignalModel):
        if env is not None:
            safety_model.check_compatible(env)
        return safety_model
    if isinstance(safety_model, str | Path):
        return SafetySignalModel.load(safety_model, env=env)
    raise TypeError(
        f"safety_model must be a SafetySignalModel, a file path or one of {sorted(MODEL_SOURCES)}, "
        f"got {type(safety_model).__name__}"
    )
