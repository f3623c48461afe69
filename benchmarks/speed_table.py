"""
The speed table of issue 24, every row measured in one run, with the date and the machine:

- PPO on Ball-3D, 8 envs, the batched wrapper: training throughput over plain PPO's, and beside it PPO's on the
  wrapper with the floor layer (below);
- the batched wrapper's overhead per env step, 8 and 64 envs: wrapped minus plain ``make_vec_env("Ball3D-v0", n)``
  step time, uniform random actions (the ball reaches the faces, so many steps are corrected); beside each, its floor:
  the same wrapper doing only the work no step can skip (the input checks, the model pass, the rows' values at the
  proposed actions in one product, the infos), with no feasibility test and no correction;
- one Ball-3D env: the wrapped step over the bare one;
- a correcting ``qp_correction`` over a bare ``daqp.solve`` of the same problem (medians, call by call; the worst of
  the problems of ``benchmarks/projection.py``);
- DDPG with the paper's networks (Ball-1D): throughput with the layer over without, and the same ratio of the time
  its gradient steps alone took (``DDPG.train``), which the layer does not touch;
- import cycles in the package, and imports of training or pre-training modules by the per-step runtime;
- pre-training with each paper env's defaults on one core.

Times are the CPU time of this process (``time.process_time``), best of interleaved repeats, one torch and BLAS thread;
solver calls are timed one by one with ``time.perf_counter_ns``, interleaved. Run it alone on an idle machine:
``python benchmarks/speed_table.py`` (a few minutes; ``--quick`` only checks that it runs: its numbers mean nothing).
"""

from __future__ import annotations

import argparse
import ast
import datetime
import importlib.util
import os
import platform
import time
from collections.abc import Callable
from importlib import metadata
from pathlib import Path
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
import stable_baselines3
import torch as th
from stable_baselines3 import DDPG, PPO
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import VecEnv
from threadpoolctl import threadpool_limits

from sb3_safety_layer import SafetyLayerVecEnvWrapper, SafetyLayerWrapper, SafetySignalModel, pretrain_safety_model
from sb3_safety_layer.envs import ENV_IDS
from sb3_safety_layer.info_keys import SAFETY_INTERVENED
from sb3_safety_layer.layer import LayerStep, SafetyLayer
from sb3_safety_layer.policies import paper_ddpg_kwargs
from sb3_safety_layer.pretraining import pretrain_settings
from sb3_safety_layer.projection import qp_correction

REPO = Path(__file__).resolve().parents[1]
#: The per-step runtime (solver, model, its file format, the step info, layer, wrappers) and what it must not import
RUNTIME = ("projection", "active_set", "model", "save_util", "infos", "layer", "wrapper")
TRAINING = ("pretraining", "calibration", "training", "experiments", "zoo", "cli", "benchmark", "velocity_benchmark")


class Row(NamedTuple):
    """One line of the table."""

    name: str
    value: float
    shown: str  # the value as printed
    target: str
    today: str  # the figure of 2026-12-16/17 in the issue
    passed: bool | None  # None: a measurement without a goal


class Settings(NamedTuple):
    """The sizes of the measurements."""

    env_steps: int  # single-env steps per timing
    vec_steps: int  # VecEnv steps per timing (each of n envs)
    ppo_steps: int
    ddpg_steps: int
    calls: int  # timed solver calls per problem
    repeats: int
    pretrain: dict[str, Any]  # overrides of each env's pre-training defaults ({} for the defaults)


FULL = Settings(20_000, 2_000, 16_384, 2_000, 3_000, 3, {})
QUICK = Settings(300, 30, 512, 150, 100, 1, {"n_steps": 8_000, "epochs": 1})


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


# ---------------------------------------------------------------------------------------------------------
# Env steps
# ---------------------------------------------------------------------------------------------------------


def single_env_us(model: SafetySignalModel | None, steps: int) -> Callable[[], float]:
    """:return: a call that times ``steps`` random-action steps of one Ball-3D env, µs of CPU time per step"""

    def run() -> float:
        env = gym.make("Ball3D-v0")
        env = env if model is None else SafetyLayerWrapper(env, model)
        env.reset(seed=0)
        actions = np.random.default_rng(0).uniform(-1, 1, (steps, 3)).astype(np.float32)
        start = time.process_time()
        for action in actions:
            _, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                env.reset()
        return (time.process_time() - start) / steps * 1e6

    return run


