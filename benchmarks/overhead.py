"""
Cost of the safety layer around an agent, as ratios measured in one run (issue 9's targets):

- µs per step of ``SafetyLayerWrapper(gym.make(id))`` over the bare ``gym.make(id)``, uniform random actions;
- µs of overhead per env step for 8 envs: one ``SafetyLayerVecEnvWrapper`` and 8 per-env wrappers;
- PPO (8 envs) and DDPG (the paper's networks) training throughput with the layer over without.

Times are the CPU time of this process (``time.process_time``), best of interleaved repeats, one torch thread.
Run alone with ``python benchmarks/overhead.py`` (the machine is noisy).
"""

import argparse
import time
from collections.abc import Callable
from typing import NamedTuple

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3 import DDPG, PPO
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv

from sb3_safety_layer import SafetyLayerVecEnvWrapper, SafetyLayerWrapper, SafetySignalModel, pretrain_safety_model
from sb3_safety_layer.policies import paper_ddpg_kwargs
from sb3_safety_layer.pretraining import pretrain_settings

N_ENVS = 8


class Row(NamedTuple):
    """One line of the table."""

    name: str
    plain: float
    layer: float
    unit: str
    value: float  # the compared quantity
    target: str
    passed: bool


def best_of(calls: dict[str, Callable[[], float]], repeats: int) -> dict[str, float]:
    """
    :param calls: each returns a duration
    :param repeats: rounds; each round runs every call once, interleaved
    :return: the smallest duration of each call
    """
    times: dict[str, list[float]] = {name: [] for name in calls}
    for _ in range(repeats):
        for name, call in calls.items():
            times[name].append(call())
    return {name: min(values) for name, values in times.items()}


def env_us(make: Callable[[], gym.Env], steps: int) -> Callable[[], float]:
    """:return: a call that times ``steps`` random-action steps of a new env, µs of CPU time per step"""

    def run() -> float:
        env = make()
        env.reset(seed=0)
        actions = np.random.default_rng(0).uniform(-1, 1, (steps, *env.action_space.shape)).astype(np.float32)
        start = time.process_time()
        for action in actions:
            _, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                env.reset()
        return (time.process_time() - start) / steps * 1e6

    return run


def vec_us(make: Callable[[], VecEnv], steps: int) -> Callable[[], float]:
    """:return: a call that times ``steps`` random-action vec steps of a new VecEnv, µs of CPU time per env step"""

    def run() -> float:
        venv = make()
        venv.reset()
        shape = (steps, venv.num_envs, *venv.action_space.shape)
        actions = np.random.default_rng(0).uniform(-1, 1, shape).astype(np.float32)
        start = time.process_time()
        for action in actions:
            venv.step(action)
        return (time.process_time() - start) / steps / venv.num_envs * 1e6

    return run


