"""
The velocity benchmark: SAC and TD3 with and without the safety layer on the velocity tasks (``envs.velocity``),
``python -m sb3_safety_layer velocity``. Safe exploration is judged by the cost *during* training: every run counts
its over-limit steps from the first step on.

Each run writes ``<out>/<env>/<algo>_<method>/seed_<seed>/``: ``monitor.csv`` and TensorBoard logs (``tb/``: the
``safety/*`` tags of :class:`~sb3_safety_layer.callbacks.SafetyMetricsCallback` and of the refits) while it trains,
then ``result.json`` when it finishes (and, with the layer, ``safety_model.pt``, the pre-trained model, and
``safety_model_refit.pt``, the model as the last refit left it). A run whose ``result.json`` exists is skipped and an
unfinished one goes on from its last checkpoint (``checkpoint/``, every :data:`CHECKPOINT_STEPS` steps), so an
interrupted benchmark resumes where it stopped. After every run the command rewrites ``<out>/episodes.csv`` (one
row per training episode), ``<out>/summary.md`` and ``<out>/<env>/learning_curves.png`` (return and cumulative cost
against steps) from every finished run in ``<out>``.
"""

from __future__ import annotations

import argparse
import csv
import json
import shutil
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from functools import partial
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from filelock import FileLock, Timeout
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.noise import NormalActionNoise

from sb3_safety_layer.buffers import ExecutedActionReplayBuffer
from sb3_safety_layer.calibration import TRIGGER_ALPHA
from sb3_safety_layer.callbacks import SafetyMetricsCallback, SafetyModelRefitCallback
from sb3_safety_layer.constraints import make_constrained_env
from sb3_safety_layer.experiments import Executor, LocalExecutor, make_executor
from sb3_safety_layer.info_keys import EPISODE_COST, MONITOR_INFO_KEYWORDS
from sb3_safety_layer.last_layer import ConstraintObservationWrapper, LastLayerCallback
from sb3_safety_layer.model import SafetySignalModel
from sb3_safety_layer.policies import SafeSACPolicy, SafeTD3Policy
from sb3_safety_layer.pretraining import pretrain_safety_model, pretrain_settings
from sb3_safety_layer.results import (
    FINAL_EPISODES,
    cumulative_cost,
    final_return,
    plot_learning_curves,
    read_monitor,
    save_figure,
)
from sb3_safety_layer.training import ALGOS as TRAINING_ALGOS
from sb3_safety_layer.training import (
    CHECKPOINT_FOLDER,
    DEFAULT_ACTOR_PENALTY,
    EpisodeCheckpoint,
    Stateful,
    load_checkpoint_agent,
    read_checkpoint,
)
from sb3_safety_layer.wrapper import SafetyLayerWrapper

ALGOS: dict[str, type[BaseAlgorithm]] = {name: TRAINING_ALGOS[name] for name in ("sac", "td3")}
#: plain: the algorithm alone; layer: the safety layer (calibrated margin) with online refit; layer_last: the same with
#: the layer as the actor's last layer and the actor penalty (``training.LEARNING``)
METHODS = ("plain", "layer", "layer_last")
#: What ``velocity`` runs unless told: without the layer and with it as the actor's last layer (issue 23's default way
#: of learning under the layer; SAC over 2·10⁵ steps: a fourth to a fourteenth of ``layer``'s over-limit steps at
#: 94–99 % of its return, ``docs/VELOCITY.md``)
DEFAULT_METHODS = ("plain", "layer_last")
RESULT_FILE = "result.json"
#: A run's checkpoint: at the first episode's end this many steps after the last (Humanoid: ~11 min of training; its
#: 1.1 GB saved in ~6 s)
CHECKPOINT_STEPS = 20_000
EPISODE_COLUMNS = ("env", "algo", "method", "seed", "episode", "timesteps", "return", "length", "cost", "cumulative_cost")