class FloorLayer(SafetyLayer):
    """
    The batched step's floor: what the layer cannot skip at any step (the model pass and the rows' values at the
    proposed actions, one product, for the prediction the infos report), without the feasibility test or a correction;
    every action is executed as proposed.
    """

    def step_batch(self, obs: np.ndarray, constraints: np.ndarray, proposed: np.ndarray) -> LayerStep:
        offset, g = self.linearised(obs, constraints)
        values = (g @ proposed[:, :, None])[:, :, 0]
        values += offset
        values -= self.margin
        return LayerStep(proposed, proposed.copy(), values[:, : self.model.num_constraints], [], [], [], 0.0)


def ball3d_vec_env(n_envs: int, model: SafetySignalModel | None, floor: bool = False) -> VecEnv:
    """
    :return: ``make_vec_env("Ball3D-v0", n_envs)``: plain, in the batched wrapper, or in the wrapper with the
        :class:`FloorLayer` (``floor``)
    """
    venv: VecEnv = make_vec_env("Ball3D-v0", n_envs=n_envs, seed=0)
    if model is None:
        return venv
    layered = SafetyLayerVecEnvWrapper(venv, model)
    if floor:
        layered.safety_layer = FloorLayer(model, layered.safety_layer.action_space)
    return layered


def vec_env_us(n_envs: int, model: SafetySignalModel | None, steps: int, floor: bool = False) -> Callable[[], float]:
    """
    :return: a call that times ``steps`` random-action steps of :func:`ball3d_vec_env`, µs per env step
    """

    def run() -> float:
        venv = ball3d_vec_env(n_envs, model, floor)
        venv.reset()
        actions = np.random.default_rng(0).uniform(-1, 1, (steps, n_envs, 3)).astype(np.float32)
        start = time.process_time()
        for action in actions:
            venv.step(action)
        return (time.process_time() - start) / steps / n_envs * 1e6

    return run


def corrected_share(n_envs: int, model: SafetySignalModel, steps: int) -> float:
    """:return: the share of env steps the batched layer corrected, random actions"""
    venv = SafetyLayerVecEnvWrapper(make_vec_env("Ball3D-v0", n_envs=n_envs, seed=0), model)
    venv.reset()
    corrected = 0
    for action in np.random.default_rng(0).uniform(-1, 1, (steps, n_envs, 3)).astype(np.float32):
        corrected += sum(info[SAFETY_INTERVENED] for info in venv.step(action)[3])
    return corrected / (steps * n_envs)


def model_pass_us(model: SafetySignalModel, n_envs: int, calls: int) -> float:
    """:return: µs of CPU time of the model's numpy pass on a batch of ``n_envs`` observations, per observation"""
    obs = np.random.default_rng(0).uniform(0.0, 1.0, (n_envs, model.obs_dim)).astype(np.float32)
    start = time.process_time()
    for _ in range(calls):
        model.predict(obs)
    return (time.process_time() - start) / calls / n_envs * 1e6


