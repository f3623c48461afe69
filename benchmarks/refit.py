"""
Time of one fit of the safety-signal model (:func:`~sb3_safety_layer.pretraining.train_safety_model`, what each refit
and the pre-training run), measured in one run against the loop it replaced (a batch indexed out of the data at each
step, Adam's per-tensor update), on the same data and seed: seconds per fit (median of the repeats, interleaved),
their ratio, and whether both end at the same weights (they must: the change only copies and updates in fewer calls).

The data are random (the time does not depend on the values), of the shapes of the costliest refit (Humanoid: 348
inputs, 17 actions, a refit's 40 000 training transitions) and of the Corridor's pre-training (2 constraints over a
20-step horizon, 40 networks, 16 000 training samples).

Run: ``python benchmarks/refit.py [--repeats R] [--epochs E]``.
"""

from __future__ import annotations

import argparse
import copy
import math
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch as th

try:
    import sb3_safety_layer  # noqa: F401
except ModuleNotFoundError:  # a source checkout without `pip install -e .`
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from sb3_safety_layer import SafetySignalModel
from sb3_safety_layer.data import Transitions
from sb3_safety_layer.infos import constraint_values
from sb3_safety_layer.pretraining import PRETRAIN_DEFAULTS, _tensors, train_safety_model

#: (label, env id, samples)
CASES = (("Humanoid refit", "SB3SafeHumanoidVelocity-v0", 40_000), ("Corridor pre-training", "SpaceshipCorridor-v0", 16_000))
BATCH_SIZE, LEARNING_RATE = 256, 1e-3


def _case(env_id: str, samples: int) -> tuple[SafetySignalModel, Transitions]:
    """:return: an untrained model of the env's defaults and random transitions of its shapes"""
    env = gym.make(env_id)
    settings = PRETRAIN_DEFAULTS.get(env_id, {})
    num_constraints = len(constraint_values(env.reset(seed=0)[1], "reset info"))
    horizon = int(settings.get("horizon", 1))
    th.manual_seed(0)
    model = SafetySignalModel(env.observation_space, env.action_space, num_constraints, drift=True, horizon=horizon)
    rng = np.random.default_rng(0)
    obs_dim, action_dim = model.obs_dim, model.action_dim
    constraints = rng.standard_normal((samples, num_constraints))
    data = Transitions(
        observations=rng.standard_normal((samples, obs_dim)).astype(np.float32),
        actions=rng.uniform(-1, 1, (samples, action_dim)).astype(np.float32),
        constraints=constraints,
        next_constraints=np.tile(constraints, horizon) + 0.01 * rng.standard_normal((samples, horizon * num_constraints)),
        valid=np.ones((samples, horizon * num_constraints), dtype=bool),
        num_episodes=1,
    )
    return model, data


def _replaced_loop(model: SafetySignalModel, data: Transitions, epochs: int, generator: th.Generator) -> None:
    """The loop :func:`train_safety_model` replaced (2026-12-25): each batch indexed out of the data."""
    obs, actions, delta, valid = _tensors(data)
    optimizer = th.optim.Adam(model.parameters(), lr=LEARNING_RATE)
    scale = model.delta_scale
    scheduler = th.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=epochs * math.ceil(len(obs) / BATCH_SIZE))
    model.train()
    for _ in range(epochs):
        order = th.randperm(len(obs), generator=generator)
        for start in range(0, len(obs), BATCH_SIZE):
            index = order[start : start + BATCH_SIZE]
            error = (model.predict_delta(obs[index], actions[index]) - delta[index]) * valid[index] / scale
            loss = error.pow(2).mean()
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            scheduler.step()
            loss.item()
    model.eval()


def _fit(model: SafetySignalModel, data: Transitions, epochs: int, generator: th.Generator) -> None:
    train_safety_model(model, data, epochs, BATCH_SIZE, LEARNING_RATE, generator, False)


def _timed(
    fit: Callable[[SafetySignalModel, Transitions, int, th.Generator], None],
    model: SafetySignalModel,
    data: Transitions,
    epochs: int,
) -> tuple[float, SafetySignalModel]:
    """:return: the seconds of one fit of a copy of ``model``, and the fitted copy"""
    fitted = copy.deepcopy(model)
    start = time.perf_counter()
    fit(fitted, data, epochs, th.Generator().manual_seed(0))
    return time.perf_counter() - start, fitted


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=3, help="fits of each way, interleaved (default: 3)")
    parser.add_argument("--epochs", type=int, default=10, help="passes over the data per fit (default: 10, a refit's)")
    args = parser.parse_args()
    th.set_num_threads(1)
    th.set_flush_denormal(True)
    print(f"torch {th.__version__}, 1 thread, {args.epochs} epochs, batch {BATCH_SIZE}, median of {args.repeats}")
    print(f"{'case':>22} | {'replaced s':>10} | {'now s':>7} | {'now / replaced':>14} | same weights")
    for label, env_id, samples in CASES:
        model, data = _case(env_id, samples)
        times: dict[str, list[float]] = {"replaced": [], "now": []}
        fitted = {}
        for _ in range(args.repeats):
            for name, fit in (("replaced", _replaced_loop), ("now", _fit)):
                seconds, fitted[name] = _timed(fit, model, data, args.epochs)
                times[name].append(seconds)
        weights = [fitted[name].state_dict().values() for name in ("replaced", "now")]
        same = all(th.equal(a, b) for a, b in zip(*weights, strict=True))
        old, new = statistics.median(times["replaced"]), statistics.median(times["now"])
        print(f"{label:>22} | {old:>10.2f} | {new:>7.2f} | {new / old:>14.2f} | {same}")


if __name__ == "__main__":
    main()
