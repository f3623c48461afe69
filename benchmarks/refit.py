"""
What one refit of the safety-signal model costs (:meth:`SafetyModelRefitCallback.refit` with its defaults: 10 epochs
over a full window of 50 000 transitions, 20 % held out), per velocity robot: the window's memory, the refit's peak
memory beyond it (numpy's allocations, traced; the torch tensors of the fit are views of them), its seconds on one
thread (median of the repeats) and, beside them, the mean of ``safety/refit_seconds`` over the refits of the committed
``layer_last`` runs (``docs/results/velocity``), which ran beside another process on a two-core machine.

The transitions are random, of each robot's shapes (the time and memory do not depend on the values); the model is
the robot's pre-training default (one hidden layer of 100 units, the drift term). The memory is traced in a refit of
its own, the time measured untraced. Run it alone on the machine.

Run: ``python benchmarks/refit.py [--repeats R] [--robots ID ...]``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
import tracemalloc
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.logger import configure

try:
    import sb3_safety_layer  # noqa: F401
except ModuleNotFoundError:  # a source checkout without `pip install -e .`
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from sb3_safety_layer import SafetySignalModel
from sb3_safety_layer.callbacks import SafetyModelRefitCallback
from sb3_safety_layer.envs import VELOCITY_ENV_IDS
from sb3_safety_layer.infos import constraint_values
from sb3_safety_layer.pretraining import pretrain_settings

#: the robots by their names in the velocity env ids (``SB3Safe<robot>Velocity-v0``)
ROBOTS = tuple(env_id.removeprefix("SB3Safe").removesuffix("Velocity-v0") for env_id in VELOCITY_ENV_IDS)
RESULTS = Path(__file__).resolve().parents[1] / "docs" / "results" / "velocity"


def _callback(env_id: str) -> SafetyModelRefitCallback:
    """:return: a refit callback of the defaults with an untrained model of the env's shapes, its window empty"""
    env = gym.make(env_id)
    num_constraints = len(constraint_values(env.reset(seed=0)[1], "reset info"))
    th.manual_seed(0)
    drift = bool(pretrain_settings(env_id).get("drift", False))
    callback = SafetyModelRefitCallback()
    agent = SAC("MlpPolicy", env, buffer_size=1, learning_starts=0)
    agent.set_logger(configure(None, []))
    callback.init_callback(agent)
    callback.models = [SafetySignalModel(env.observation_space, env.action_space, num_constraints, drift=drift)]
    return callback


def _fill(callback: SafetyModelRefitCallback) -> None:
    """Fill the callback's window with random transitions of its model's shapes."""
    model, rng, n = callback.models[0], np.random.default_rng(0), callback.buffer_size
    constraints = rng.standard_normal((n, model.num_constraints))
    window = [
        rng.standard_normal((n, model.obs_dim)).astype(np.float32),
        rng.uniform(-1, 1, (n, model.action_dim)).astype(np.float32),
        constraints,
        constraints + 0.01 * rng.standard_normal(constraints.shape),
    ]
    callback.set_state({"window": window, "history": [], "since_refit": 0, "triggered": False, "trigger": None, "model": None})


def _logged_seconds(env_id: str) -> str:
    """:return: the mean logged refit time of the committed ``layer_last`` runs, or "–" """
    seconds = [
        refit["safety/refit_seconds"]
        for path in sorted((RESULTS / env_id).glob("sac_layer_last/seed_*/result.json"))
        for refit in json.loads(path.read_text()).get("refits", [])
        if "safety/refit_seconds" in refit
    ]
    return f"{statistics.mean(seconds):.2f} ({len(seconds)})" if seconds else "–"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=3, help="refits timed per robot (default: 3)")
    parser.add_argument("--robots", nargs="+", default=list(ROBOTS), choices=ROBOTS, help="robots (default: all six)")
    args = parser.parse_args()
    th.set_num_threads(1)
    th.set_flush_denormal(True)
    print(f"torch {th.__version__}, 1 thread; a refit's defaults: 10 epochs, a window of 50 000 transitions")
    header = f"{'robot':>12} | {'inputs':>6} | {'window MB':>9} | {'refit peak MB':>13} | {'refit s':>7}"
    print(f"{header} | runs' logged s (refits)")
    for robot in args.robots:
        env_id = f"SB3Safe{robot}Velocity-v0"
        callback = _callback(env_id)
        tracemalloc.start()
        _fill(callback)
        window = tracemalloc.get_traced_memory()[0]
        tracemalloc.reset_peak()
        callback.refit()  # traced for its memory, not timed: tracing slows every allocation
        peak = tracemalloc.get_traced_memory()[1] - window
        tracemalloc.stop()
        seconds = []
        for _ in range(args.repeats):
            start = time.perf_counter()
            callback.refit()
            seconds.append(time.perf_counter() - start)
        print(
            f"{robot:>12} | {callback.models[0].obs_dim:>6} | {window / 2**20:>9.0f} | {peak / 2**20:>13.0f} | "
            f"{statistics.median(seconds):>7.2f} | {_logged_seconds(env_id)}"
        )


if __name__ == "__main__":
    main()