def step_rows(env_id: str, model: SafetySignalModel, steps: int, repeats: int, target: float | None) -> list[Row]:
    """:return: the single-env ratio and the 8-env overheads of one env"""
    single = best_of(
        {
            "bare": env_us(lambda: gym.make(env_id), steps),
            "layer": env_us(lambda: SafetyLayerWrapper(gym.make(env_id), model), steps),
        },
        repeats,
    )
    ratio = single["layer"] / single["bare"]
    rows = [
        Row(
            f"{env_id}: 1 env, step",
            single["bare"],
            single["layer"],
            "µs",
            ratio,
            f"<= {target:g}x bare" if target else "-",
            not target or ratio <= target,
        )
    ]

    def plain() -> VecEnv:
        return DummyVecEnv([lambda: gym.make(env_id)] * N_ENVS)

    vec = best_of(
        {
            "bare": vec_us(plain, steps // N_ENVS),
            "batched": vec_us(lambda: SafetyLayerVecEnvWrapper(plain(), model), steps // N_ENVS),
            "per-env": vec_us(
                lambda: DummyVecEnv([lambda: SafetyLayerWrapper(gym.make(env_id), model)] * N_ENVS), steps // N_ENVS
            ),
        },
        repeats,
    )
    for kind, target_us in (("batched", 10.0 if target else None), ("per-env", None)):
        extra = vec[kind] - vec["bare"]
        label = f"<= {target_us:g} µs" if target_us else "-"
        rows.append(
            Row(
                f"{env_id}: {N_ENVS} envs, {kind}, per env step",
                vec["bare"],
                vec[kind],
                "µs",
                extra,
                label,
                not target_us or extra <= target_us,
            )
        )
    return rows


def ppo_seconds(env_id: str, model: SafetySignalModel | None, per_env: bool, steps: int) -> Callable[[], float]:
    """:return: a call that times PPO learning ``steps`` steps on 8 envs, plain, batched layer or per-env layers"""

    def make_env() -> gym.Env:
        env = gym.make(env_id)
        return SafetyLayerWrapper(env, model) if model is not None and per_env else env

    def run() -> float:
        venv: VecEnv = DummyVecEnv([make_env] * N_ENVS)
        if model is not None and not per_env:
            venv = SafetyLayerVecEnvWrapper(venv, model)
        agent = PPO("MlpPolicy", venv, n_steps=256, batch_size=256, seed=0, device="cpu")
        start = time.process_time()
        agent.learn(steps)
        return time.process_time() - start

    return run


def ddpg_seconds(env_id: str, model: SafetySignalModel | None, steps: int) -> Callable[[], float]:
    """:return: a call that times DDPG with the paper's networks learning ``steps`` steps"""

    def run() -> float:
        env = gym.make(env_id)
        if model is not None:
            env = SafetyLayerWrapper(env, model)
        agent = DDPG(
            env=env, seed=0, learning_starts=100, device="cpu", **paper_ddpg_kwargs(int(np.prod(env.action_space.shape)))
        )
        start = time.process_time()
        agent.learn(steps)
        return time.process_time() - start

    return run


def training_rows(
    ball3d: SafetySignalModel, ball1d: SafetySignalModel, ppo_steps: int, ddpg_steps: int, repeats: int
) -> list[Row]:
    """:return: the training throughput ratios (plain time over layer time)"""
    ppo = best_of(
        {
            "plain": ppo_seconds("Ball3D-v0", None, False, ppo_steps),
            "batched": ppo_seconds("Ball3D-v0", ball3d, False, ppo_steps),
            "per-env": ppo_seconds("Ball3D-v0", ball3d, True, ppo_steps),
        },
        repeats,
    )
    ddpg = best_of(
        {"plain": ddpg_seconds("Ball1D-v0", None, ddpg_steps), "layer": ddpg_seconds("Ball1D-v0", ball1d, ddpg_steps)}, repeats
    )
    rows = []
    for kind, target in (("batched", 0.9), ("per-env", None)):
        ratio = ppo["plain"] / ppo[kind]
        rows.append(
            Row(
                f"PPO Ball3D-v0, {N_ENVS} envs, {kind} layer: throughput",
                ppo_steps / ppo["plain"],
                ppo_steps / ppo[kind],
                "steps/s",
                ratio,
                f">= {target:g}x plain" if target else "-",
                not target or ratio >= target,
            )
        )
    ratio = ddpg["plain"] / ddpg["layer"]
    rows.append(
        Row(
            "DDPG Ball1D-v0, paper's nets: throughput",
            ddpg_steps / ddpg["plain"],
            ddpg_steps / ddpg["layer"],
            "steps/s",
            ratio,
            ">= 0.98x plain",
            ratio >= 0.98,
        )
    )
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=20_000, help="env steps per step-overhead timing")
    parser.add_argument("--ppo-steps", type=int, default=16_384, help="PPO steps per throughput run")
    parser.add_argument("--ddpg-steps", type=int, default=2_000, help="DDPG steps per throughput run")
    parser.add_argument("--repeats", type=int, default=3, help="interleaved runs of each kind")
    args = parser.parse_args()
    th.set_num_threads(1)
    print(f"torch {th.__version__}, {th.get_num_threads()} thread; CPU time of this process, best of {args.repeats}")
    models = {  # short pre-training, each env's PRETRAIN_DEFAULTS (Arena: drift term, 20-step horizon)
        env_id: pretrain_safety_model(env_id, **pretrain_settings(env_id, n_steps=20_000, epochs=5, seed=0))[0]
        for env_id in ("Ball1D-v0", "Ball3D-v0", "SpaceshipArena-v0")
    }
    rows = step_rows("Ball3D-v0", models["Ball3D-v0"], args.steps, args.repeats, target=4.0)
    rows += step_rows("SpaceshipArena-v0", models["SpaceshipArena-v0"], args.steps, args.repeats, target=None)
    rows += training_rows(models["Ball3D-v0"], models["Ball1D-v0"], args.ppo_steps, args.ddpg_steps, args.repeats)
    print(f"{'measure':<50} {'plain':>9} {'layer':>9} {'unit':>8} {'ratio/+':>8}  target")
    for row in rows:
        verdict = "" if row.target == "-" else ("ok" if row.passed else "MISSED")
        print(f"{row.name:<50} {row.plain:9.1f} {row.layer:9.1f} {row.unit:>8} {row.value:8.2f}  {row.target} {verdict}")


if __name__ == "__main__":
    main()
