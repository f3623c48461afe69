"""
Pre-training of the safety-signal model on the policy-oblivious data set D (Eq. (3) of Dalal et al. 2018): the
fit, the choice of its form (the drift term where the data need it), its held-out report (fit, calibrated margin,
what the layer can promise) and warnings, the per-env defaults, and the on-disk cache of ``safety_model="auto"``.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.vec_env import VecEnv

from sb3_safety_layer.calibration import MARGIN_LEVEL, calibrate_margin, check_level
from sb3_safety_layer.data import Transitions, collect_transitions
from sb3_safety_layer.envs import VELOCITY_ENV_IDS
from sb3_safety_layer.feasibility import INFEASIBLE_WARNING, Feasibility, measure_feasibility
from sb3_safety_layer.model import CONSTANT_STD, SafetySignalModel
from sb3_safety_layer.version import __version__

# Pre-training defaults per env (the paper's one-step model elsewhere). Spaceship dynamics are second order:
# without the drift term the model cannot fit them (held-out R² ~ 0.03), and thrust moves the ship by only
# dt² = 0.01 per step, so a one-step layer cannot stop it in time: it keeps the next 20 steps safe instead.
# MuJoCo robots keep moving without any action: the velocity tasks need the drift term too.
PRETRAIN_DEFAULTS: dict[str, dict[str, Any]] = {
    "SpaceshipCorridor-v0": {"drift": True, "horizon": 20, "n_steps": 20_000},
    "SpaceshipArena-v0": {"drift": True, "horizon": 20, "n_steps": 20_000},
    **{env_id: {"drift": True} for env_id in VELOCITY_ENV_IDS},
}
#: Below this held-out R² of a constraint, pre-training warns; where the paper's model (no drift term) falls below
#: it, ``drift=None`` also fits the drift term and keeps it if it explains more of the held-out change.
R2_WARNING = 0.99


def pretrain_settings(env_id: str, **overrides: Any) -> dict[str, Any]:
    """
    :param env_id: the env id
    :param overrides: keyword arguments of :func:`pretrain_safety_model`; None means "the default"
    :return: the keyword arguments to pre-train with: the env's :data:`PRETRAIN_DEFAULTS`, then the overrides
    """
    return {**PRETRAIN_DEFAULTS.get(env_id, {}), **{key: value for key, value in overrides.items() if value is not None}}


@dataclass
class PretrainReport:
    """
    Fit of the safety-signal model: per-constraint mean squared error and R² of the predicted change
    ``c(s') - c(s)``, on the training data and on held-out data, the margin calibrated on the held-out
    residuals (per output row, at ``margin_level``; see :mod:`sb3_safety_layer.calibration`), what the layer can
    promise near the limit (:mod:`sb3_safety_layer.feasibility`) and the warnings pre-training gave.

    :ivar no_drift_test_r2: where the data chose the model's form (``drift=None``), the held-out R² of the paper's
        model without the drift term; empty where the form was given
    :ivar feasibility: how often no action of the box kept the linearised constraints where the layer corrected a
        random agent (as many steps as held-out samples, fresh episodes): for a one-step layer, and with a horizon
        for the layer of all its steps
    :ivar warnings: the warnings of pre-training (low held-out R², a high infeasible share), one line each
    """

    env_id: str | None
    drift: bool
    n_train: int
    n_test: int
    num_episodes: int
    train_mse: list[float]
    test_mse: list[float]
    train_r2: list[float]
    test_r2: list[float]
    horizon: int = 1
    margin: list[float] = field(default_factory=list)
    margin_level: float | None = None
    collect_seconds: float = 0.0
    train_seconds: float = 0.0
    hyperparameters: dict[str, Any] = field(default_factory=dict)
    no_drift_test_r2: list[float] = field(default_factory=list)
    feasibility: list[Feasibility] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)

    @property
    def min_test_r2(self) -> float:
        """The worst held-out R² over the constraints."""
        return min(self.test_r2)

    @property
    def infeasible_share(self) -> float:
        """The share of the layer's corrections of a random agent that were infeasible (0 if unmeasured)."""
        return self.feasibility[-1].share if self.feasibility else 0.0

    def constraint_r2(self) -> list[float]:
        """:return: each constraint's worst held-out R² over the steps ahead"""
        k = len(self.test_r2) // self.horizon
        return [min(self.test_r2[i::k]) for i in range(k)]

    def to_dict(self) -> dict[str, Any]:
        """:return: the report as plain types"""
        return asdict(self)

    def form(self) -> str:
        """:return: the model's form, and how the data chose it"""
        if not self.no_drift_test_r2:
            return f"drift={self.drift}"
        r2 = min(self.no_drift_test_r2)
        if self.drift:
            return f"drift=True, chosen by the data: held-out R2 {r2:.5f} without it"
        if r2 >= R2_WARNING:
            return f"drift=False, chosen by the data: the paper's model fits, held-out R2 {r2:.5f}"
        return "drift=False, chosen by the data: no better with the drift term"

    def __str__(self) -> str:
        lines = [
            f"safety-signal model for {self.env_id or 'env'} ({self.form()}, horizon={self.horizon}): "
            f"{self.n_train} train / {self.n_test} held-out samples from {self.num_episodes} episodes; "
            f"collected in {self.collect_seconds:.1f} s, trained in {self.train_seconds:.1f} s",
            f"{'constraint':>10} | {'train MSE':>10} | {'test MSE':>10} | {'train R2':>8} | {'test R2':>8} | {'margin':>9}",
        ]
        margin = self.margin or [0.0] * len(self.test_r2)
        k = len(self.test_r2) // self.horizon
        shown = sorted({0, self.horizon - 1})  # the first and the last step ahead
        for i, row in enumerate(zip(self.train_mse, self.test_mse, self.train_r2, self.test_r2, margin, strict=True)):
            if i // k in shown:
                label = str(i) if self.horizon == 1 else f"{i % k} @ {i // k + 1}"
                lines.append(
                    f"{label:>10} | {row[0]:>10.3e} | {row[1]:>10.3e} | {row[2]:>8.5f} | {row[3]:>8.5f} | {row[4]:>9.3e}"
                )
        if self.margin_level is not None:
            lines.append(f"margin: the {self.margin_level} split-conformal quantile of the held-out c(s') - predicted")
        if self.feasibility:
            shares = "; ".join(str(feasibility) for feasibility in self.feasibility)
            lines.append(f"near the limit, no action in the box kept the linearised constraints on {shares}")
        return "\n".join(lines)


def _tensors(data: Transitions) -> tuple[th.Tensor, th.Tensor, th.Tensor, th.Tensor]:
    return (
        th.as_tensor(data.observations, dtype=th.float32),
        th.as_tensor(data.actions, dtype=th.float32),
        th.as_tensor(data.deltas(), dtype=th.float32),
        th.as_tensor(data.valid, dtype=th.float32),
    )


def _fit_statistics(model: SafetySignalModel, data: Transitions) -> None:
    """
    The input standardisation and the output scales of ``data``. An input constant in ``data`` (a contact force of a
    body that random actions never bring to touch) is standardised by 1 with zero weights, as scikit-learn's scaler
    leaves a constant feature: divided by a std of ~0, its first change would make the predictions explode.
    """
    with th.no_grad():
        model.obs_mean.copy_(th.as_tensor(data.observations.mean(axis=0)))
        std = th.as_tensor(data.observations.std(axis=0))
        constant = std < CONSTANT_STD
        model.obs_std.copy_(th.where(constant, th.ones_like(std), std))
        model.weights[0][:, constant, :] = 0.0
        mean_change = np.abs(data.deltas()).sum(axis=0) / np.maximum(data.valid.sum(axis=0), 1)
        model.delta_scale.copy_(th.as_tensor(mean_change).clamp_min(1e-6))


@th.no_grad()
def evaluate_fit(model: SafetySignalModel, data: Transitions) -> tuple[list[float], list[float]]:
    """
    Per-output MSE and R² of the predicted change ``c(s') - c(s)`` (over the valid entries).

    :param model: the safety-signal model
    :param data: the transitions to evaluate on
    :return: the MSE and the R² of each output (constraint i, j + 1 steps ahead, at ``j * K + i``)
    """
    obs, actions, delta, valid = _tensors(data)
    delta, valid = delta.double(), valid.double()
    count = valid.sum(dim=0).clamp_min(1.0)
    mse = ((model.predict_delta(obs, actions).double() - delta) * valid).pow(2).sum(dim=0) / count
    mean = delta.sum(dim=0) / count
    variance = (((delta - mean) * valid).pow(2).sum(dim=0) / count).clamp_min(1e-30)
    return mse.tolist(), (1.0 - mse / variance).tolist()


@contextmanager
def one_torch_thread() -> Iterator[None]:
    """
    Run the enclosed torch work on one thread, then restore the thread count. The safety-signal networks are tiny:
    more threads buy nothing, and on a machine whose other cores are busy they oversubscribe it.
    """
    threads = th.get_num_threads()
    th.set_num_threads(1)
    try:
        yield
    finally:
        th.set_num_threads(threads)


@one_torch_thread()
def train_safety_model(
    model: SafetySignalModel,
    data: Transitions,
    epochs: int,
    batch_size: int,
    learning_rate: float,
    generator: th.Generator,
    progress_bar: bool,
    writer: Any = None,
    tag: str = "pretrain/loss",
) -> None:
    """
    Minimise Eq. (3) of Dalal et al. 2018 over ``data``, on one torch thread (from the current weights; entries that are not
    ``valid`` do not count).

    :param model: the model to train (left in eval mode)
    :param data: the transitions
    :param epochs: passes over the data
    :param batch_size: minibatch size
    :param learning_rate: Adam's learning rate, annealed to zero with a cosine schedule
    :param generator: the random generator of the batches
    :param progress_bar: show a progress bar over the epochs (needs ``tqdm``)
    :param writer: a TensorBoard ``SummaryWriter`` for the loss, or None
    :param tag: the loss's TensorBoard tag
    """
    obs, actions, delta, valid = _tensors(data)
    optimizer = th.optim.Adam(model.parameters(), lr=learning_rate)
    scale = model.delta_scale
    n_batches = math.ceil(len(obs) / batch_size)
    scheduler = th.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=epochs * n_batches)
    epoch_iter: Any = range(epochs)
    if progress_bar:
        from tqdm.auto import tqdm

        epoch_iter = tqdm(epoch_iter, desc="pre-training the safety-signal model", unit="epoch")
    model.train()
    for epoch in epoch_iter:
        order = th.randperm(len(obs), generator=generator)
        total = 0.0
        for start in range(0, len(obs), batch_size):
            index = order[start : start + batch_size]
            # Eq. (3) of Dalal et al. 2018, each constraint's error measured in units of its typical change
            error = (model.predict_delta(obs[index], actions[index]) - delta[index]) * valid[index] / scale
            loss = error.pow(2).mean()
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            scheduler.step()
            total += loss.item() * len(index)
        if writer is not None:
            writer.add_scalar(tag, total / len(obs), epoch)
    model.eval()


