"""
Constraints for any env: :class:`ConstraintWrapper` evaluates a user's ``constraint_fn(obs, info) -> c`` (K floats,
``<= 0`` is safe) on every reset and step and writes the info keys of this package's envs, so that the safety
layer, the callbacks and ``Monitor(info_keywords=MONITOR_INFO_KEYWORDS)`` work on it unchanged.
:func:`make_constrained_env` builds a registered env in it from a dotted path, as ``--constraint-fn`` does.
"""

from __future__ import annotations

import pkgutil
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np

from sb3_safety_layer.infos import StepInfo, constraint_info

#: ``constraint_fn(obs, info) -> c``: the constraint values of the state that ``obs`` and ``info`` describe.
ConstraintFn = Callable[[Any, dict[str, Any]], Any]


def resolve_constraint_fn(constraint_fn: ConstraintFn | str) -> ConstraintFn:
    """
    :param constraint_fn: a callable, or the dotted path of one: ``"pkg.module:fn"`` or ``"pkg.module.fn"``
        (what a YAML file or the command line can hold; read by :func:`pkgutil.resolve_name`)
    :return: the callable
    :raises TypeError: neither a callable nor a string, or the path names something that is not callable
    :raises ValueError: the path cannot be imported
    """
    if callable(constraint_fn):
        return constraint_fn
    if not isinstance(constraint_fn, str):
        raise TypeError(
            f"constraint_fn must be a callable or a dotted path 'pkg.module:fn', got {type(constraint_fn).__name__}"
        )
    try:
        target = pkgutil.resolve_name(constraint_fn)
    except (ImportError, AttributeError, ValueError) as error:
        raise ValueError(
            f"cannot import constraint_fn {constraint_fn!r} (expected a dotted path 'pkg.module:fn' or 'pkg.module.fn' "
            f"of a module on the Python path): {error}"
        ) from None
    if not callable(target):
        raise TypeError(f"constraint_fn {constraint_fn!r} names a {type(target).__name__}, expected a callable")
    return target


def make_constrained_env(env_id: str, constraint_fn: ConstraintFn | str | None = None, **kwargs: Any) -> gym.Env:
    """
    A registered env, with its constraints declared by ``constraint_fn`` where it has its own none.

    >>> env = make_constrained_env("Pendulum-v1", lambda obs, info: obs[2] - 4.0)  # angular speed <= 4
    >>> float(env.reset(seed=0)[1]["constraint_values"][0]) < 0
    True

    :param env_id: the env id
    :param constraint_fn: ``constraint_fn(obs, info)`` or its dotted path ``"module:function"``; None for the env as
        it is (one that writes ``info["constraint_values"]`` itself, as this package's envs)
    :param kwargs: keyword arguments of ``gymnasium.make``
    :return: ``gymnasium.make(env_id, **kwargs)``, in a :class:`ConstraintWrapper` when ``constraint_fn`` is given
    """
    env = gym.make(env_id, **kwargs)
    return env if constraint_fn is None else ConstraintWrapper(env, constraint_fn)


class ConstraintWrapper(gym.Wrapper[Any, Any, Any, Any], gym.utils.RecordConstructorArgs):
    """
    Declare the state-wise constraints ``c_i(s) <= 0`` of any env, by a function of the observation and the info.

    ``constraint_fn(obs, info)`` is evaluated after every ``reset`` and ``step`` (``info`` is the inner env's). Every
    info then carries, as in this package's envs: ``constraint_values`` (float64 ``(K,)``), ``cost`` (1.0 on a step
    that ends with some ``c_i > 0``, else 0.0), ``constraint_violation`` (bool, the same event), and the running sums
    ``episode_cost`` and ``episode_violations``. The reset state is not a step: its cost is 0 whatever its values.
    Unlike this package's envs, a violation ends the episode only with ``terminate_on_violation=True`` (as in
    Safety-Gymnasium, the cost is counted and the episode goes on).

    :param env: the env
    :param constraint_fn: ``constraint_fn(obs, info) -> K floats`` (a scalar is one constraint), or its dotted path
        ``"pkg.module:fn"`` / ``"pkg.module.fn"`` (for RL Zoo YAML)
    :param terminate_on_violation: end the episode (``terminated=True``) on a violation
    :param num_constraints: K, when known in advance (checked at every evaluation); None: taken from the first one
    """

    def __init__(
        self,
        env: gym.Env,
        constraint_fn: ConstraintFn | str,
        terminate_on_violation: bool = False,
        num_constraints: int | None = None,
    ) -> None:
        gym.utils.RecordConstructorArgs.__init__(
            self, constraint_fn=constraint_fn, terminate_on_violation=terminate_on_violation, num_constraints=num_constraints
        )
        gym.Wrapper.__init__(self, env)
        if num_constraints is not None and (
            isinstance(num_constraints, bool) or not isinstance(num_constraints, int) or num_constraints < 1
        ):
            raise ValueError(f"num_constraints must be None or an integer >= 1, got {num_constraints!r}")
        self.constraint_fn = resolve_constraint_fn(constraint_fn)
        self.terminate_on_violation = bool(terminate_on_violation)
        self.num_constraints = num_constraints
        self._episode_cost = 0.0
        self._episode_violations = 0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        self._episode_cost, self._episode_violations = 0.0, 0
        values = self.evaluate(obs, info, "reset")
        return obs, self._info(info, values, False)

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        values = self.evaluate(obs, info, "step")
        violation = bool(values.max() > 0.0)
        if violation:
            self._episode_cost += 1.0
            self._episode_violations += 1
        terminated = terminated or (violation and self.terminate_on_violation)
        return obs, reward, terminated, truncated, self._info(info, values, violation)

    def evaluate(self, obs: Any, info: dict[str, Any], where: str = "call") -> np.ndarray:
        """
        Evaluate ``constraint_fn`` and check its result.

        :param obs: an observation of the env
        :param info: the info returned with it
        :param where: ``"reset"``, ``"step"`` or ``"call"``, for the error message
        :return: the constraint values, float64 ``(K,)``
        :raises TypeError: the result is not numeric
        :raises ValueError: the result is not a flat array of K finite values, or K differs from before
        """
        raw = self.constraint_fn(obs, info)
        try:
            values = np.array(raw, dtype=np.float64)
        except (TypeError, ValueError):
            raise TypeError(f"constraint_fn must return K floats, got {raw!r} ({where})") from None
        if values.ndim == 0:
            values = values.reshape(1)
        if values.ndim != 1 or values.size == 0:
            raise ValueError(f"constraint_fn must return a flat sequence of K >= 1 floats, got shape {values.shape} ({where})")
        if not np.all(np.isfinite(values)):
            raise ValueError(f"constraint_fn returned non-finite values {values} ({where})")
        if self.num_constraints is None:
            self.num_constraints = values.size
        elif values.size != self.num_constraints:
            raise ValueError(
                f"constraint_fn returned {values.size} values ({where}), expected K = {self.num_constraints} "
                "(the number of constraints must not change)"
            )
        return values

    def _info(self, info: dict[str, Any], values: np.ndarray, violation: bool) -> StepInfo:
        result = StepInfo(info)
        result.update(constraint_info(values, violation, self._episode_cost, self._episode_violations))
        return result
