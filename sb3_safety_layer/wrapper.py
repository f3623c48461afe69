"""
The safety layer of Dalal et al. 2018 (Sec. 4.2) on top of any agent: a gymnasium ``ActionWrapper`` for one env
and a ``VecEnvWrapper`` that corrects the actions of all envs with one model pass (both around
:class:`~sb3_safety_layer.layer.SafetyLayer`).

The layer knows the env only through ``info["constraint_values"]`` (from ``reset`` and every ``step``) and the
observation; it adds its own keys to each step's ``info`` (:data:`sb3_safety_layer.info_keys.LAYER_KEYS`).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper
from stable_baselines3.common.vec_env.base_vec_env import VecEnvStepReturn

from sb3_safety_layer.info_keys import CONSTRAINT_VALUES
from sb3_safety_layer.infos import constraint_values
from sb3_safety_layer.layer import MODEL_SOURCES, MODES, LayerStep, SafetyLayer, load_safety_model
from sb3_safety_layer.model import SafetySignalModel
from sb3_safety_layer.projection import all_finite

__all__ = ["MODES", "SafetyLayer", "SafetyLayerVecEnvWrapper", "SafetyLayerWrapper"]


def _box(space: gym.Space) -> spaces.Box:
    if not isinstance(space, spaces.Box):
        raise TypeError(f"the safety layer needs a Box action space, got {space}")
    return space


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
        on first use and cache it on disk (see :data:`~sb3_safety_layer.layer.MODEL_SOURCES`)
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
        model = load_safety_model(safety_model, env, **_source_kwargs(safety_model, pretrain_kwargs, cache_dir))
        self.safety_layer = SafetyLayer(model, _box(env.action_space), mode=mode, margin=margin, soft_weight=soft_weight)
        self._k = (model.num_constraints,)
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
        executed, self._last_info = layer.correct_one(self._obs, self._constraints, layer.check_one(action))
        return layer.to_space_one(executed)

    def _remember(self, obs: Any, info: dict[str, Any], where: str) -> None:
        """Keep the observation (float64, a batch of one) and the constraint values, checked here, where they enter."""
        observation = obs if type(obs) is np.ndarray and obs.dtype == np.float32 else np.asarray(obs, dtype=np.float32)
        self._obs = observation.astype(np.float64).reshape(1, -1)  # the model reads float32 observations, as float64
        if not all_finite(self._obs):
            checked_observations(obs, where)  # raises
        values = info.get(CONSTRAINT_VALUES)
        if not (type(values) is np.ndarray and values.dtype == np.float64 and values.shape == self._k and all_finite(values)):
            values = check_constraint_count(constraint_values(info, where), self.safety_model, where)  # or say what is wrong
        self._constraints = values


def _source_kwargs(
    safety_model: SafetySignalModel | str | Path, pretrain_kwargs: dict[str, Any] | None, cache_dir: str | Path | None
) -> dict[str, Any]:
    """:return: the keyword arguments of a named model source (``"auto"``); none for a model or a file"""
    if isinstance(safety_model, str) and safety_model in MODEL_SOURCES:
        return {"pretrain_kwargs": pretrain_kwargs, "cache_dir": cache_dir}
    return {}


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
        model = load_safety_model(safety_model, venv)
        self.safety_layer = SafetyLayer(model, _box(venv.action_space), mode=mode, margin=margin, soft_weight=soft_weight)
        self._obs: np.ndarray | None = None
        self._constraints = np.zeros((self.num_envs, model.num_constraints))
        self._step: LayerStep | None = None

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
        self._step = layer.step_batch(self._obs, self._constraints, proposed)
        self.venv.step_async(layer.to_space(self._step.executed))

    def step_wait(self) -> VecEnvStepReturn:
        obs, rewards, dones, infos = self.venv.step_wait()
        self._obs = checked_observations(obs, "step info")
        if self._step is None:
            raise RuntimeError("call step_async() before step_wait()")
        self.safety_layer.write_infos(self._step, infos)
        done = dones.tolist()
        if True in done:  # an env reset: its current constraint values are those of its reset info
            reset_infos = self.venv.reset_infos
            infos_now = [reset_infos[i] if d else info for i, (d, info) in enumerate(zip(done, infos, strict=True))]
            self._remember(infos_now, "info")
        else:
            self._remember(infos, "info")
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