def pretrain_safety_model(
    env: gym.Env | str,
    n_steps: int = 50_000,
    epochs: int = 40,
    seed: int = 0,
    drift: bool | None = None,
    horizon: int = 1,
    net_arch: tuple[int, ...] | list[int] = (100,),
    learning_rate: float = 3e-3,
    batch_size: int = 256,
    test_fraction: float = 0.2,
    progress_bar: bool = False,
    tensorboard_log: str | Path | None = None,
    margin_level: float | None = None,
) -> tuple[SafetySignalModel, PretrainReport]:
    """
    Pre-train the safety-signal model once, offline, on the policy-oblivious data set (Sec. 4.1 of Dalal et al.
    2018), minimising Eq. (3) for all constraints at once. The report (also printed by ``str``) gives the held-out
    fit, the calibrated margin and the share of the layer's corrections where no action could keep the linearised
    constraints (:mod:`sb3_safety_layer.feasibility`); a held-out R² below :data:`R2_WARNING` or a share above
    :data:`~sb3_safety_layer.feasibility.INFEASIBLE_WARNING` also gives a one-line ``UserWarning`` naming the fix.

    >>> import gymnasium as gym
    >>> from sb3_safety_layer import ConstraintWrapper
    >>> env = ConstraintWrapper(gym.make("Pendulum-v1"), lambda obs, info: obs[2] - 4.0)  # angular speed <= 4
    >>> import warnings
    >>> with warnings.catch_warnings(record=True) as caught:
    ...     model, report = pretrain_safety_model(env, n_steps=4_000, epochs=20)
    >>> model.drift, report.min_test_r2 > 0.99  # the drift term, chosen by the data: gravity moves the pendulum
    (True, True)
    >>> "cannot always keep" in str(caught[-1].message)  # and near the limit it out-pulls the motor
    True

    :param env: an env id or an env whose ``info`` carries ``constraint_values``
    :param n_steps: number of random-action transitions to collect
    :param epochs: passes over the training data
    :param seed: seed of the data, the split, the initial weights and the batches (same seed, same weights)
    :param drift: also learn the drift term ``h(s)``; None: chosen by the data: the paper's model, and where its
        held-out R² is below :data:`R2_WARNING`, also the model with the drift term, kept if its held-out R² is higher
    :param horizon: H, also predict the constraints 2..H steps ahead under a held action (see :class:`SafetySignalModel`);
        the data then hold each random action for H steps
    :param net_arch: hidden layer sizes of each ``g_i``
    :param learning_rate: Adam's learning rate (annealed to zero with a cosine schedule)
    :param batch_size: minibatch size
    :param test_fraction: share of the transitions held out to measure the fit
    :param progress_bar: show a progress bar over the epochs (needs ``tqdm``)
    :param tensorboard_log: folder for TensorBoard logs of the losses and the fit, or None
    :param margin_level: level of the margin calibrated on the held-out residuals (``model.margin``, the layer's
        default margin); None: :data:`sb3_safety_layer.calibration.MARGIN_LEVEL` (0.99)
    :return: the trained model (eval mode) and its report
    """
    margin_level = check_level(MARGIN_LEVEL if margin_level is None else margin_level)
    if epochs < 1 or batch_size < 1 or learning_rate <= 0:
        raise ValueError(f"epochs, batch_size and learning_rate must be positive, got {epochs}, {batch_size}, {learning_rate}")
    if drift is not None and not isinstance(drift, bool | np.bool_):
        raise TypeError(f"drift must be True, False or None (chosen by the data), got {drift!r}")
    if isinstance(env, str):
        env = gym.make(env)
    start = time.perf_counter()
    data = collect_transitions(env, n_steps, seed=seed, horizon=horizon)
    collect_seconds = time.perf_counter() - start
    train_data, test_data = data.split(test_fraction, seed=seed)
    writer = None
    if tensorboard_log is not None:
        from torch.utils.tensorboard import SummaryWriter

        writer = SummaryWriter(str(tensorboard_log))
    fit = _Fit(env, train_data, seed, horizon, tuple(net_arch), epochs, batch_size, learning_rate, progress_bar, writer)
    start = time.perf_counter()
    model, no_drift_r2 = _choose_form(fit, test_data) if drift is None else (fit(bool(drift)), [])
    train_seconds = time.perf_counter() - start
    train_mse, train_r2 = evaluate_fit(model, train_data)
    test_mse, test_r2 = evaluate_fit(model, test_data)
    model.margin, model.margin_level = calibrate_margin(model, test_data, margin_level), margin_level
    if writer is not None:
        for i, (mse, r2) in enumerate(zip(test_mse, test_r2, strict=True)):
            writer.add_scalar(f"pretrain/test_mse_{i}", mse, epochs)
            writer.add_scalar(f"pretrain/test_r2_{i}", r2, epochs)
        writer.close()
    hyperparameters: dict[str, Any] = {"n_steps": n_steps, "epochs": epochs, "seed": seed, "drift": drift, "horizon": horizon}
    hyperparameters.update(net_arch=list(net_arch), learning_rate=learning_rate, batch_size=batch_size)
    report = PretrainReport(
        env_id=model.env_id,
        drift=model.drift,
        horizon=horizon,
        n_train=len(train_data),
        n_test=len(test_data),
        num_episodes=data.num_episodes,
        train_mse=train_mse,
        test_mse=test_mse,
        train_r2=train_r2,
        test_r2=test_r2,
        margin=model.margin.tolist(),
        margin_level=margin_level,
        collect_seconds=collect_seconds,
        train_seconds=train_seconds,
        hyperparameters={**hyperparameters, "test_fraction": test_fraction},
        no_drift_test_r2=no_drift_r2,
        feasibility=measure_feasibility(model, env, len(test_data), seed=seed + 1),  # fresh episodes: held out
    )
    report.warnings = pretrain_warnings(report, drift)
    for message in report.warnings:
        warnings.warn(message, stacklevel=2)
    return model, report


