"""
HalfCheetah-v5 with a forward-speed limit under uniform random actions: share of over-limit steps without the layer,
with the default (calibrated) layer and with margin 0. Two measures of the speed: the root velocity ``obs[8]``
(issue 10's setup) and Safety-Gymnasium's ``x_velocity`` (``SB3SafeHalfCheetahVelocity-v0``).
"""

import argparse
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th

import sb3_safety_layer  # noqa: F401  (registers the envs)
from sb3_safety_layer import ConstraintWrapper, SafetyLayerWrapper, pretrain_safety_model
from sb3_safety_layer.info_keys import CONSTRAINT_VIOLATION, SAFETY_INFEASIBLE


def root_velocity_limit(obs: Any, info: dict[str, Any]) -> float:
    """HalfCheetah-v5's root velocity qvel[0] (obs[8]) within 1.0 m/s."""
    return float(obs[8]) - 1.0


def make(measure: str) -> gym.Env:
    if measure == "obs[8]":
        return ConstraintWrapper(gym.make("HalfCheetah-v5"), root_velocity_limit)
    return gym.make("SB3SafeHalfCheetahVelocity-v0", threshold=1.0)


def over_limit_share(env: gym.Env, n_steps: int, seed: int) -> tuple[float, int]:
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    over = infeasible = 0
    for _ in range(n_steps):
        _, _, terminated, truncated, info = env.step(rng.uniform(-1.0, 1.0, env.action_space.shape).astype(np.float32))
        over += info[CONSTRAINT_VIOLATION]
        infeasible += info.get(SAFETY_INFEASIBLE, False)
        if terminated or truncated:
            env.reset()
    return over / n_steps, infeasible


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--steps", type=int, default=4000, help="random-action steps per layer (default: 4000)")
    parser.add_argument("--pretrain-steps", type=int, default=50_000, help="pre-training samples (default: 50000)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    th.set_num_threads(1)
    for measure in ("obs[8]", "x_velocity"):
        model, report = pretrain_safety_model(make(measure), n_steps=args.pretrain_steps, seed=args.seed, drift=True)
        print(f"speed {measure} <= 1.0 m/s: held-out R2 {report.min_test_r2:.4f}, calibrated margin {model.margin[0]:.4f}")
        for label, margin in (("none", None), ("default (calibrated)", None), ("margin 0", 0.0)):
            env = make(measure) if label == "none" else SafetyLayerWrapper(make(measure), model, margin=margin)
            share, infeasible = over_limit_share(env, args.steps, args.seed + 1)
            print(f"  {label:>22}: {100 * share:.2f} % over-limit steps, {infeasible} infeasible corrections")


if __name__ == "__main__":
    main()
