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
    model: SafetySignalModel,
    data: Transitions,
    level: float = MARGIN_LEVEL,
    rows: Sequence[int] | None = None,
    near: float | None = None,
) -> np.ndarray:
    """
    The calibrated margin of each output row: ``max(0, conformal quantile of its residuals)``.

    With ``near``, each row's quantile is taken over its transitions nearest the limit only: the share ``near`` of
    them whose predicted value ``c(s) + h(s) + g(s)ᵀ a`` is largest (at least the quantile's fewest scores), the
    transitions whose residual decides a violation when the layer holds the prediction at ``-margin``.

    :param model: the safety-signal model
    :param data: held-out transitions (not used to fit the model)
    :param level: the coverage level
    :param rows: calibrate only these output rows; the others keep ``model.margin``
    :param near: None (all transitions), or the share in (0, 1] of each row's transitions nearest the limit
    :return: the margin, shape (H * K,)
    """
    if near is not None and not 0.0 < near <= 1.0:
        raise ValueError(f"near must be None or a share in (0, 1], got {near!r}")
    residuals, valid = prediction_residuals(model, data)
    predicted = data.next_constraints - residuals  # c(s) + h + g a
    margin = np.array(model.margin, dtype=np.float64)
    fewest = math.ceil(check_level(level) / (1 - level))
    for row in range(model.num_outputs) if rows is None else rows:
        scores = residuals[valid[:, row], row]
        if near is not None:
            keep = min(len(scores), max(fewest, math.ceil(near * len(scores))))
            scores = scores[np.argsort(predicted[valid[:, row], row])[len(scores) - keep :]]
        margin[row] = max(0.0, conformal_quantile(scores, level))
    return margin


def exceedance_bound(count: int, n: int, rate: float) -> float:
    """
    Chernoff's bound on the chance that ``n`` independent draws exceed a margin ``count`` times or more when each does
    with probability ``rate``: ``exp(-n KL(count / n ‖ rate))``, 1 when ``count / n <= rate``.

    >>> round(exceedance_bound(10, 100, 0.01), 6)  # 10 of 100 above a 0.99 margin
    1e-06

    :param count: the exceedances seen
    :param n: the draws
    :param rate: the chance of each, in (0, 1)
    :return: the bound, in (0, 1]
    """
    share = count / n
    if share <= rate:
        return 1.0
    if share >= 1.0:
        return rate**n
    kl = share * math.log(share / rate) + (1 - share) * math.log((1 - share) / (1 - rate))
    return math.exp(-n * kl)


#: The default bound of :class:`MarginTrigger` in the refit (chosen on the Hopper test bed: docs/VELOCITY.md)
TRIGGER_ALPHA = 1e-4


class MarginTrigger:
    """
    A sequential test of the margin on the newest transitions: does some constraint's residual exceed its margin more
    often than the margin's level allows (a share ``1 - level``)? It fires when the exceedances of the ``window``
    newest transitions since the last :meth:`reset` are that unlikely under the level (:func:`exceedance_bound` at
    most ``alpha``): the model no longer covers what the agent does. Bounded: a window of K flags per transition.

    :param num_constraints: K, the constraints (the one-step rows)
    :param level: the margin's level
    :param window: the newest transitions tested
    :param alpha: the bound that fires it
    :param min_count: the fewest transitions since the last reset before it can fire
    """

    def __init__(self, num_constraints: int, level: float, window: int = 2_000, alpha: float = 1e-4, min_count: int = 100):
        if window < 1 or not 0 < min_count <= window or not 0.0 < alpha < 1.0:
            raise ValueError(
                f"expected window >= 1, 0 < min_count <= window and alpha in (0, 1), got {window}, {min_count}, {alpha}"
            )
        self.window, self.alpha, self.min_count = int(window), float(alpha), int(min_count)
        self._flags = np.zeros((self.window, int(num_constraints)), dtype=bool)
        self.reset(level)

    def reset(self, level: float) -> None:
        """
        Forget the transitions seen (the model or its margin changed).

        :param level: the margin's level from now on
        """
        self.rate = 1.0 - check_level(level)
        self._counts = np.zeros(self._flags.shape[1], dtype=np.int64)
        self._flags[:] = False
        self._seen = 0

    @property
    def exceedance(self) -> float:
        """The largest share of the tested transitions whose residual exceeded the margin, over the constraints."""
        n = min(self._seen, self.window)
        return float(self._counts.max()) / n if n else 0.0

    def update(self, exceeded: np.ndarray) -> bool:
        """
        :param exceeded: for each constraint, whether the newest transition's residual exceeded its margin (K,)
        :return: whether the exceedances are now too many for the level
        """
        slot = self._seen % self.window
        self._counts += exceeded
        self._counts -= self._flags[slot]
        self._flags[slot] = exceeded
        self._seen += 1
        n = min(self._seen, self.window)
        return n >= self.min_count and exceedance_bound(int(self._counts.max()), n, self.rate) <= self.alpha