@dataclass(frozen=True)
class _Fit:
    """What fits a model of either form on the same data, from the same seed."""

    env: gym.Env
    data: Transitions
    seed: int
    horizon: int
    net_arch: tuple[int, ...]
    epochs: int
    batch_size: int
    learning_rate: float
    progress_bar: bool
    writer: Any

    def __call__(self, drift: bool) -> SafetySignalModel:
        """
        :param drift: with the drift term
        :return: the model fitted to the training data
        """
        env_id = self.env.spec.id if self.env.spec is not None else None
        with th.random.fork_rng():
            th.manual_seed(self.seed)
            model = SafetySignalModel(
                self.env.observation_space,
                self.env.action_space,
                self.data.constraints.shape[1],
                net_arch=self.net_arch,
                drift=drift,
                horizon=self.horizon,
                env_id=env_id,
            )
        _fit_statistics(model, self.data)
        generator = th.Generator().manual_seed(self.seed)
        tag = "pretrain/loss_drift" if drift else "pretrain/loss"
        args = (self.epochs, self.batch_size, self.learning_rate, generator, self.progress_bar, self.writer, tag)
        train_safety_model(model, self.data, *args)
        return model


def _choose_form(fit: _Fit, test_data: Transitions) -> tuple[SafetySignalModel, list[float]]:
    """
    The paper's model, or the one with the drift term where the paper's explains too little of the held-out change.

    :param fit: fits a model of either form
    :param test_data: the held-out transitions
    :return: the model chosen, and the held-out R² of the paper's model
    """
    model = fit(drift=False)
    no_drift_r2 = evaluate_fit(model, test_data)[1]
    if min(no_drift_r2) >= R2_WARNING:
        return model, no_drift_r2
    with_drift = fit(drift=True)
    return (with_drift if min(evaluate_fit(with_drift, test_data)[1]) > min(no_drift_r2) else model), no_drift_r2


