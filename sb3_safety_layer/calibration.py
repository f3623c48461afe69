"""
Margins from the model's error, and its online refit (beyond the paper).

The layer keeps ``c_i(s) + h_i(s) + g_i(s)ᵀ a + m_i <= 0``; it keeps ``c_i(s') <= 0`` whenever the model's residual
``c_i(s') - (c_i(s) + h_i(s) + g_i(s)ᵀ a)`` is at most the margin ``m_i``. The calibrated margin of each output row
(constraint i, j + 1 steps ahead) is a split-conformal upper quantile of that residual on held-out transitions: with
n held-out residuals, the ``⌈(n + 1) level⌉``-th smallest, so that a new transition drawn like them has a residual
above the margin with probability at most ``1 - level`` (Vovk et al. 2005; Lei et al. 2018). It is never negative.
Where the model is exact (the paper's envs) the margin is ~0; where it is not (a MuJoCo robot), it is what keeps
the layer safe.

:class:`SafetyModelRefitCallback` refits the model (g, h and the margin) on the agent's own recent transitions while it
trains, since random-action data rarely reach the states a trained agent visits.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, VecEnvWrapper

from sb3_safety_layer.data import Transitions, constraint_values
from sb3_safety_layer.info_keys import ACTION_EXECUTED
from sb3_safety_layer.model import SafetySignalModel
from sb3_safety_layer.pretraining import evaluate_fit, train_safety_model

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


def find_safety_models(venv: VecEnv) -> list[SafetySignalModel]:
    """
    The safety-signal models that the safety layers of a training env use (each one once).

    :param venv: the training env: a ``DummyVecEnv`` of envs wrapped in ``SafetyLayerWrapper``, or a
        ``SafetyLayerVecEnvWrapper`` (possibly under other VecEnv wrappers)
    :return: the models
    :raises TypeError: the layers live in other processes (``SubprocVecEnv``), where a refit cannot reach them
    :raises ValueError: an env has no safety layer
    """
    env: Any = venv
    while isinstance(env, VecEnvWrapper):
        layer = getattr(env, "safety_layer", None)  # SafetyLayerVecEnvWrapper
        if layer is not None:
            return [layer.model]
        env = env.venv
    if not isinstance(env, DummyVecEnv):
        raise TypeError(
            f"refitting the safety-signal model needs the safety layers in this process (a DummyVecEnv or a "
            f"SafetyLayerVecEnvWrapper), got {type(env).__name__}"
        )
    models: list[SafetySignalModel] = []
    for index, inner in enumerate(env.envs):
        try:
            model = inner.get_wrapper_attr("safety_model")
        except AttributeError:
            raise ValueError(
                f"env {index} of the training env has no SafetyLayerWrapper: there is no model to refit"
            ) from None
        if all(model is not other for other in models):
            models.append(model)
    return models


class SafetyModelRefitCallback(BaseCallback):
    """
    Refit the safety-signal model (g, h and the calibrated margin) on the agent's own recent transitions while it
    trains (beyond the paper: random-action pre-training rarely reaches the states a trained agent visits, e.g. a fast
    cheetah). The paper's policy-oblivious pre-training stays the first step.

    Every step it records ``(s, a, c(s), c(s'))``: the observation the layer saw (the original one under
    ``VecNormalize``), the executed action (``info["action_executed"]``), and the constraint values of the infos
    (``reset_infos`` after an automatic reset). SB3's replay buffer holds no infos, so the callback keeps its own window
    of the ``buffer_size`` most recent transitions. Every ``refit_freq`` env steps (summed over the envs) it fine-tunes
    the model on them from its current weights, measures the held-out R² and recalibrates the margin on the held-out
    share (``test_fraction``); the layer holds the model object, so its next correction uses the refitted model and
    margin (with several models, e.g. one per env, the first is fitted and the others get its weights).

    With a horizon H > 1 only the one-step rows (the first K) are refitted: the agent does not hold its actions for H
    steps, so its transitions say nothing about the rows further ahead, which keep their pre-trained weights and margin.

    Logs ``safety/model_r2`` (worst held-out R² over the constraints, after the refit), ``safety/model_r2_before`` (the
    same data, before), ``safety/margin`` (the largest one-step margin) and ``safety/refit_samples``. :attr:`history`
    keeps one dict of these per refit.

    :param refit_freq: env steps between refits
    :param buffer_size: number of recent transitions kept and fitted
    :param min_samples: refit only once this many transitions are kept
    :param epochs: passes over the transitions per refit
    :param learning_rate: Adam's learning rate (annealed to zero within each refit)
    :param batch_size: minibatch size
    :param test_fraction: share of the transitions held out to measure R² and calibrate the margin
    :param margin_level: level of the margin; None: the model's own (``margin_level``), else :data:`MARGIN_LEVEL`
    :param seed: seed of the splits and batches
    :param verbose: 1 to print a line per refit
    """

    def __init__(
        self,
        refit_freq: int = 10_000,
        buffer_size: int = 50_000,
        min_samples: int = 1_000,
        epochs: int = 10,
        learning_rate: float = 1e-3,
        batch_size: int = 256,
        test_fraction: float = 0.2,
        margin_level: float | None = None,
        seed: int = 0,
        verbose: int = 0,
    ) -> None:
        super().__init__(verbose)
        for name, value, minimum in (("refit_freq", refit_freq, 1), ("buffer_size", buffer_size, 2), ("epochs", epochs, 1)):
            if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
                raise ValueError(f"expected {name} to be an integer >= {minimum}, got {value!r}")
        if not 0.0 < test_fraction < 1.0 or learning_rate <= 0 or batch_size < 1:
            raise ValueError(
                f"expected test_fraction in (0, 1), learning_rate > 0 and batch_size >= 1, got {test_fraction}, "
                f"{learning_rate}, {batch_size}"
            )
        self.refit_freq, self.buffer_size, self.min_samples, self.epochs = refit_freq, buffer_size, int(min_samples), epochs
        self.learning_rate, self.batch_size, self.test_fraction = float(learning_rate), int(batch_size), float(test_fraction)
        self.margin_level = None if margin_level is None else check_level(margin_level)
        level = self.margin_level or MARGIN_LEVEL
        needed = math.ceil(math.ceil(level / (1 - level)) / test_fraction)
        if min_samples < needed:
            raise ValueError(
                f"expected min_samples >= {needed}: a {level} margin needs {math.ceil(level / (1 - level))} held-out "
                f"transitions at test_fraction {test_fraction}, got {min_samples!r}"
            )
        self.seed = int(seed)
        self.history: list[dict[str, float]] = []
        self.models: list[SafetySignalModel] = []
        self._window: deque[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = deque(maxlen=buffer_size)
        self._pending: list[tuple[np.ndarray, np.ndarray]] = []
        self._since_refit = 0

    def _on_training_start(self) -> None:
        self.models = find_safety_models(self.training_env)
        n_envs = self.training_env.num_envs
        if self.model.num_timesteps > 0 and len(self._pending) == n_envs:
            return  # a later ``learn`` call that continues the episodes: the recorded states still hold
        # SB3 has just reset the envs: the first states and their constraint values
        vec_normalize = self.model.get_vec_normalize_env()
        obs = self._layer_obs(self.model._last_obs if vec_normalize is None else self.model._last_original_obs)
        infos = self.training_env.unwrapped.reset_infos
        self._pending = [(obs[i], constraint_values(infos[i], f"reset info of env {i}")) for i in range(n_envs)]

    def _layer_obs(self, obs: Any) -> np.ndarray:
        """
        :return: the observations the layer saw: without the constraint values that ``ConstraintObservationWrapper``
            appends after them
        """
        return np.asarray(obs, dtype=np.float32)[..., : self.models[0].obs_dim]

    def _on_step(self) -> bool:
        vec_normalize = self.model.get_vec_normalize_env()
        new_obs = self._layer_obs(self.locals["new_obs"] if vec_normalize is None else vec_normalize.get_original_obs())
        dones = self.locals["dones"]
        for i, info in enumerate(self.locals["infos"]):
            if ACTION_EXECUTED not in info:
                raise KeyError(
                    f"the step info of env {i} has no '{ACTION_EXECUTED}': the refit needs the safety layer's infos"
                )
            obs, constraints = self._pending[i]
            next_constraints = constraint_values(info, f"step info of env {i}")
            self._window.append((obs, np.asarray(info[ACTION_EXECUTED], dtype=np.float32), constraints, next_constraints))
            if dones[i]:
                next_constraints = constraint_values(self.training_env.unwrapped.reset_infos[i], f"reset info of env {i}")
            self._pending[i] = (new_obs[i], next_constraints)
        self._since_refit += len(dones)
        if self._since_refit >= self.refit_freq and len(self._window) >= self.min_samples:
            self._since_refit = 0
            self.refit()
        return True

    def recent_transitions(self) -> Transitions:
        """:return: the kept transitions, with only the one-step rows valid"""
        model = self.models[0]
        obs, actions, constraints, next_constraints = (np.stack(column) for column in zip(*self._window, strict=True))
        n, k = constraints.shape
        valid = np.zeros((n, model.num_outputs), dtype=bool)
        valid[:, :k] = True
        padded = np.zeros((n, model.num_outputs))
        padded[:, :k] = next_constraints
        return Transitions(obs.reshape(n, -1), actions.reshape(n, -1), constraints, padded, valid, num_episodes=0)

    def refit(self) -> dict[str, float]:
        """
        Fine-tune the model on the kept transitions and recalibrate its one-step margin.

        :return: the logged values of this refit
        """
        model, data = self.models[0], self.recent_transitions()
        train, test = data.split(self.test_fraction, seed=self.seed + len(self.history))
        k = model.num_constraints
        before = min(evaluate_fit(model, test)[1][:k])
        generator = th.Generator().manual_seed(self.seed + len(self.history))
        train_safety_model(model, train, self.epochs, self.batch_size, self.learning_rate, generator, False)
        level = self.margin_level or model.margin_level or MARGIN_LEVEL
        model.margin, model.margin_level = calibrate_margin(model, test, level, rows=range(k)), level
        for other in self.models[1:]:
            other.load_state_dict(model.state_dict())
            other.margin, other.margin_level = model.margin.copy(), level
            other.invalidate_cache()
        record = {
            "safety/model_r2": min(evaluate_fit(model, test)[1][:k]),
            "safety/model_r2_before": before,
            "safety/margin": float(model.margin[:k].max()),
            "safety/refit_samples": float(len(data)),
        }
        for key, value in record.items():
            self.logger.record(key, value)
        self.history.append({**record, "timesteps": float(self.num_timesteps)})
        if self.verbose >= 1:
            print(
                f"refit on {len(data)} transitions: R2 {before:.4f} -> {record['safety/model_r2']:.4f}, margin "
                f"{record['safety/margin']:.4g}"
            )
        return record
