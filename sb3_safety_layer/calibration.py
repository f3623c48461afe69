"""
Margins from the model's error (beyond the paper).

The layer keeps ``c_i(s) + h_i(s) + g_i(s)ᵀ a + m_i <= 0``; it keeps ``c_i(s') <= 0`` whenever the model's residual
``c_i(s') - (c_i(s) + h_i(s) + g_i(s)ᵀ a)`` is at most the margin ``m_i``. The calibrated margin of each output row
(constraint i, j + 1 steps ahead) is a split-conformal upper quantile of that residual on held-out transitions: with
n held-out residuals, the ``⌈(n + 1) level⌉``-th smallest, so that a new transition drawn like them has a residual
above the margin with probability at most ``1 - level`` (Vovk et al. 2005; Lei et al. 2018). It is never negative.
Where the model is exact (the paper's envs) the margin is ~0; where it is not (a MuJoCo robot), it is what keeps
the layer safe.

The online refit of the model and its margin on the agent's own transitions is
:class:`~sb3_safety_layer.callbacks.SafetyModelRefitCallback`, beside the other callbacks; the layer's check of a
``margin=`` argument is :func:`~sb3_safety_layer.layer.check_margin`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch as th

from sb3_safety_layer.data import Transitions
from sb3_safety_layer.model import SafetySignalModel

#: The default level of the calibrated margin: at most 1 % of transitions like the held-out ones exceed it.
MARGIN_LEVEL = 0.99


def check_level(level: float) -> float:
    """
    :param level: a quantile level
    :return: the level as a float
    :raises ValueError: the level is not in (0, 1)
    """
    if not 0.0 < level < 1.0:
        raise ValueError(f"the margin level must lie in (0, 1), got {level!r}")
    return float(level)


def conformal_quantile(scores: np.ndarray, level: float = MARGIN_LEVEL) -> float:
    """
    The split-conformal quantile of ``scores``: the ``⌈(n + 1) level⌉``-th smallest of the n scores.

    >>> conformal_quantile(np.arange(1.0, 100.0), level=0.9)  # the 90th smallest of 1, ..., 99
    90.0

    :param scores: the calibration scores, shape (n,)
    :param level: the coverage level in (0, 1)
    :return: the quantile
    :raises ValueError: too few scores for the level (n must be at least ``level / (1 - level)``)
    """
    level = check_level(level)
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    n = len(scores)
    rank = math.ceil((n + 1) * level - 1e-9)
    if rank > n:
        raise ValueError(f"a {level} conformal quantile needs at least {math.ceil(level / (1 - level))} scores, got {n}")
    return float(np.partition(scores, rank - 1)[rank - 1])


@th.no_grad()
def prediction_residuals(model: SafetySignalModel, data: Transitions) -> tuple[np.ndarray, np.ndarray]:
    """
    The residuals ``c(s') - (c(s) + h(s) + g(s)ᵀ a)`` of every output row: positive where the model is optimistic.

    :param model: the safety-signal model
    :param data: the transitions (with the model's horizon)
    :return: the residuals, shape (N, H * K), and which of them are valid (reached before the episode ended)
    """
    obs = th.as_tensor(data.observations, dtype=th.float32)
    actions = th.as_tensor(data.actions, dtype=th.float32)
    predicted = model.predict_delta(obs, actions).double().numpy()
    return data.deltas() - predicted, data.valid.astype(bool)


def calibrate_margin(
    model: SafetySignalModel, data: Transitions, level: float = MARGIN_LEVEL, rows: Sequence[int] | None = None
) -> np.ndarray:
    """
    The calibrated margin of each output row: ``max(0, conformal quantile of its residuals)``.

    :param model: the safety-signal model
    :param data: held-out transitions (not used to fit the model)
    :param level: the coverage level
    :param rows: calibrate only these output rows; the others keep ``model.margin``
    :return: the margin, shape (H * K,)
    """
    residuals, valid = prediction_residuals(model, data)
    margin = np.array(model.margin, dtype=np.float64)
    for row in range(model.num_outputs) if rows is None else rows:
        margin[row] = max(0.0, conformal_quantile(residuals[valid[:, row], row], level))
    return margin