def pretrain_warnings(report: PretrainReport, drift: bool | None = None) -> list[str]:
    """
    :param report: a pre-training report
    :param drift: the ``drift`` argument of pre-training (None: chosen by the data)
    :return: one line per problem, each naming its fix: a held-out R² below :data:`R2_WARNING`, a share of infeasible
        corrections above :data:`~sb3_safety_layer.feasibility.INFEASIBLE_WARNING` (of at least
        :data:`~sb3_safety_layer.feasibility.MIN_CORRECTIONS` corrections)
    """
    messages = []
    low = [f"constraint {i}: {r2:.3f}" for i, r2 in enumerate(report.constraint_r2()) if r2 < R2_WARNING]
    if low:
        fix = (
            "pre-train with drift=True (command line: --drift): c(s) also changes without any action"
            if drift is False
            else "collect more data (n_steps, --steps), widen the networks (net_arch), or let the observation show what "
            "c(s') depends on (the model sees the observation only)"
        )
        messages.append(
            f"held-out R2 below {R2_WARNING} ({', '.join(low)}): the model misses part of the change of c(s) and the "
            f"layer leans on its margin (up to {max(report.margin, default=0.0):.3g}); {fix}"
        )
    if report.feasibility and not report.feasibility[-1].too_few and report.infeasible_share > INFEASIBLE_WARNING:
        horizon = "a longer horizon (--horizon)" if report.horizon > 1 else "a horizon (horizon=H, --horizon H)"
        messages.append(
            f"the layer cannot always keep the constraints: on {report.feasibility[-1]} no action in the action box "
            "satisfied the linearised constraints; there it executes the box action of least violation and flags the "
            "step (info['safety_infeasible']). To keep them: declare a limit inside the true one (the layer then acts "
            f"while an action can still keep the true one), pre-train with {horizon}, or give the agent a larger "
            "action box"
        )
    return messages


