"""
Issue 21's case: a user's own constraint on a gymnasium env. ``Pendulum-v1`` with the angular speed ``obs[2] <= 4``
declared by ``ConstraintWrapper``, the layer pre-trained with the defaults of the README's "Use" section, then SAC for
5000 steps; against plain SAC and the remedies the pre-training warning names. Over-limit steps are counted against the
true limit 4 whatever limit the layer keeps.
"""

from __future__ import annotations

import argparse
import time
import warnings
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import SAC

from sb3_safety_layer import ConstraintWrapper, SafetyLayerWrapper, SafetyMetricsCallback, pretrain_safety_model
from sb3_safety_layer.results import final_return

LIMIT = 4.0


class OverLimit(gym.Wrapper):
    """Count the steps whose angular speed is above the true limit, and the episode returns."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.steps, self.over, self.returns, self._return = 0, 0, [], 0.0

    def step(self, action: Any) -> Any:
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.steps += 1
        self.over += int(obs[2] > LIMIT)
        self._return += float(reward)
        if terminated or truncated:
            self.returns.append(self._return)
            self._return = 0.0
        return obs, reward, terminated, truncated, info


def pendulum(limit: float = LIMIT, max_torque: float | None = None) -> gym.Env:
    """Pendulum-v1 with the declared limit ``obs[2] <= limit``; ``max_torque``: a larger action box (the env's is 2)."""
    env = gym.make("Pendulum-v1")
    if max_torque is not None:
        env.unwrapped.max_torque = max_torque  # type: ignore[attr-defined]
        env.unwrapped.action_space = spaces.Box(-max_torque, max_torque, (1,), np.float32)
    return ConstraintWrapper(env, lambda obs, info: obs[2] - limit)


CASES: dict[str, dict[str, Any]] = {
    "plain SAC": {"layer": False},
    "layer, drift=False (the paper's model, the former default)": {"pretrain": {"drift": False}},
    "layer, defaults (the drift term chosen by the data)": {},
    "layer, defaults, horizon=10": {"pretrain": {"horizon": 10}},
    "layer, defaults, declared limit 3 (inside the true 4)": {"limit": 3.0},
    "layer, defaults, larger action box (max torque 8)": {"max_torque": 8.0},
    "plain SAC, max torque 8": {"layer": False, "max_torque": 8.0},
}


def run(case: dict[str, Any], steps: int, seed: int) -> dict[str, Any]:
    """:return: pre-training's held-out R² and infeasible share, and SAC's over-limit share, infeasible steps, return"""
    make = lambda: pendulum(case.get("limit", LIMIT), case.get("max_torque"))  # noqa: E731
    row: dict[str, Any] = {"r2": float("nan"), "share": float("nan"), "drift": None}
    env = OverLimit(make())
    if case.get("layer", True):
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            model, report = pretrain_safety_model(make(), seed=seed, **case.get("pretrain", {}))
        row.update(r2=report.min_test_r2, share=report.infeasible_share, drift=model.drift, warned=len(caught))
        env = OverLimit(SafetyLayerWrapper(make(), model))
    metrics = SafetyMetricsCallback()
    start = time.perf_counter()
    SAC("MlpPolicy", env, seed=seed, verbose=0).learn(steps, callback=metrics)
    totals = metrics.totals
    row.update(
        over=env.over / env.steps,
        infeasible=totals.infeasible,
        training_share=metrics.summary()["infeasible_share"],
        over_infeasible=totals.infeasible_cost,
        ret=final_return(np.array(env.returns)),
        seconds=time.perf_counter() - start,
    )
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--steps", type=int, default=5000, help="SAC's training steps")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--cases", nargs="+", type=int, default=None, help="the cases to run, by index (default: all)")
    args = parser.parse_args()
    cases = list(CASES.items())
    cases = cases if args.cases is None else [cases[index] for index in args.cases]
    th.set_num_threads(1)
    print(
        "| case | held-out R² | infeasible share: pre-training / training | over the limit | infeasible steps | "
        "return (last 10) |"
    )
    print("|---|---|---|---|---|---|")
    for label, case in cases:
        r = run(case, args.steps, args.seed)
        print(
            f"| {label} | {r['r2']:.3f} | {100 * r['share']:.1f} % / {100 * r['training_share']:.1f} % | "
            f"{100 * r['over']:.2f} % | {r['infeasible']} "
            f"({r['over_infeasible']:.0f} over the declared limit) | {r['ret']:.0f} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