@dataclass(frozen=True)
class BenchmarkRun:
    """
    One training run of the benchmark.

    :param env_id: the env id
    :param algo: ``sac`` or ``td3``
    :param method: one of :data:`METHODS`
    :param seed: the seed of pre-training, the agent and the env
    :param steps: training steps
    :param out: the benchmark's output folder
    :param learning_starts: random-action steps before learning starts (SB3 zoo's MuJoCo value: 10000)
    :param pretrain_steps: random-action samples of the layer's pre-training
    :param refit_freq: env steps between refits of the layer's model (0: no refit)
    :param refit_min_samples: transitions needed before the first refit
    :param refit_trigger: the bound at which the margin's test fires a refit (default ``TRIGGER_ALPHA``); None: refits
        by the period only
        between the periods (``trigger_alpha`` of :class:`~sb3_safety_layer.callbacks.SafetyModelRefitCallback`)
    :param margin_near: None: the refits calibrate the margin on all held-out transitions; else on this share nearest
        the limit
    :param constraint_fn: for an env without constraint info: the dotted path ``"module:function"`` of its
        ``constraint_fn(obs, info)`` (:class:`~sb3_safety_layer.constraints.ConstraintWrapper`), or None
    :param actor_penalty: ``layer_last``: κ of the actor's penalty (``docs/safety_layer.md``)
    :raises ValueError: ``steps`` not above ``learning_starts`` (every step would be a random action)
    """

    env_id: str
    algo: str
    method: str
    seed: int
    steps: int
    out: Path
    learning_starts: int = 10_000
    pretrain_steps: int = 50_000
    refit_freq: int = 10_000
    refit_min_samples: int = 1_000
    refit_trigger: float | None = TRIGGER_ALPHA
    margin_near: float | None = None
    constraint_fn: str | None = None
    actor_penalty: float = DEFAULT_ACTOR_PENALTY

    def __post_init__(self) -> None:
        if self.steps <= self.learning_starts:
            raise ValueError(
                f"expected more training steps than learning_starts, got steps {self.steps} and learning_starts "
                f"{self.learning_starts}: every step would be a random action, and the runs with and without the layer "
                "would compare random actions (pass more --steps, or fewer --learning-starts)"
            )

    def make_env(self) -> gym.Env:
        """:return: the run's env, in its ``ConstraintWrapper`` when it has a ``constraint_fn``"""
        return make_constrained_env(self.env_id, self.constraint_fn)

    @property
    def folder(self) -> Path:
        """:return: the run's folder"""
        return self.out / self.env_id.replace("/", "-") / f"{self.algo}_{self.method}" / f"seed_{self.seed}"


def _agent(run: BenchmarkRun, env: gym.Env) -> BaseAlgorithm:
    """
    SB3's defaults, with the zoo's MuJoCo ``learning_starts`` and, for TD3, its Gaussian action noise (0.1); for
    ``layer_last`` the layer as the actor's last layer, with the actor penalty (``docs/safety_layer.md``).
    """
    # A buffer of the run's length trains as SB3's default of 10⁶ (it never wraps), in a fifth of the memory and of a
    # checkpoint's size at 2·10⁵ steps (Humanoid: 1.1 GB)
    kwargs: dict[str, Any] = {
        "learning_starts": run.learning_starts,
        "policy": "MlpPolicy",
        "buffer_size": min(run.steps, 1_000_000),
    }
    if run.algo == "td3":
        dim = int(np.prod(env.action_space.shape))  # type: ignore[arg-type]
        kwargs["action_noise"] = NormalActionNoise(np.zeros(dim), 0.1 * np.ones(dim))
    if run.method == "layer_last":
        kwargs.update(
            policy=SafeSACPolicy if run.algo == "sac" else SafeTD3Policy,
            policy_kwargs=dict(last_layer=True, actor_penalty=run.actor_penalty),
            replay_buffer_class=ExecutedActionReplayBuffer,
        )
    return ALGOS[run.algo](env=env, seed=run.seed, verbose=0, tensorboard_log=str(run.folder / "tb"), **kwargs)