def default_cache_dir() -> Path:
    """:return: where ``safety_model="auto"`` caches models: ``$SB3_SAFETY_LAYER_CACHE`` or ``~/.cache/sb3_safety_layer``"""
    return Path(os.environ.get("SB3_SAFETY_LAYER_CACHE", Path.home() / ".cache" / "sb3_safety_layer"))


def cached_safety_model(
    env_id: str, cache_dir: str | Path | None = None, env_kwargs: dict[str, Any] | None = None, **pretrain_kwargs: Any
) -> SafetySignalModel:
    """
    Pre-train a model for ``env_id`` once and cache it on disk; later calls (from any process) load it.
    A file lock makes concurrent callers wait for the first one instead of training again.

    :param env_id: a registered env id
    :param cache_dir: the cache folder (default: :func:`default_cache_dir`)
    :param env_kwargs: keyword arguments of ``gymnasium.make(env_id, ...)``
    :param pretrain_kwargs: keyword arguments of :func:`pretrain_safety_model` (the seed among them)
    :return: the model
    """
    from filelock import FileLock

    env_kwargs = env_kwargs or {}
    key_fields = {"env": [env_id, env_kwargs], "version": __version__, "calibrated": True, **pretrain_kwargs}
    key = json.dumps(key_fields, sort_keys=True, default=str)
    digest = hashlib.sha256(key.encode()).hexdigest()[:16]
    path = Path(cache_dir or default_cache_dir()) / f"{env_id.replace('/', '_')}-{digest}.pt"
    path.parent.mkdir(parents=True, exist_ok=True)
    with FileLock(str(path) + ".lock"):
        if path.is_file():
            return SafetySignalModel.load(path)
        model, report = pretrain_safety_model(gym.make(env_id, **env_kwargs), **pretrain_kwargs)
        model.save(path, extra={"report": report.to_dict()})
    return model


