"""
Cost of the safety layer as the actor's last layer: one DDPG gradient step (the paper's networks, batch 256) with
``learning="last_layer"`` and the actor penalty (the default: 10-step returns, the DDPG init) over the same step of
plain DDPG (no penalty, no layer in the step: issue 23's target, at most 1.3x) and of ``learning="executed"`` with
the penalty (one pass of the model over the actor's batch), on Ball-3D (6 rows, 3 actions) and Corridor (40 rows: 2
constraints, a 20-step horizon, drift). Also printed: the floor, the CPU time of what the last layer cannot skip,
the model's two passes (the actor's and the target actor's batches) alone, as a share of plain DDPG's step.

The replay buffer holds random-action transitions from random feasible starts. Two actors: as initialised (proposals
near 0, few corrected) and saturated (its last bias at +3: every proposal at a corner of the box, the case of an actor
that pushes into the faces). Also printed: the share of the batch's proposals that the step corrected and how many went
to daqp. Times are the CPU time of this process (``time.process_time``), best of interleaved repeats, one torch thread.
Run alone with ``python benchmarks/last_layer.py`` (the machine is noisy).
"""

import argparse
import platform
import time
from datetime import date

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3 import DDPG
from threadpoolctl import threadpool_limits

from sb3_safety_layer.active_set import solve_batch
from sb3_safety_layer.last_layer import LastLayerCallback
from sb3_safety_layer.model import SafetySignalModel
from sb3_safety_layer.pretraining import pretrain_safety_model, pretrain_settings
from sb3_safety_layer.training import algo_kwargs, make_env

ENVS = ("Ball3D-v0", "SpaceshipCorridor-v0")
TARGET = 1.3


def agent(env_id: str, model: SafetySignalModel, learning: str, fill: int, seed: int = 0) -> DDPG:
    """
    :return: a DDPG of ``learning`` on the env with the layer, its buffer filled with random-action transitions;
        ``plain``: the paper's DDPG, no penalty
    """
    plain = learning == "plain"
    env = make_env(env_id, None, model, constraint_observation=not plain)
    action_dim = int(np.prod(env.action_space.shape))
    kwargs = algo_kwargs("ddpg", action_dim, learning="proposed" if plain else learning, actor_penalty=0.0 if plain else 1.0)
    kwargs["learning_starts"] = fill
    algo = DDPG(env=env, seed=seed, **kwargs)
    algo.learn(fill, callback=LastLayerCallback() if learning == "last_layer" else None)  # random actions only
    return algo


def step_time(algo: DDPG, repeats: int, steps: int) -> float:
    """:return: the best CPU time of one gradient step over ``repeats`` runs of ``steps`` steps"""
    best = np.inf
    for _ in range(repeats):
        start = time.process_time()
        algo.train(gradient_steps=steps, batch_size=256)
        best = min(best, (time.process_time() - start) / steps)
    return best


def correction_share(algo: DDPG) -> tuple[float, float]:
    """:return: the share of a batch's proposals the layer corrects, and the share that goes to daqp"""
    correction = algo.policy.correction  # type: ignore[attr-defined]
    batch = algo.replay_buffer.sample(256)
    with th.no_grad():
        mu = th.tanh(algo.actor.mu[:-1](batch.observations)).double().numpy()  # type: ignore[index,operator]
    offset, g = correction.rows(batch.observations.double().numpy())
    solved = solve_batch(mu, offset, g, -np.ones(mu.shape[1]), np.ones(mu.shape[1]), few_to_daqp=True)  # as the layer
    changed = np.abs(solved.action - mu).max(axis=1) > 1e-9
    return float(changed.mean()), solved.daqp_calls / len(mu)


def rows_time(algo: DDPG, repeats: int) -> float:
    """:return: the best CPU time of the model's passes over one step's two batches (``SafetyCorrection.rows``)"""
    correction = algo.policy.correction  # type: ignore[attr-defined]
    best = np.inf
    for _ in range(repeats):
        batch = algo.replay_buffer.sample(256)
        obs, next_obs = batch.observations.double().numpy(), batch.next_observations.double().numpy()
        start = time.process_time()
        correction.rows(obs), correction.rows(next_obs)
        best = min(best, time.process_time() - start)
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--steps", type=int, default=40, help="gradient steps per repeat")
    args = parser.parse_args()
    th.set_num_threads(1)
    print(f"{date.today()}, {platform.processor() or platform.machine()}, one torch and one BLAS thread")
    print(
        f"{'env':<22} {'actor':<10} {'plain ms':>8} {'executed':>8} {'last ms':>7} {'/plain':>6} {'/executed':>9} "
        f"{'floor':>6} {'corrected':>9} {'daqp':>5}"
    )
    with threadpool_limits(1):
        for env_id in ENVS:
            model, _ = pretrain_safety_model(env_id, **pretrain_settings(env_id, seed=0))
            agents = {learning: agent(env_id, model, learning, 2000) for learning in ("plain", "executed", "last_layer")}
            for actor in ("initial", "saturated"):
                if actor == "saturated":
                    for algo in agents.values():
                        with th.no_grad():
                            for net in (algo.actor, algo.actor_target):
                                net.mu[-2].bias.fill_(3.0)  # type: ignore[index,union-attr]
                times: dict[str, float] = {}
                for _ in range(args.repeats):  # interleaved
                    for name, algo in agents.items():
                        times[name] = min(times.get(name, np.inf), step_time(algo, 1, args.steps))
                ratio, to_executed = times["last_layer"] / times["plain"], times["last_layer"] / times["executed"]
                floor = rows_time(agents["last_layer"], 20 * args.repeats) / times["plain"]
                corrected, daqp = correction_share(agents["last_layer"])
                print(
                    f"{env_id:<22} {actor:<10} {1e3 * times['plain']:>8.2f} {1e3 * times['executed']:>8.2f} "
                    f"{1e3 * times['last_layer']:>7.2f} {ratio:>5.2f}{'' if ratio <= TARGET else '!'} "
                    f"{to_executed:>9.2f} {floor:>5.2f}x {100 * corrected:>8.0f}% {100 * daqp:>4.0f}%"
                )
    print(f"target: last layer / plain <= {TARGET} ('!' marks a miss); floor: the model's two passes / plain's step")


if __name__ == "__main__":
    gym.logger.min_level = 40
    main()