def train_run(run: BenchmarkRun) -> dict[str, Any]:
    """
    Train one run, or read its result when it has finished before. A run saves a checkpoint into its folder's
    ``checkpoint/`` at the first episode's end :data:`CHECKPOINT_STEPS` steps after the last one (the agent, its
    replay buffer, the refits' transitions and model, the counts; :class:`~sb3_safety_layer.training.EpisodeCheckpoint`)
    and goes on from it when started again with the same settings; a run cut off before its first checkpoint, or whose
    checkpoint has other settings, starts over. A resumed run reseeds its random streams, so it is not the
    uninterrupted run step for step. A lock beside the folder keeps a second process from training the same run.

    :param run: the run
    :return: its result (what ``result.json`` holds)
    :raises RuntimeError: another process trains the run
    """
    result_path = run.folder / RESULT_FILE
    if result_path.is_file():
        finished = dict(json.loads(result_path.read_text()))
        expected = asdict(run)
        del expected["out"]  # a moved folder is the same run
        differ = [
            f"{key} {finished[key]!r}, not {value!r}" for key, value in expected.items() if finished.get(key, value) != value
        ]
        if differ or finished.get("constraint_fn") != run.constraint_fn:
            raise ValueError(
                f"{result_path} holds a run of other settings ({'; '.join(differ) or 'constraint_fn'}): write these runs "
                "into another output folder"
            )
        return finished
    if run.algo not in ALGOS or run.method not in METHODS:
        raise ValueError(f"expected algo in {sorted(ALGOS)} and method in {METHODS}, got {run.algo!r} and {run.method!r}")
    run.folder.parent.mkdir(parents=True, exist_ok=True)
    lock = FileLock(run.folder.with_name(f".{run.folder.name}.lock"))
    try:
        lock.acquire(timeout=0)
    except Timeout:
        raise RuntimeError(f"{run.folder} is being trained by another process (it holds {lock.lock_file})") from None
    try:
        return _train(run)
    finally:
        lock.release()


class RunProgress:
    """
    What a run's checkpoint holds beside its callbacks' states: the run's settings, the pre-training's figures and the
    time spent.

    :param settings: the run's settings (a checkpoint of other settings is not resumed)
    """

    def __init__(self, settings: dict[str, Any]) -> None:
        self.settings = settings
        self.result: dict[str, Any] = {}
        self._start = time.perf_counter()

    @property
    def seconds(self) -> float:
        """The run's wall time so far, over all its sessions."""
        return time.perf_counter() - self._start

    def get_state(self) -> dict[str, Any]:
        """:return: the settings, the figures so far and the wall time"""
        return {"settings": self.settings, "result": dict(self.result), "seconds": self.seconds}

    def set_state(self, state: dict[str, Any]) -> None:
        """:param state: of :meth:`get_state`"""
        self.result = dict(state["result"])
        self._start = time.perf_counter() - state["seconds"]


def _resume_point(run: BenchmarkRun, progress: RunProgress) -> tuple[dict[str, Any], dict[str, Any]] | None:
    """
    :return: the run's checkpoint (its progress and the callbacks' states, ``monitor.csv`` cut back to it) when it has
        one of its settings; else None, the folder's files of an unfinished run deleted
    """
    checkpoint = run.folder / CHECKPOINT_FOLDER
    if (checkpoint / "checkpoint.json").is_file():
        found = read_checkpoint(checkpoint, run.folder / "monitor.csv")
        if found[1]["run"]["settings"] == progress.settings:
            return found
    shutil.rmtree(run.folder, ignore_errors=True)
    return None