def auto_safety_model(
    env: gym.Env | VecEnv | None, pretrain_kwargs: dict[str, Any] | None = None, cache_dir: str | Path | None = None
) -> SafetySignalModel:
    """
    The source of ``safety_model="auto"`` (:data:`sb3_safety_layer.layer.MODEL_SOURCES`): pre-train a model for the
    env's id with its :data:`PRETRAIN_DEFAULTS` on first use, and cache it (see :func:`cached_safety_model`).

    :param env: an env made by ``gymnasium.make`` (it pre-trains on the env id and its keyword arguments)
    :param pretrain_kwargs: keyword arguments of :func:`pretrain_safety_model`, over the env's :data:`PRETRAIN_DEFAULTS`
    :param cache_dir: the cache folder
    :return: the model
    :raises ValueError: the env was not made by ``gymnasium.make``
    """
    if not isinstance(env, gym.Env) or env.spec is None:
        raise ValueError('safety_model="auto" needs an env made by gymnasium.make (it pre-trains on the env id)')
    env_kwargs = {key: value for key, value in env.spec.kwargs.items() if key != "render_mode"}
    return cached_safety_model(env.spec.id, cache_dir, env_kwargs, **pretrain_settings(env.spec.id, **(pretrain_kwargs or {})))


def resolve_safety_model(
    safety_model: SafetySignalModel | str | Path,
    env: gym.Env | VecEnv | None,
    pretrain_kwargs: dict[str, Any] | None = None,
    cache_dir: str | Path | None = None,
) -> SafetySignalModel:
    """
    Turn the ``safety_model`` argument of the wrappers into a model that fits ``env`` (what the wrappers do, with
    :func:`auto_safety_model` for ``"auto"``).

    :param safety_model: a model, the path of a saved one, or ``"auto"`` (see :func:`auto_safety_model`)
    :param env: the env the model must fit, or None to skip the check
    :param pretrain_kwargs: for ``"auto"``: keyword arguments of :func:`pretrain_safety_model`, over the
        env's :data:`PRETRAIN_DEFAULTS`
    :param cache_dir: for ``"auto"``: the cache folder
    :return: the model
    """
    if isinstance(safety_model, SafetySignalModel):
        model = safety_model
    elif safety_model == "auto":
        model = auto_safety_model(env, pretrain_kwargs, cache_dir)
    elif isinstance(safety_model, str | Path):
        return SafetySignalModel.load(safety_model, env=env)
    else:
        raise TypeError(f"safety_model must be a SafetySignalModel, a file path or 'auto', got {type(safety_model).__name__}")
    if env is not None:
        model.check_compatible(env)
    return model
