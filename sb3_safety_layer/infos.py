"""
The step ``info`` dict that the envs write and the layer, the buffers and the callbacks read: :class:`StepInfo` (a
``dict`` with a fast exact deep copy), the constraint entries an env writes (:func:`constraint_info`) and the one
reader of ``c(s)`` (:func:`constraint_values`). It imports only numpy and the keys, so that the envs, the
``ConstraintWrapper`` and the layer can all use it without importing each other.
"""

from __future__ import annotations

import copy
from typing import Any

import numpy as np

from sb3_safety_layer.info_keys import CONSTRAINT_VALUES, CONSTRAINT_VIOLATION, COST, EPISODE_COST, EPISODE_VIOLATIONS

# Immutable value types that a deep copy may share.
_IMMUTABLE = frozenset({float, int, bool, str, type(None)})


class StepInfo(dict):
    """
    The ``info`` dict of the envs: a plain ``dict`` whose deep copy is exact and several times faster than
    ``copy.deepcopy``'s generic one; SB3's ``DummyVecEnv`` deep-copies every info at every step, which would
    otherwise cost more than the step itself.

    >>> import copy
    >>> import numpy as np
    >>> info = StepInfo(constraint_values=np.zeros(2), cost=0.0)
    >>> twin = copy.deepcopy(info)
    >>> twin["cost"], twin["constraint_values"] is info["constraint_values"], type(twin).__name__
    (0.0, False, 'StepInfo')
    """

    __slots__ = ()

    def __deepcopy__(self, memo: dict[int, Any]) -> StepInfo:
        result = StepInfo(self)  # keys are shared: hashable, in practice strings
        memo[id(self)] = result
        for key, value in self.items():
            if type(value) not in _IMMUTABLE:
                plain = type(value) is np.ndarray and not value.dtype.hasobject
                result[key] = value.copy() if plain else copy.deepcopy(value, memo)
        return result


def constraint_info(values: np.ndarray, violation: bool, episode_cost: float, episode_violations: int) -> StepInfo:
    """
    The constraint entries of an ``info`` dict.

    >>> sorted(constraint_info(np.array([-0.1, 0.2]), True, 1.0, 1).items())[:2]
    [('constraint_values', array([-0.1,  0.2])), ('constraint_violation', True)]

    :param values: the constraint values ``c_i(s)``, float64 ``(K,)``
    :param violation: whether this step is a violation (cost 1)
    :param episode_cost: the episode's cost so far, this step included
    :param episode_violations: the episode's violation steps so far, this step included
    :return: a new info dict with the keys :data:`CONSTRAINT_VALUES`, :data:`COST`, :data:`CONSTRAINT_VIOLATION`,
        :data:`EPISODE_COST` and :data:`EPISODE_VIOLATIONS`
    """
    return StepInfo(
        {
            CONSTRAINT_VALUES: values,
            COST: 1.0 if violation else 0.0,
            CONSTRAINT_VIOLATION: violation,
            EPISODE_COST: episode_cost,
            EPISODE_VIOLATIONS: episode_violations,
        }
    )


def constraint_values(info: dict[str, Any], where: str = "info") -> np.ndarray:
    """
    Read ``info[CONSTRAINT_VALUES]``, the only channel through which the layer sees an env.

    >>> constraint_values({"constraint_values": [-0.5, 0.25]})
    array([-0.5 ,  0.25])

    :param info: an ``info`` dict returned by ``reset`` or ``step``
    :param where: what produced ``info``, for the error message
    :return: the constraint values as a float64 array of shape (K,)
    :raises KeyError: the info has no constraint values
    :raises ValueError: they are not finite
    """
    try:
        values = info[CONSTRAINT_VALUES]
    except KeyError:
        raise KeyError(
            f"{where} has no '{CONSTRAINT_VALUES}' key (keys: {sorted(info)}): the safety layer needs an env that reports "
            "its constraint values c_i(s) (<= 0 is safe) in every info dict, as the envs of this package do; declare "
            "them with sb3_safety_layer.ConstraintWrapper(env, constraint_fn), or on the command line with "
            "--constraint-fn module:function"
        ) from None
    values = np.asarray(values, dtype=np.float64).reshape(-1)
    if not np.isfinite(values).all():
        raise ValueError(f"{where}['{CONSTRAINT_VALUES}'] is not finite: {values}")
    return values
