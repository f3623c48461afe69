"""
The safety layer of Dalal et al. 2018 (Sec. 4.2) on top of any agent: a gymnasium ``ActionWrapper`` for one env
and a ``VecEnvWrapper`` that corrects the actions of all envs with one model pass.

The layer knows the env only through ``info["constraint_values"]`` (from ``reset`` and every ``step``) and the
observation; it adds its own keys to each step's ``info`` (:data:`sb3_safety_layer.info_keys.LAYER_KEYS`).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper
from stable_baselines3.common.vec_env.base_vec_env import VecEnvStepReturn

from sb3_safety_layer.active_set import ActiveSet, solve_batch
from sb3_safety_layer.calibration import check_margin
from sb3_safety_layer.data import constraint_values
from sb3_safety_layer.info_keys import (
    ACTION_EXECUTED,
    ACTION_PROPOSED,
    CONSTRAINT_VALUES,
    SAFETY_ACTIVE_CONSTRAINTS,
    SAFETY_CORRECTION_NORM,
    SAFETY_INFEASIBLE,
    SAFETY_INTERVENED,
    SAFETY_PREDICTED_CONSTRAINT_VALUES,
    SAFETY_SOLVE_TIME,
)
from sb3_safety_layer.model import SafetySignalModel
from sb3_safety_layer.pretraining import resolve_safety_model
from sb3_safety_layer.projection import all_finite

MODES = ("qp", "dalal")


def _box(space: gym.Space) -> spaces.Box:
    if not isinstance(space, spaces.Box):
        raise TypeError(f"the safety layer needs a Box action space, got {space}")
    return space


class SafetyLayer:
    """
    The action correction shared by both wrappers: ``a* = argmin ½‖a − μ(s)‖²`` subject to the linearised
    constraints ``c_i(s) + h_i(s) + g_i(s)ᵀ a <= -margin`` (Eq. (4)-(6) of Dalal et al. 2018), and the action box.

    A batch of envs is one array operation: one model pass, one feasibility test, the closed form of one active row
    for all the samples that need a correction, daqp for those it cannot answer
    (:func:`~sb3_safety_layer.active_set.solve_batch`).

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
        return proposed.reshape(math.prod(batch_shape), -1)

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
        offset, g = self.linearised(obs, constraints)
        start = time.perf_counter()
        solved = solve_batch(proposed, offset, g, self._low, self._high, self.mode, self.soft_weight, few_to_daqp=True)
        share = (time.perf_counter() - start) / len(proposed)
        return solved.action, self._infos(proposed, solved, share)

    def linearised(self, obs: np.ndarray, constraints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """
        :param obs: observations (B, obs_dim)
        :param constraints: constraint values (B, K)
        :return: the rows ``offset + g a <= 0`` of each sample, one model pass for the batch: offsets
            ``c + h + margin`` (B, H * K) and gradients ``g`` (B, H * K, d)
        """
        g, h = self.model.predict(obs)
        offset = self.model.tile(constraints) + self.margin
        if self.model.drift:
            offset += h
        return offset, g

    def _infos(self, proposed: np.ndarray, solved: ActiveSet, share: float) -> list[dict[str, Any]]:
        """
        :param proposed: the proposed actions (B, d)
        :param solved: their correction
        :param share: each sample's share of the solve time
        :return: each sample's info entries (views into the batch's arrays; scalars only computed where corrected)
        """
        size, k = len(proposed), self.model.num_constraints  # the next step's prediction: the first K outputs
        predicted, executed = solved.values[:, :k] - self.margin[:k], solved.action
        norm, active, infeasible = [0.0] * size, [0] * size, [False] * size
        corrected = solved.corrected
        if corrected:
            counts, flags = solved.rows[corrected].sum(axis=1).tolist(), solved.infeasible[corrected].tolist()
            for i, count, flag in zip(corrected, counts, flags, strict=True):
                norm[i], active[i], infeasible[i] = math.dist(executed[i].tolist(), proposed[i].tolist()), count, flag
        return [
            {
                ACTION_PROPOSED: mu,
                ACTION_EXECUTED: a,
                SAFETY_INTERVENED: distance > 1e-9,
                SAFETY_CORRECTION_NORM: distance,
                SAFETY_ACTIVE_CONSTRAINTS: count,
                SAFETY_INFEASIBLE: flag,
                SAFETY_PREDICTED_CONSTRAINT_VALUES: prediction,
                SAFETY_SOLVE_TIME: share,
            }
            for mu, a, prediction, distance, count, flag in zip(
                proposed, executed, predicted, norm, active, infeasible, strict=True
            )
        ]


class SafetyLayerWrapper(gym.ActionWrapper[Any, np.ndarray, np.ndarray], gym.utils.RecordConstructorArgs):
    """
    Put the safety layer of Dalal et al. 2018 around any env whose ``info`` carries ``constraint_values``.

    The caller's action is never modified in place; the inner env receives a new array, finite, inside its
    action box, in its dtype. Each step's ``info`` gains :data:`~sb3_safety_layer.info_keys.LAYER_KEYS`
    (``action_proposed`` and ``action_executed`` as float64 arrays, ``safety_intervened`` and ``safety_infeasible`` as bools,
    ``safety_correction_norm`` as float, ``safety_active_constraints`` as int, and
    ``safety_predicted_constraint_values``: the model's prediction of the next ``c``).

    >>> import gymnasium as gym
    >>> from sb3_safety_layer import SafetySignalModel
    >>> env = gym.make("Ball1D-v0")
    >>> model = SafetySignalModel(env.observation_space, env.action_space, num_constraints=2)  # pre-train it in practice
    >>> env = SafetyLayerWrapper(env, model)
    >>> _ = env.reset(seed=0)
    >>> _, _, _, _, info = env.step(env.action_space.sample())
    >>> sorted(key for key in info if key.startswith("safety_"))[:2]
    ['safety_active_constraints', 'safety_correction_norm']

    :param env: the env to make safe
    :param safety_model: a :class:`SafetySignalModel`, the path of a saved one, or ``"auto"``: pre-train one
        on first use and cache it on disk (see :func:`sb3_safety_layer.pretraining.resolve_safety_model`)
    :param mode: ``"qp"`` (exact, several constraints and the action bounds) or ``"dalal"`` (the paper's closed form)
    :param margin: extra slack (>= 0) demanded of the linearised constraints; None (default): the model's calibrated
        margin; a float, or one value per constraint (see :class:`SafetyLayer`)
    :param pretrain_kwargs: keyword arguments of :func:`~sb3_safety_layer.pretraining.pretrain_safety_model` for
        ``safety_model="auto"``, over the env's ``PRETRAIN_DEFAULTS``
    :param cache_dir: where ``"auto"`` caches its models (default: ``$SB3_SAFETY_LAYER_CACHE`` or
        ``~/.cache/sb3_safety_layer``)
    :param soft_weight: None, or the L1 weight of infeasible steps (see :class:`SafetyLayer`)
    """

    def __init__(
        self,
        env: gym.Env,
        safety_model: SafetySignalModel | str | Path = "auto",
        mode: str = "qp",
        margin: float | Sequence[float] | None = None,
        pretrain_kwargs: dict[str, Any] | None = None,
        cache_dir: str | Path | None = None,
        soft_weight: float | None = None,
    ) -> None:
        gym.utils.RecordConstructorArgs.__init__(
            self,
            safety_model=safety_model,
            mode=mode,
            margin=margin,
            pretrain_kwargs=pretrain_kwargs,
            cache_dir=cache_dir,
            soft_weight=soft_weight,
        )
        gym.ActionWrapper.__init__(self, env)
        model = resolve_safety_model(safety_model, env, pretrain_kwargs=pretrain_kwargs, cache_dir=cache_dir)
        self.safety_layer = SafetyLayer(model, _box(env.action_space), mode=mode, margin=margin, soft_weight=soft_weight)
        self._obs: np.ndarray | None = None
        self._constraints: np.ndarray | None = None
        self._last_info: dict[str, Any] = {}

    @property
    def safety_model(self) -> SafetySignalModel:
        """The safety-signal model in use."""
        return self.safety_layer.model

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        self._remember(obs, info, "reset info")
        return obs, info

    def step(self, action: np.ndarray) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(self.action(action))
        info.update(self._last_info)
        self._remember(obs, info, "step info")
        return obs, reward, terminated, truncated, info

    def action(self, action: np.ndarray) -> np.ndarray:
        """
        :param action: the agent's proposed action (not modified)
        :return: the corrected action that the inner env executes
        """
        if self._obs is None or self._constraints is None:
            raise RuntimeError("call reset() before step(): the safety layer needs the first constraint values")
        layer = self.safety_layer
        proposed = layer.check_action(action)
        executed, (self._last_info,) = layer.correct_batch(self._obs, self._constraints, proposed)
        return layer.to_space(executed)[0]

    def _remember(self, obs: Any, info: dict[str, Any], where: str) -> None:
        """Keep the observation and the constraint values (checked here, where they enter) as a batch of one."""
        self._obs = checked_observations(obs, where).reshape(1, -1)
        self._constraints = check_constraint_count(constraint_values(info, where), self.safety_model, where).reshape(1, -1)


def checked_observations(obs: Any, where: str) -> np.ndarray:
    """
    :param obs: the observation(s) an env returned
    :param where: what returned them, for the error message
    :return: them as float32, if finite (the layer's model reads them)
    """
    observations = np.asarray(obs, dtype=np.float32)
    if not all_finite(observations):
        raise ValueError(f"the observation that came with the {where} is not finite: {obs}")
    return observations


def check_constraint_count(values: np.ndarray, model: SafetySignalModel, where: str) -> np.ndarray:
    """
    :param values: the constraint values an env reported
    :param model: the safety-signal model
    :param where: what reported them, for the error message
    :return: the values, if they are as many as the model's constraints
    """
    if values.shape != (model.num_constraints,):
        raise ValueError(
            f"{where}[{CONSTRAINT_VALUES!r}] has shape {values.shape}, the safety-signal model has "
            f"{model.num_constraints} constraints"
        )
    return values


class SafetyLayerVecEnvWrapper(VecEnvWrapper):
    """
    The safety layer for a whole ``VecEnv``: one model pass and one batched correction for all envs per step,
    the solver running only for the envs whose action needs a correction. Same ``info`` keys as
    :class:`SafetyLayerWrapper`. After an automatic reset the first constraint values of the new episode are
    read from ``venv.reset_infos``.

    >>> import numpy as np
    >>> from stable_baselines3.common.env_util import make_vec_env
    >>> from sb3_safety_layer import SafetySignalModel
    >>> venv = make_vec_env("Ball3D-v0", n_envs=4, seed=0)
    >>> model = SafetySignalModel(venv.observation_space, venv.action_space, num_constraints=6)  # pre-train it in practice
    >>> venv = SafetyLayerVecEnvWrapper(venv, model)
    >>> _ = venv.reset()
    >>> _, _, _, infos = venv.step(np.ones((4, 3), dtype=np.float32))
    >>> [bool(np.abs(info["action_executed"]).max() <= 1.0) for info in infos]
    [True, True, True, True]

    :param venv: the vectorised env
    :param safety_model: a :class:`SafetySignalModel` or the path of a saved one (checked against the
        VecEnv's spaces)
    :param mode: ``"qp"`` or ``"dalal"``
    :param margin: extra slack (>= 0): None (default) for the model's calibrated margin (see :class:`SafetyLayer`)
    :param soft_weight: None, or the L1 weight of infeasible steps (see :class:`SafetyLayer`)
    """

    def __init__(
        self,
        venv: VecEnv,
        safety_model: SafetySignalModel | str | Path,
        mode: str = "qp",
        margin: float | Sequence[float] | None = None,
        soft_weight: float | None = None,
    ):
        super().__init__(venv)
        model = resolve_safety_model(safety_model, venv)
        self.safety_layer = SafetyLayer(model, _box(venv.action_space), mode=mode, margin=margin, soft_weight=soft_weight)
        self._obs: np.ndarray | None = None
        self._constraints = np.zeros((self.num_envs, model.num_constraints))
        self._infos: list[dict[str, Any]] = []

    def reset(self) -> Any:
        obs = self.venv.reset()
        self._obs = checked_observations(obs, "reset info")
        self._remember(self.venv.reset_infos, "reset info")
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        if self._obs is None:
            raise RuntimeError("call reset() before step(): the safety layer needs the first constraint values")
        layer = self.safety_layer
        proposed = layer.check_action(actions, (self.num_envs,))
        executed, self._infos = layer.correct_batch(self._obs, self._constraints, proposed)
        self.venv.step_async(layer.to_space(executed))

    def step_wait(self) -> VecEnvStepReturn:
        obs, rewards, dones, infos = self.venv.step_wait()
        self._obs = checked_observations(obs, "step info")
        for info, extra in zip(infos, self._infos, strict=True):
            info.update(extra)
        reset_infos = self.venv.reset_infos
        self._remember(
            [reset_infos[i] if done else info for i, (done, info) in enumerate(zip(dones.tolist(), infos, strict=True))],
            "info",
        )
        return obs, rewards, dones, infos

    def _remember(self, infos: list[dict[str, Any]], where: str) -> None:
        """
        :param infos: the infos that hold each env's current constraint values (after a reset: its reset info)
        :param where: what produced them, for the error message
        """
        try:
            values = np.array([info[CONSTRAINT_VALUES] for info in infos], dtype=np.float64)
        except (KeyError, ValueError):
            values = None
        if values is None or values.shape != self._constraints.shape or not all_finite(values):
            for i, info in enumerate(infos):  # find the culprit, and say which it is
                check_constraint_count(
                    constraint_values(info, f"{where} of env {i}"), self.safety_layer.model, f"{where} of env {i}"
                )
            raise ValueError(
                f"the constraint values of the envs do not fit together: {[info.get(CONSTRAINT_VALUES) for info in infos]}"
            )
        self._constraints = values