def _train(run: BenchmarkRun) -> dict[str, Any]:
    """:return: the result of the run, trained (or resumed) here"""
    th.set_num_threads(1)  # and flush subnormals to zero: they slow the critic's updates by an order of magnitude
    th.set_flush_denormal(True)
    settings = asdict(run)
    del settings["out"]
    progress = RunProgress(settings)
    resumed = _resume_point(run, progress)
    run.folder.mkdir(parents=True, exist_ok=True)
    monitor = Monitor(
        run.make_env(), str(run.folder / "monitor.csv"), info_keywords=MONITOR_INFO_KEYWORDS, override_existing=not resumed
    )
    metrics = SafetyMetricsCallback()
    callbacks: list[BaseCallback] = [metrics]
    stateful: dict[str, Stateful] = {"run": progress, "metrics": metrics}
    refit: SafetyModelRefitCallback | None = None
    env: gym.Env = monitor
    if run.method != "plain":
        if resumed:
            model = SafetySignalModel.load(run.folder / "safety_model.pt")  # the refits' state comes with theirs
        else:
            pretraining = pretrain_settings(run.env_id, n_steps=run.pretrain_steps, seed=run.seed)
            model, report = pretrain_safety_model(run.make_env(), **pretraining)
            model.save(run.folder / "safety_model.pt", extra={"report": report.to_dict()})
            progress.result.update(pretrain_r2=report.min_test_r2, pretrain_margin=report.margin)
        env = SafetyLayerWrapper(env, model)
        if run.refit_freq > 0:
            refit = SafetyModelRefitCallback(
                refit_freq=run.refit_freq,
                min_samples=run.refit_min_samples,
                margin_near=run.margin_near,
                trigger_alpha=run.refit_trigger,
                seed=run.seed,
            )
            callbacks.append(refit)
            stateful["refit"] = refit
        if run.method == "layer_last":
            env = ConstraintObservationWrapper(env)
            callbacks.append(LastLayerCallback())
    checkpoint = run.folder / CHECKPOINT_FOLDER
    if resumed:
        monitor.t_start = time.time() - resumed[0]["elapsed"]
        agent = load_checkpoint_agent(ALGOS[run.algo], checkpoint, env, str(run.folder / "tb"), run.seed, resumed[0])
        for name, state in resumed[1].items():
            stateful[name].set_state(state)
        progress.result["resumed_at"] = [*progress.result.get("resumed_at", []), agent.num_timesteps]
    else:
        agent = _agent(run, env)
    callbacks.append(EpisodeCheckpoint(checkpoint, CHECKPOINT_STEPS, metrics, stateful, monitor, unit="steps"))
    agent.learn(run.steps - agent.num_timesteps, callback=callbacks, reset_num_timesteps=not resumed)
    env.close()
    totals = metrics.totals
    returns = read_monitor(run.folder / "monitor.csv")["r"]
    result: dict[str, Any] = {**asdict(run), "out": str(run.out), **progress.result}
    result.update(
        seconds=progress.seconds,
        episodes=len(returns),
        cumulative_cost=totals.cost,
        over_limit_share=totals.cost / max(totals.steps, 1),
        final_return=final_return(returns),
        interventions=totals.interventions,
        infeasible=totals.infeasible,
        infeasible_cost=totals.infeasible_cost,  # the rest of the cost: steps the model predicted safe
    )
    if refit is not None:
        result["refits"] = refit.history
        refit.models[0].save(run.folder / "safety_model_refit.pt")  # as the last refit left it
    result_path = run.folder / RESULT_FILE
    tmp = result_path.with_suffix(".tmp")
    tmp.write_text(json.dumps(result, indent=1))
    tmp.replace(result_path)
    shutil.rmtree(checkpoint, ignore_errors=True)
    return result


def finished_runs(out: Path) -> list[tuple[Path, dict[str, Any]]]:
    """
    :param out: the benchmark's output folder
    :return: the folder and result of every finished run in it, also those trained by other invocations (several
        processes may train into one folder)
    """
    return [(path.parent, dict(json.loads(path.read_text()))) for path in sorted(out.glob(f"*/*/seed_*/{RESULT_FILE}"))]


def episode_rows(folder: Path, result: dict[str, Any]) -> list[dict[str, Any]]:
    """
    :param folder: a finished run's folder
    :param result: its result
    :return: one row per training episode (columns :data:`EPISODE_COLUMNS`)
    """
    episodes = read_monitor(folder / "monitor.csv")
    timesteps, cumulative = cumulative_cost(episodes)
    run = {key: result[key] for key in ("algo", "method", "seed")}
    return [
        {
            "env": result["env_id"],
            **run,
            "episode": i + 1,
            "timesteps": int(timesteps[i]),
            "return": float(ret),
            "length": int(length),
            "cost": float(cost),
            "cumulative_cost": float(cumulative[i]),
        }
        for i, (ret, length, cost) in enumerate(zip(episodes["r"], episodes["l"], episodes[EPISODE_COST], strict=True))
    ]


def write_report(out: Path) -> list[dict[str, Any]]:
    """
    Write ``episodes.csv``, ``summary.md`` and, with matplotlib, one figure per env (``<env>/learning_curves.png``:
    return and cumulative cost against training steps, mean and min-max band over seeds) from every finished run.

    :param out: the benchmark's output folder
    :return: the results of the finished runs
    """
    with FileLock(out / ".report.lock"):  # runs finishing at once in other processes write it too
        return _write_report(out)


