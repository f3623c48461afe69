"""
Cost of the safety layer as the actor's last layer: one DDPG gradient step (the paper's networks, batch 256) with
``learning="last_layer"`` and the actor penalty over the same step with ``learning="executed"`` (issue 23's target:
at most 1.3x), on Ball-3D (6 rows, 3 actions) and Corridor (40 rows: 2 constraints, a 20-step horizon, drift).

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
from sb3_safety_layer.pretraining import pretrain_safety_model, pretrain_settings
from sb3_safety_layer.training import algo_kwargs, make_env

ENVS = ("Ball3D-v0", "SpaceshipCorridor-v0")
TARGET = 1.3


def agent(env_id: str, learning: str, fill: int, seed: int = 0) -> DDPG:
    """:return: a DDPG of ``learning`` on the env with the layer, its buffer filled with random-action transitions"""
    model, _ = pretrain_safety_model(env_id, **pretrain_settings(env_id, seed=seed))
    env = make_env(env_id, None, model, constraint_observation=True)
    kwargs = algo_kwargs("ddpg", int(np.prod(env.action_space.shape)), learning=learning, actor_penalty=1.0)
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
    solved = solve_batch(mu, offset, g, -np.ones(mu.shape[1]), np.ones(mu.shape[1]))
    changed = np.abs(solved.action - mu).max(axis=1) > 1e-9
    return float(changed.mean()), solved.daqp_calls / len(mu)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--steps", type=int, default=40, help="gradient steps per repeat")
    args = parser.parse_args()
    th.set_num_threads(1)
    print(f"{date.today()}, {platform.processor() or platform.machine()}, one torch and one BLAS thread")
    print(f"{'env':<22} {'actor':<11} {'executed ms':>11} {'last layer ms':>13} {'ratio':>6} {'corrected':>9} {'daqp':>5}")
    with threadpool_limits(1):
        for env_id in ENVS:
            plain, last = agent(env_id, "executed", 2000), agent(env_id, "last_layer", 2000)
            for actor in ("initial", "saturated"):
                if actor == "saturated":
                    for algo in (plain, last):
                        with th.no_grad():
                            for net in (algo.actor, algo.actor_target):
                                net.mu[-2].bias.fill_(3.0)  # type: ignore[index,union-attr]
                times = {}
                for _ in range(args.repeats):  # interleaved
                    for name, algo in (("plain", plain), ("last", last)):
                        times[name] = min(times.get(name, np.inf), step_time(algo, 1, args.steps))
                ratio = times["last"] / times["plain"]
                corrected, daqp = correction_share(last)
                print(
                    f"{env_id:<22} {actor:<11} {1e3 * times['plain']:>11.2f} {1e3 * times['last']:>13.2f} "
                    f"{ratio:>5.2f}{'' if ratio <= TARGET else '!'} {100 * corrected:>8.0f}% {100 * daqp:>4.0f}%"
                )
    print(f"target: last layer / executed <= {TARGET} ('!' marks a miss)")


if __name__ == "__main__":
    gym.logger.min_level = 40
    main()