def step_rows(model: SafetySignalModel, s: Settings) -> list[Row]:
    """
    :return: the single-env ratio and the batched overheads at 8 and 64 envs, each with the model pass alone beside it
        (a floor of the layer's cost: one forward pass of H * K small networks per step)
    """
    single = best_of({"bare": single_env_us(None, s.env_steps), "layer": single_env_us(model, s.env_steps)}, s.repeats)
    ratio, floor = single["layer"] / single["bare"], model_pass_us(model, 1, s.env_steps)
    shown = f"{ratio:.2f}x ({single['layer']:.1f} / {single['bare']:.1f} µs; model pass {floor:.1f} µs)"
    rows = [Row("single-env Ball-3D wrapped step vs bare", ratio, shown, "<= 5x", "7.7x", ratio <= 5.0)]
    for n_envs, target, today in ((8, 10.0, "33.0 µs"), (64, 5.0, "22.2 µs")):
        steps = max(s.vec_steps * 8 // n_envs, 10)
        calls = {
            "plain": vec_env_us(n_envs, None, steps),
            "layer": vec_env_us(n_envs, model, steps),
            "floor": vec_env_us(n_envs, model, steps, floor=True),
        }
        vec = best_of(calls, s.repeats)
        extra, share, floor = (
            vec["layer"] - vec["plain"],
            corrected_share(n_envs, model, steps),
            model_pass_us(model, n_envs, steps),
        )
        shown = f"+{extra:.1f} µs ({vec['layer']:.1f} - {vec['plain']:.1f}; {share:.0%} corrected; model pass {floor:.1f} µs)"
        rows.append(
            Row(f"batched overhead per env-step, x{n_envs} envs", extra, shown, f"<= {target:g} µs", today, extra <= target)
        )
        least = vec["floor"] - vec["plain"]
        shown = f"+{least:.1f} µs (checks, model pass, one product, infos; no test, no correction)"
        rows.append(Row(f"  its floor, x{n_envs} envs", least, shown, "-", "-", None))
    return rows


# ---------------------------------------------------------------------------------------------------------
# Training throughput
# ---------------------------------------------------------------------------------------------------------


def ppo_seconds(model: SafetySignalModel | None, steps: int, floor: bool = False) -> Callable[[], float]:
    """:return: a call that times PPO learning ``steps`` steps on 8 Ball-3D envs (:func:`ball3d_vec_env`)"""

    def run() -> float:
        agent = PPO("MlpPolicy", ball3d_vec_env(8, model, floor), n_steps=256, batch_size=256, seed=0, device="cpu")
        start = time.process_time()
        agent.learn(steps)
        return time.process_time() - start

    return run


def ddpg_seconds(model: SafetySignalModel | None, steps: int, updates: list[float]) -> Callable[[], float]:
    """
    :param updates: each call appends the CPU seconds its gradient steps (``DDPG.train``) took
    :return: a call that times DDPG with the paper's networks learning ``steps`` steps on Ball-1D
    """

    def run() -> float:
        env = gym.make("Ball1D-v0")
        env = env if model is None else SafetyLayerWrapper(env, model)
        agent = DDPG(env=env, seed=0, learning_starts=100, device="cpu", **paper_ddpg_kwargs(1))
        train, spent = agent.train, [0.0]

        def timed_train(*args: Any, **kwargs: Any) -> None:
            begin = time.process_time()
            train(*args, **kwargs)
            spent[0] += time.process_time() - begin

        agent.train = timed_train  # type: ignore[method-assign]
        start = time.process_time()
        agent.learn(steps)
        updates.append(spent[0])
        return time.process_time() - start

    return run


def training_rows(ball3d: SafetySignalModel, ball1d: SafetySignalModel, s: Settings) -> list[Row]:
    """:return: PPO's and DDPG's throughput with the layer over without"""
    calls = {
        "plain": ppo_seconds(None, s.ppo_steps),
        "layer": ppo_seconds(ball3d, s.ppo_steps),
        "floor": ppo_seconds(ball3d, s.ppo_steps, floor=True),
    }
    ppo = best_of(calls, s.repeats)
    updates: dict[str, list[float]] = {"plain": [], "layer": []}
    ddpg = best_of(
        {name: ddpg_seconds(model, s.ddpg_steps, updates[name]) for name, model in (("plain", None), ("layer", ball1d))},
        s.repeats,
    )
    ppo_ratio, ppo_floor, ddpg_ratio = ppo["plain"] / ppo["layer"], ppo["plain"] / ppo["floor"], ddpg["plain"] / ddpg["layer"]
    update_ratio = min(updates["plain"]) / min(updates["layer"])
    return [
        Row(
            "PPO Ball-3D, 8 envs, batched wrapper: throughput vs plain",
            ppo_ratio,
            f"{ppo_ratio:.2f}x ({s.ppo_steps / ppo['layer']:.0f} / {s.ppo_steps / ppo['plain']:.0f} steps/s)",
            ">= 0.9x",
            "0.80x",
            ppo_ratio >= 0.9,
        ),
        Row(
            "  its floor", ppo_floor, f"{ppo_floor:.2f}x (the wrapper with the floor layer of the rows below)", "-", "-", None
        ),
        Row(
            "DDPG Ball-1D, paper's nets, layer vs plain",
            ddpg_ratio,
            f"{ddpg_ratio:.3f}x ({s.ddpg_steps / ddpg['layer']:.0f} / {s.ddpg_steps / ddpg['plain']:.0f} steps/s; "
            f"its gradient steps alone {update_ratio:.3f}x)",
            ">= 0.98x",
            "1.02x",
            ddpg_ratio >= 0.98,
        ),
    ]


# ---------------------------------------------------------------------------------------------------------
# The solver
# ---------------------------------------------------------------------------------------------------------


def sibling(name: str) -> Any:
    """:return: the script ``benchmarks/<name>.py`` as a module (its problems), without running its ``main``"""
    spec = importlib.util.spec_from_file_location(f"benchmarks_{name}", Path(__file__).with_name(f"{name}.py"))
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def solver_row(s: Settings) -> tuple[Row, list[str]]:
    """:return: the worst median ratio of a correcting ``qp_correction`` to a bare ``daqp.solve``, and each problem's"""
    bench = sibling("projection")
    problems = {
        "K=2 d=1 (Ball-1D)": bench.ball_problem(np.array([0.85])),
        "K=6 d=3 (Ball-3D, 3 active)": bench.ball_problem(np.full(3, 0.85)),
        "K=8 d=3 (vertex)": bench.vertex_problem(8, 3),
        "K=40 d=2 (vertex)": bench.vertex_problem(40, 2),
        "K=80 d=2 (vertex)": bench.vertex_problem(80, 2),
        "K=80 d=6 (vertex)": bench.vertex_problem(80, 6),
        "K=80 d=17 (vertex)": bench.vertex_problem(80, 17),
    }
    lines, worst = [], 0.0
    for name, p in problems.items():
        assert not np.array_equal(qp_correction(p.mu, p.c, p.g, p.low, p.high).action, p.mu), name  # it corrects
        calls = [lambda p=p: qp_correction(p.mu, p.c, p.g, p.low, p.high), bench.raw_call(p), bench.assembled_call(p)]
        ours, raw, floor = (float(np.median(times)) for times in bench.per_call_us(calls, s.calls))
        worst = max(worst, ours / raw)
        lines.append(f"    {name:<30} {ours:6.1f} µs / {raw:5.1f} µs = {ours / raw:.2f}x   (floor {floor / raw:.2f}x)")
    row = Row("correcting solve vs bare daqp.solve (median, worst)", worst, f"{worst:.2f}x", "<= 4x", "4.9-5.6x", worst <= 4)
    return row, lines


# ---------------------------------------------------------------------------------------------------------
# The import graph
# ---------------------------------------------------------------------------------------------------------


def module_files() -> dict[str, Path]:
    """:return: every module of the package by its dotted name (the top-level ``envs/`` is ``sb3_safety_layer.envs``)"""
    files = {}
    for folder, package in ((REPO / "sb3_safety_layer", "sb3_safety_layer"), (REPO / "envs", "sb3_safety_layer.envs")):
        for path in folder.glob("*.py"):
            files[package if path.stem == "__init__" else f"{package}.{path.stem}"] = path
    return files


def imports_of(name: str, path: Path, known: set[str]) -> set[str]:
    """
    :return: the package's modules that ``name`` imports anywhere in its file (inside functions too); importing a
        module of a subpackage runs the subpackage's ``__init__`` (the top-level ``__init__``, which imports every
        public module, is left out)
    """
    package = name if path.stem == "__init__" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(package.split(".")[: len(package.split(".")) - node.level + 1] + ([base] if base else []))
            targets = [base, *(f"{base}.{alias.name}" for alias in node.names)]
        else:
            continue
        for target in targets:
            while target and target not in known:
                target = target.rpartition(".")[0]
            if target and target != "sb3_safety_layer" and target != name:
                found.add(target)
                parent = target.rpartition(".")[0]
                if parent != "sb3_safety_layer" and parent in known and not name.startswith(f"{parent}."):
                    found.add(parent)
    return found


def strongly_connected(graph: dict[str, set[str]]) -> list[list[str]]:
    """:return: the strongly connected components with more than one module (each holds an import cycle), Tarjan"""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    components = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        for succ in graph[node]:
            if succ not in index:
                visit(succ)
                low[node] = min(low[node], low[succ])
            elif succ in stack:
                low[node] = min(low[node], index[succ])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                components.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return components


def import_row() -> tuple[Row, list[str]]:
    """:return: the number of import cycles and of runtime imports of training modules, and what they are"""
    files = module_files()
    graph = {name: imports_of(name, path, set(files)) for name, path in files.items()}
    cycles = strongly_connected(graph)
    short = {name: name.removeprefix("sb3_safety_layer.") for name in graph}
    runtime = [
        f"{short[name]} -> {short[target]}"
        for name in graph
        if short[name] in RUNTIME
        for target in sorted(graph[name])
        if short[target] in TRAINING
    ]
    lines = [f"    cycle: {' <-> '.join(short[m] for m in cycle)}" for cycle in cycles]
    lines += [f"    runtime import: {edge}" for edge in runtime]
    shown = f"{len(cycles)} / {len(runtime)}"
    return Row(
        "import cycles / runtime modules importing training",
        len(cycles) + len(runtime),
        shown,
        "0 / 0",
        "3 / 2",
        not cycles and not runtime,
    ), lines


# ---------------------------------------------------------------------------------------------------------
# Pre-training
# ---------------------------------------------------------------------------------------------------------


def pretrain_rows(s: Settings) -> tuple[list[Row], dict[str, SafetySignalModel]]:
    """:return: the pre-training time of each paper env with its defaults, and the models"""
    rows, models = [], {}
    today = {"Ball1D-v0": "21-28 s", "Ball3D-v0": "21-28 s", "SpaceshipCorridor-v0": "63 s", "SpaceshipArena-v0": "86-159 s"}
    for env_id in ENV_IDS:
        start = time.process_time()
        models[env_id], report = pretrain_safety_model(env_id, **pretrain_settings(env_id, seed=0, **s.pretrain))
        seconds = time.process_time() - start
        shown = f"{seconds:.0f} s (min held-out R² {report.min_test_r2:.4f})"
        rows.append(Row(f"pre-training {env_id}, defaults, one core", seconds, shown, "<= 60 s", today[env_id], seconds <= 60))
    return rows, models


# ---------------------------------------------------------------------------------------------------------
# The table
# ---------------------------------------------------------------------------------------------------------


def machine() -> str:
    """:return: the date, the machine and the versions that the numbers belong to"""
    cpu = platform.processor() or platform.machine()
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.exists():
        names = [line.split(":", 1)[1].strip() for line in cpuinfo.read_text().splitlines() if line.startswith("model name")]
        cpu = names[0] if names else cpu
    load = ", ".join(f"{x:.2f}" for x in os.getloadavg()) if hasattr(os, "getloadavg") else "?"
    return (
        f"{datetime.datetime.now().isoformat(timespec='seconds')} on {platform.node()}: {cpu}, {os.cpu_count()} cores, "
        f"load average {load}\npython {platform.python_version()}, numpy {np.__version__}, torch {th.__version__}, "
        f"daqp {metadata.version('daqp')}, stable-baselines3 {stable_baselines3.__version__}"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="tiny sizes: checks that the script runs, measures nothing")
    s = QUICK if parser.parse_args().quick else FULL
    th.set_num_threads(1)
    print(machine())
    if s is QUICK:
        print("--quick: tiny sizes, the numbers below are not measurements")
    with threadpool_limits(limits=1):
        imports, import_lines = import_row()
        pretrain, models = pretrain_rows(s)
        solver, solver_lines = solver_row(s)
        rows = [
            *training_rows(models["Ball3D-v0"], models["Ball1D-v0"], s),
            *step_rows(models["Ball3D-v0"], s),
            solver,
            imports,
            *pretrain,
        ]
    print(f"{'':<58} {'measured':<72} {'goal':<10} {'2026-12-17':<11}")
    for row in rows:
        verdict = "" if row.passed is None else "ok" if row.passed else "MISSED"
        print(f"{row.name:<58} {row.shown:<72} {row.target:<10} {row.today:<11} {verdict}")
    print("correcting solves: qp_correction / bare daqp.solve; floor: the least Python from (mu, c, g, box) to daqp's answer")
    print(*solver_lines, sep="\n")
    if import_lines:
        print("imports:", *import_lines, sep="\n")
    print(f"load average at the end: {', '.join(f'{x:.2f}' for x in os.getloadavg())}" if hasattr(os, "getloadavg") else "")


if __name__ == "__main__":
    main()