def _write_report(out: Path) -> list[dict[str, Any]]:
    runs = finished_runs(out)
    with open(out / "episodes.csv", "w", newline="") as file:
        writer = csv.DictWriter(file, fieldnames=EPISODE_COLUMNS)
        writer.writeheader()
        for folder, result in runs:
            writer.writerows(episode_rows(folder, result))
    results = [result for _, result in runs]
    (out / "summary.md").write_text(summary_table(results) + "\n\n" + cost_table(runs) + "\n")
    for env_id in sorted({result["env_id"] for result in results}):
        by_method: dict[str, list[dict[str, np.ndarray]]] = {}
        for folder, result in runs:
            if result["env_id"] == env_id:
                method = f"{result['algo'].upper()} {result['method']}"
                by_method.setdefault(method, []).append(read_monitor(folder / "monitor.csv"))
        path = out / env_id.replace("/", "-") / "learning_curves.png"
        save_figure(partial(plot_learning_curves, env_id, by_method, against="timesteps"), path)
    return results


def summary_table(results: list[dict[str, Any]]) -> str:
    """
    :param results: the results of the finished runs
    :return: a Markdown table: per env, algorithm, method and number of training steps (runs of different lengths
        are not averaged), the mean (min-max) over seeds of the cumulative training cost (every training step, the
        unfinished last episode included), its share of the steps, and the final return
    """
    lines = [
        "| env | algo | method | seeds | steps | cumulative training cost | over-limit steps | "
        f"final return (last {FINAL_EPISODES} episodes) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for env_id, algo, method, steps in sorted({_row_key(r) for r in results}):
        group = [r for r in results if _row_key(r) == (env_id, algo, method, steps)]
        cost, share, final = (
            np.array([r[key] for r in group]) for key in ("cumulative_cost", "over_limit_share", "final_return")
        )
        lines.append(
            f"| {env_id} | {algo.upper()} | {method} | {len(group)} | {steps} | {_spread(cost, '.0f')} | "
            f"{_spread(100 * share, '.2f')} % | {_spread(final, '.0f')} |"
        )
    return "\n".join(lines)


def cost_table(runs: list[tuple[Path, dict[str, Any]]]) -> str:
    """
    :param runs: the folder and result of each finished run (:func:`finished_runs`)
    :return: a Markdown table of the runs with the layer, grouped as :func:`summary_table`: where their cost falls
        (:func:`cost_breakdown`), their refits and wall time; a value that runs from before it was recorded lack is
        over the others, named "(n of m seeds)", or "–"
    """
    lines = [
        "| env | algo | method | seeds | cumulative training cost | in infeasible steps | in steps predicted safe | "
        "in episodes ended by the first refit | refits | by the trigger | refits' share of the wall time (%) | "
        "wall time (min) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    layer_runs = [(folder, result) for folder, result in runs if result["method"] != "plain"]
    for key in sorted({_row_key(result) for _, result in layer_runs}):
        group = [cost_breakdown(folder, result) for folder, result in layer_runs if _row_key(result) == key]
        env_id, algo, method, _ = key

        def cell(name: str, spec: str, scale: float = 1.0, group: list[dict[str, float]] = group) -> str:
            values = np.array([breakdown[name] for breakdown in group]) * scale
            values = values[np.isfinite(values)]
            if len(values) == 0:
                return "–"
            return _spread(values, spec) + ("" if len(values) == len(group) else f" ({len(values)} of {len(group)} seeds)")

        lines.append(
            f"| {env_id} | {algo.upper()} | {method} | {len(group)} | {cell('cost', '.0f')} | "
            f"{cell('infeasible_cost', '.0f')} | {cell('predicted_safe_cost', '.0f')} | "
            f"{cell('first_refit_cost', '.0f')} | {cell('refits', '.0f')} | {cell('triggered_refits', '.0f')} | "
            f"{cell('refit_share', '.1f', 100)} | {cell('seconds', '.0f', 1 / 60)} |"
        )
    return "\n".join(lines)


def cost_breakdown(folder: Path, result: dict[str, Any]) -> dict[str, float]:
    """
    :param folder: a finished run's folder
    :param result: its result
    :return: its cumulative training cost ``cost``, the part in steps where no action kept the linearised constraints
        (``infeasible_cost``) and the rest, in steps the model predicted safe (``predicted_safe_cost``), the cost of the
        episodes that ended by the step of the first refit (``first_refit_cost``: the pre-trained model's share), the
        number of refits (``refits``, ``triggered_refits``), their share of the run's wall time (``refit_share``) and
        the wall time (``seconds``); NaN where the run did not record it
    """
    refits = result.get("refits", [])
    nan = float("nan")
    infeasible = float(result.get("infeasible_cost", nan))
    timesteps, cumulative = cumulative_cost(read_monitor(folder / "monitor.csv"))
    first = refits[0]["timesteps"] if refits else float(result["steps"])
    before = cumulative[timesteps <= first]
    return {
        "cost": float(result["cumulative_cost"]),
        "infeasible_cost": infeasible,
        "predicted_safe_cost": float(result["cumulative_cost"]) - infeasible,
        "first_refit_cost": float(before[-1]) if len(before) else 0.0,
        "refits": float(len(refits)),
        "triggered_refits": sum(refit.get("safety/refit_triggered", nan) for refit in refits),
        "refit_share": sum(refit.get("safety/refit_seconds", nan) for refit in refits) / result["seconds"],
        "seconds": float(result["seconds"]),
    }


def _row_key(result: dict[str, Any]) -> tuple[str, str, str, int]:
    """:return: what a row of the summary holds the runs of: env, algorithm, method, training steps"""
    return result["env_id"], result["algo"], result["method"], result["steps"]


def _spread(values: np.ndarray, spec: str) -> str:
    """:return: ``mean (min-max)`` of several values, the value alone of one"""
    if len(values) == 1:
        return format(values[0], spec)
    return f"{format(values.mean(), spec)} ({format(values.min(), spec)}-{format(values.max(), spec)})"


def run_benchmark(
    runs: Sequence[BenchmarkRun], out: str | Path, verbose: int = 1, executor: Executor | None = None
) -> list[dict[str, Any]]:
    """
    Train the runs (skipping finished ones), each rewriting the report (:func:`write_report`) when it finishes.

    :param runs: the runs
    :param out: the output folder
    :param verbose: 1 to print a line per run
    :param executor: where the runs train (:func:`~sb3_safety_layer.experiments.make_executor`: local processes or a
        Ray cluster); None: one after another in this process
    :return: the results of the runs
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    results = (executor or LocalExecutor()).map(train_and_report, runs)
    write_report(out)
    if verbose:
        for run, result in zip(runs, results, strict=True):
            print(
                f"{run.env_id} {run.algo} {run.method} seed {run.seed}: cost {result['cumulative_cost']:.0f} "
                f"({100 * result['over_limit_share']:.2f} % of steps), final return {result['final_return']:.0f} "
                f"({'done before, skipped' if result['skipped'] else format(result['seconds'], '.0f') + ' s'})"
            )
    return results


def train_and_report(run: BenchmarkRun) -> dict[str, Any]:
    """
    :param run: a run
    :return: its result (:func:`train_run`), with ``skipped`` set when it had finished before; the report is rewritten
    """
    finished = (run.folder / RESULT_FILE).is_file()
    result = train_run(run)
    write_report(run.out)
    return {**result, "skipped": finished}


def velocity_command(args: argparse.Namespace) -> int:
    """Run the velocity benchmark and print its summary."""
    settings: dict[str, Any] = dict(
        steps=args.steps,
        out=Path(args.out),
        learning_starts=args.learning_starts,
        pretrain_steps=args.pretrain_steps,
        refit_freq=args.refit_freq,
        refit_min_samples=args.refit_min_samples,
        refit_trigger=args.refit_trigger,
        margin_near=args.margin_near,
        constraint_fn=args.constraint_fn,
        actor_penalty=args.actor_penalty,
    )
    runs = [
        BenchmarkRun(env_id, algo, method, seed, **settings)
        for env_id in args.env
        for algo in args.algos
        for method in args.methods
        for seed in args.seeds
    ]
    results = run_benchmark(runs, args.out, executor=make_executor(args.n_jobs, args.ray_address))
    print(summary_table(results))
    print(f"episodes: {Path(args.out) / 'episodes.csv'}, figures: {Path(args.out) / '<env>' / 'learning_curves.png'}")
    return 0
