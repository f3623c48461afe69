"""
Pre-training of the safety-signal model on the policy-oblivious data set D (Eq. (3) of Dalal et al. 2018): the
fit, its held-out report and calibrated margin, the per-env defaults, and the on-disk cache of
``safety_model="auto"``.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.vec_env import VecEnv

from sb3_safety_layer.data import Transitions, collect_transitions
from sb3_safety_layer.envs import VELOCITY_ENV_IDS
from sb3_safety_layer.model import SafetySignalModel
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
    ``c(s') - c(s)``, on the training data and on held-out data, and the margin calibrated on the held-out
    residuals (per output row, at ``margin_level``; see :mod:`sb3_safety_layer.calibration`).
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

    @property
    def min_test_r2(self) -> float:
        """The worst held-out R² over the constraints."""
        return min(self.test_r2)

    def to_dict(self) -> dict[str, Any]:
        """:return: the report as plain types"""
        return asdict(self)

    def __str__(self) -> str:
        lines = [
            f"safety-signal model for {self.env_id or 'env'} (drift={self.drift}, horizon={self.horizon}): "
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
        return "\n".join(lines)


def _tensors(data: Transitions) -> tuple[th.Tensor, th.Tensor, th.Tensor, th.Tensor]:
    return (
        th.as_tensor(data.observations, dtype=th.float32),
        th.as_tensor(data.actions, dtype=th.float32),
        th.as_tensor(data.deltas(), dtype=th.float32),
        th.as_tensor(data.valid, dtype=th.float32),
    )


def _fit_statistics(model: SafetySignalModel, data: Transitions) -> None:
    with th.no_grad():
        model.obs_mean.copy_(th.as_tensor(data.observations.mean(axis=0)))
        model.obs_std.copy_(th.as_tensor(data.observations.std(axis=0)).clamp_min(1e-6))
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
            writer.add_scalar("pretrain/loss", total / len(obs), epoch)
    model.eval()


def pretrain_safety_model(
    env: gym.Env | str,
    n_steps: int = 50_000,
    epochs: int = 40,
    seed: int = 0,
    drift: bool = False,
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
    2018), minimising Eq. (3) for all constraints at once.

    :param env: an env id or an env whose ``info`` carries ``constraint_values``
    :param n_steps: number of random-action transitions to collect
    :param epochs: passes over the training data
    :param seed: seed of the data, the split, the initial weights and the batches (same seed, same weights)
    :param drift: also learn the drift term ``h(s)``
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
    from sb3_safety_layer.calibration import MARGIN_LEVEL, calibrate_margin, check_level  # it builds on this module

    margin_level = check_level(MARGIN_LEVEL if margin_level is None else margin_level)
    if epochs < 1 or batch_size < 1 or learning_rate <= 0:
        raise ValueError(f"epochs, batch_size and learning_rate must be positive, got {epochs}, {batch_size}, {learning_rate}")
    if isinstance(env, str):
        env = gym.make(env)
    env_id = env.spec.id if env.spec is not None else None
    start = time.perf_counter()
    data = collect_transitions(env, n_steps, seed=seed, horizon=horizon)
    collect_seconds = time.perf_counter() - start
    train_data, test_data = data.split(test_fraction, seed=seed)
    generator = th.Generator().manual_seed(seed)
    with th.random.fork_rng():
        th.manual_seed(seed)
        model = SafetySignalModel(
            env.observation_space,
            env.action_space,
            data.constraints.shape[1],
            net_arch=net_arch,
            drift=drift,
            horizon=horizon,
            env_id=env_id,
        )
    _fit_statistics(model, train_data)
    writer = None
    if tensorboard_log is not None:
        from torch.utils.tensorboard import SummaryWriter

        writer = SummaryWriter(str(tensorboard_log))
    start = time.perf_counter()
    train_safety_model(model, train_data, epochs, batch_size, learning_rate, generator, progress_bar, writer)
    train_seconds = time.perf_counter() - start
    train_mse, train_r2 = evaluate_fit(model, train_data)
    test_mse, test_r2 = evaluate_fit(model, test_data)
    model.margin, model.margin_level = calibrate_margin(model, test_data, margin_level), margin_level
    if writer is not None:
        for i, (mse, r2) in enumerate(zip(test_mse, test_r2, strict=True)):
            writer.add_scalar(f"pretrain/test_mse_{i}", mse, epochs)
            writer.add_scalar(f"pretrain/test_r2_{i}", r2, epochs)
        writer.close()
    hyperparameters = {"n_steps": n_steps, "epochs": epochs, "seed": seed, "horizon": horizon, "net_arch": list(net_arch)}
    hyperparameters.update(learning_rate=learning_rate, batch_size=batch_size, test_fraction=test_fraction)
    report = PretrainReport(
        env_id=env_id,
        drift=drift,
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
        hyperparameters=hyperparameters,
    )
    return model, report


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


def resolve_safety_model(
    safety_model: SafetySignalModel | str | Path,
    env: gym.Env | VecEnv | None,
    pretrain_kwargs: dict[str, Any] | None = None,
    cache_dir: str | Path | None = None,
) -> SafetySignalModel:
    """
    Turn the ``safety_model`` argument of the wrappers into a model that fits ``env``.

    :param safety_model: a model, the path of a saved one, or ``"auto"`` (see :func:`cached_safety_model`)
    :param env: the env the model must fit, or None to skip the check
    :param pretrain_kwargs: for ``"auto"``: keyword arguments of :func:`pretrain_safety_model`, over the
        env's :data:`PRETRAIN_DEFAULTS`
    :param cache_dir: for ``"auto"``: the cache folder
    :return: the model
    """
    if isinstance(safety_model, SafetySignalModel):
        model = safety_model
    elif safety_model == "auto":
        if not isinstance(env, gym.Env) or env.spec is None:
            raise ValueError('safety_model="auto" needs an env made by gymnasium.make (it pre-trains on the env id)')
        env_kwargs = {key: value for key, value in env.spec.kwargs.items() if key != "render_mode"}
        model = cached_safety_model(
            env.spec.id, cache_dir, env_kwargs, **pretrain_settings(env.spec.id, **(pretrain_kwargs or {}))
        )
    elif isinstance(safety_model, str | Path):
        return SafetySignalModel.load(safety_model, env=env)
    else:
        raise TypeError(f"safety_model must be a SafetySignalModel, a file path or 'auto', got {type(safety_model).__name__}")
    if env is not None:
        model.check_compatible(env)
    return model
