"""
The paper's comparison (Sec. 6 of Dalal et al. 2018): DDPG alone, with reward shaping, with the safety layer.

A grid of runs (method x seed) goes through an executor: local processes (:class:`LocalExecutor`, the default) or a
Ray cluster (:class:`RayExecutor`); either way each run writes the same files into its own folder. A run trains into
``<folder>.partial`` and renames it to ``<folder>`` when it has finished, so a folder without that suffix is a
finished run: :func:`reproduce` skips those, and a grid that was cut off restarts where it stopped.
"""

from __future__ import annotations

import csv
import json
import shutil
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Any, NamedTuple, Protocol, TypeVar

import gymnasium as gym
import numpy as np

from sb3_safety_layer.callbacks import EVALUATION_COLUMNS, PAPER_GAMMA
from sb3_safety_layer.info_keys import EPISODE_VIOLATIONS
from sb3_safety_layer.model import SafetySignalModel
from sb3_safety_layer.policies import PAPER_OU_DT
from sb3_safety_layer.pretraining import pretrain_safety_model, pretrain_settings
from sb3_safety_layer.results import (
    EVALUATION_FILE,
    FINAL_EPISODES,
    PAPER_PLATEAU,
    PARTIAL_SUFFIX,
    cumulative_violations,
    final_return,
    plot_learning_curves,
    read_evaluation,
    read_monitor,
    save_figure,
    violating_episodes,
)
from sb3_safety_layer.training import CHECKPOINT_FOLDER, DEFAULT_ACTOR_PENALTY, train_agent


class Method(NamedTuple):
    """What a method of the comparison adds to the agent."""

    mode: str | None  # the safety layer's mode, or None for no layer
    shaping: bool = False  # the reward-shaping baseline
    learning: str = "proposed"  # how the agent learns under the layer (training.LEARNING)
    actor_penalty: float = 0.0  # κ of the actor's penalty on proposals beyond the linearised constraints
    actor_penalty_scale: str | None = None  # how κ is scaled (last_layer.PENALTY_SCALES); None: the policy's default
    critic_kwargs: dict[str, Any] | None = None  # changes to the paper's critic (training.CRITIC_OPTIONS), None: none
    actor_penalty_margin: float = 0.0  # ε: the actor's penalty starts this far inside each linearised row
    correction_penalty: float = 0.0  # the weight of CorrectionPenaltyWrapper, 0 for none


#: The critic the last layer's methods ran with before ``training.DEFAULT_N_STEPS`` and ``DEFAULT_FINAL_LAYER_INIT``:
#: the paper's one-step target, torch's initialisation of the last layers (their committed runs keep their meaning)
FIRST_CRITIC = {"n_steps": 1, "final_layer_init": None}


def _last_layer(**critic_kwargs: Any) -> Method:
    """
    :return: the layer as the actor's last layer with the default penalty, and these changes to :data:`FIRST_CRITIC`
    """
    return Method(
        "qp",
        learning="last_layer",
        actor_penalty=DEFAULT_ACTOR_PENALTY,
        actor_penalty_scale="constant",
        critic_kwargs=FIRST_CRITIC | critic_kwargs,
    )


#: method name -> what it adds
METHODS: dict[str, Method] = {
    "ddpg": Method(None),
    "shaping": Method(None, shaping=True),
    "safety_layer": Method("qp"),
    "safety_layer_dalal": Method("dalal"),
    "safety_layer_executed": Method("qp", learning="executed"),
    "safety_layer_last": Method("qp", learning="last_layer", critic_kwargs=FIRST_CRITIC),
    "safety_layer_last_penalty": Method(
        "qp", learning="last_layer", actor_penalty=1.0, actor_penalty_scale="constant", critic_kwargs=FIRST_CRITIC
    ),
    "safety_layer_last_penalty10": _last_layer(),
    "safety_layer_last_scaled": Method(
        "qp",
        learning="last_layer",
        actor_penalty=DEFAULT_ACTOR_PENALTY,
        actor_penalty_scale="critic",
        critic_kwargs=FIRST_CRITIC,
    ),
    # the screens of the critic (docs/RESULTS.md, "Every weaker critic learns Ball-3D")
    "safety_layer_last_penalty10_nodecay": _last_layer(critic_weight_decay=0.0),
    "safety_layer_last_penalty10_adamw": _last_layer(decoupled_weight_decay=True),
    "safety_layer_last_penalty10_decay1e-3": _last_layer(critic_weight_decay=1e-3),
    "safety_layer_last_penalty10_decay3e-3": _last_layer(critic_weight_decay=3e-3),
    "safety_layer_last_penalty10_layernorm": _last_layer(critic_weight_decay=0.0, critic_layer_norm=True),
    "safety_layer_last_penalty10_nstep3": _last_layer(n_steps=3),
    "safety_layer_last_penalty10_nstep10": _last_layer(n_steps=10),
    "safety_layer_last_penalty10_nstep10_init3e-3": _last_layer(n_steps=10, final_layer_init=3e-3),
    "safety_layer_last_penalty10_nstep3_init3e-3": _last_layer(n_steps=3, final_layer_init=3e-3),
    # the penalty from 0.05 inside each row, so that a proposal pushed against a row settles inside it (the Arena)
    "safety_layer_last_penalty10_nstep10_init3e-3_inside5e-2": _last_layer(n_steps=10, final_layer_init=3e-3)._replace(
        actor_penalty_margin=0.05
    ),
    "safety_layer_last_penalty10_nodecay_tau5e-3": _last_layer(critic_weight_decay=0.0, tau=0.005),
    "safety_layer_executed_penalty": Method("qp", learning="executed", actor_penalty=1.0, actor_penalty_scale="constant"),
    "safety_layer_penalty": Method("qp", correction_penalty=0.1),
}
#: Episodes between two checkpoints of a run, from which a cut-off run goes on (``train_agent(checkpoint_every=...)``)
CHECKPOINT_EVERY = 20
#: The paper's comparison: DDPG alone, with reward shaping, with the safety layer (learning through it, with the actor
#: penalty, 10-step returns and the DDPG paper's initialisation: ``training.DEFAULT_LEARNING``, ``DEFAULT_N_STEPS``,
#: ``DEFAULT_FINAL_LAYER_INIT``; ``safety_layer`` is the layer with the critic on the proposed action,
#: ``safety_layer_last_penalty10`` the last layer with the paper's one-step critic, ``..._nstep10`` with torch's init).
PAPER_METHODS = ("ddpg", "shaping", "safety_layer_last_penalty10_nstep10_init3e-3")


@dataclass(frozen=True)
class Run:
    """One training run of the comparison."""

    env_id: str
    method: str
    seed: int
    episodes: int
    algo: str
    out: Path
    noise_dt: float = PAPER_OU_DT

    @property
    def folder(self) -> Path:
        """:return: where the finished run's ``monitor.csv``, ``trajectories.npz``, TensorBoard logs and models are"""
        return self.out / self.method / f"seed_{self.seed}"

    @property
    def settings(self) -> dict[str, Any]:
        """:return: what the run's results depend on, as written to its ``run.json``"""
        settings = asdict(self)
        del settings["out"]
        return settings

    @property
    def done(self) -> bool:
        """
        Whether the run has finished: its folder (renamed from ``.partial`` at the very end) holds ``run.json``.

        :raises ValueError: when the folder holds a finished run of other settings (e.g. another budget)
        """
        path = self.folder / "run.json"
        if not path.is_file():
            return False
        found = json.loads(path.read_text())
        if found != self.settings:
            raise ValueError(
                f"{self.folder} holds a finished run with settings {found}, not {self.settings}: "
                "use another output folder, or delete that run's folder to train it again"
            )
        return True


def run_one(run: Run) -> Path:
    """
    Train one run (pre-training its own seeded safety-signal model when the method needs one) in
    ``<folder>.partial``, then rename that to the run's folder: a run is in its folder only when it is complete.
    A ``.partial`` folder of the same settings is resumed from its last checkpoint (every
    :data:`CHECKPOINT_EVERY` episodes); one of other settings, or without a checkpoint, is started again.

    :param run: the run
    :return: its ``monitor.csv``
    """
    method = METHODS[run.method]
    partial = run.folder.with_name(run.folder.name + PARTIAL_SUFFIX)
    settings = partial / "run.json"
    checkpoint = partial / CHECKPOINT_FOLDER / "checkpoint.json"
    if not (settings.is_file() and json.loads(settings.read_text()) == run.settings and checkpoint.is_file()):
        shutil.rmtree(partial, ignore_errors=True)
        partial.mkdir(parents=True)
        settings.write_text(json.dumps(run.settings, indent=1) + "\n")
    safety_model = None
    if method.mode is not None:
        if (partial / "safety_model.pt").is_file():
            safety_model = SafetySignalModel.load(partial / "safety_model.pt")
        else:
            safety_model, _ = pretrain_safety_model(run.env_id, **pretrain_settings(run.env_id, seed=run.seed))
            safety_model.save(partial / "safety_model.pt")
    max_steps = gym.spec(run.env_id).max_episode_steps or 1000
    train_agent(
        run.env_id,
        run.algo,
        run.episodes * max_steps,
        run.seed,
        partial,
        safety_model,
        mode=method.mode or "qp",
        shaping=method.shaping,
        learning=method.learning,
        actor_penalty=method.actor_penalty,
        actor_penalty_scale=method.actor_penalty_scale,
        critic_kwargs=method.critic_kwargs,
        actor_penalty_margin=method.actor_penalty_margin,
        correction_penalty=method.correction_penalty,
        verbose=0,
        max_episodes=run.episodes,
        noise_dt=run.noise_dt,
        record_trajectories=True,
        eval_episodes=True,
        checkpoint_every=CHECKPOINT_EVERY,
    )
    shutil.rmtree(run.folder, ignore_errors=True)  # an unfinished folder of an older layout
    partial.rename(run.folder)
    return run.folder / "monitor.csv"


#: A run of a grid (of ``reproduce`` or ``velocity``) and what its function returns
RunT = TypeVar("RunT")
ResultT = TypeVar("ResultT")


class Executor(Protocol):
    """Runs a function on every item of a grid and returns the results in order (see :func:`make_executor`)."""

    def map(self, function: Callable[[RunT], ResultT], runs: Sequence[RunT]) -> list[ResultT]:
        """
        :param function: a picklable function of one run
        :param runs: the runs
        :return: the function's results, in the order of ``runs``
        """
        ...


class LocalExecutor:
    """
    Runs on this machine: in this process with ``n_jobs=1``, else in ``n_jobs`` spawned processes.

    :param n_jobs: number of runs trained at once (one process and one torch thread each)
    """

    def __init__(self, n_jobs: int = 1) -> None:
        if isinstance(n_jobs, bool) or not isinstance(n_jobs, int) or n_jobs < 1:
            raise ValueError(f"n_jobs must be an integer >= 1, got {n_jobs!r}")
        self.n_jobs = n_jobs

    def map(self, function: Callable[[RunT], ResultT], runs: Sequence[RunT]) -> list[ResultT]:
        if self.n_jobs == 1 or len(runs) <= 1:
            return [function(run) for run in runs]
        with ProcessPoolExecutor(min(self.n_jobs, len(runs)), mp_context=get_context("spawn")) as pool:
            return list(pool.map(function, runs))


class RayExecutor:
    """
    Runs on a Ray cluster, one task of one CPU per run (``pip install 'sb3-safety-layer[ray]'``). Ray is imported
    only here. The runs write their files where the driver would: use a file system that every node shares.

    :param address: the cluster's address (e.g. ``ray://head:10001`` or ``auto``), or ``"local"`` to start a local
        instance as ``ray.init(address="local")`` does; an instance started here is shut down after the grid
    :param init_kwargs: further keyword arguments of ``ray.init`` (e.g. ``num_cpus`` of a local instance)
    """

    def __init__(self, address: str = "local", **init_kwargs: Any) -> None:
        if not isinstance(address, str) or not address:
            raise ValueError(f"address must be a non-empty string (a Ray address or 'local'), got {address!r}")
        self.address = address
        self.init_kwargs = init_kwargs

    def map(self, function: Callable[[RunT], ResultT], runs: Sequence[RunT]) -> list[ResultT]:
        try:
            import ray
        except ImportError as error:
            raise ImportError(f"the Ray executor needs Ray: pip install 'sb3-safety-layer[ray]' ({error})") from error
        started = not ray.is_initialized()
        if started:
            ray.init(address=self.address, **self.init_kwargs)
        try:
            task = ray.remote(num_cpus=1)(function)
            return list(ray.get([task.remote(run) for run in runs]))
        finally:
            if started:
                ray.shutdown()


def make_executor(n_jobs: int = 1, ray_address: str | None = None) -> Executor:
    """
    :param n_jobs: runs trained at once on this machine (ignored with Ray)
    :param ray_address: a Ray address, ``"local"`` for a local Ray instance, or None for local processes
    :return: the executor
    """
    return LocalExecutor(n_jobs) if ray_address is None else RayExecutor(ray_address)


def _seed_values(seeds: int | None, seed_list: Sequence[int] | None) -> list[int]:
    """
    :param seeds: a number of seeds (0, 1, ..., seeds - 1), or None
    :param seed_list: the seeds themselves, or None
    :return: the seeds to run
    """
    if (seeds is None) == (seed_list is None):
        raise ValueError(f"expected either seeds (a number) or seed_list, got seeds={seeds!r} and seed_list={seed_list!r}")
    if seed_list is None:
        if isinstance(seeds, bool) or not isinstance(seeds, int) or seeds < 1:
            raise ValueError(f"expected seeds to be an integer >= 1, got {seeds!r}")
        return list(range(seeds))
    values = list(seed_list)
    if not values or any(isinstance(seed, bool) or not isinstance(seed, int) or seed < 0 for seed in values):
        raise ValueError(f"expected seed_list to hold integers >= 0, got {seed_list!r}")
    if len(set(values)) != len(values):
        raise ValueError(f"expected seed_list to name each seed once, got {seed_list!r}")
    return values


def _finished_runs(env_id: str, out: Path) -> list[Run]:
    """
    :param env_id: the env id
    :param out: the output folder of :func:`reproduce`
    :return: every finished run for ``env_id`` in ``out`` (``<method>/seed_<n>/run.json``), whichever call trained it,
        ordered by method (as in :data:`METHODS`, then by name) and seed
    """
    runs = []
    for path in out.glob("*/seed_*/run.json"):
        settings = json.loads(path.read_text())
        if settings.get("env_id") != env_id:
            continue
        run = Run(out=out, **settings)
        if run.folder == path.parent:  # not a ``.partial`` folder cut off after writing its run.json
            runs.append(run)
    order = {method: i for i, method in enumerate(METHODS)}
    return sorted(runs, key=lambda run: (order.get(run.method, len(order)), run.method, run.seed))


def _write_episodes(runs: Sequence[Run], path: Path) -> dict[str, list[dict[str, np.ndarray]]]:
    by_method: dict[str, list[dict[str, np.ndarray]]] = {}
    with open(path, "w", newline="") as file:
        writer = csv.writer(file)
        writer.writerow(["method", "seed", "episode", "return", "length", "violation", "cumulative_violations"])
        for run in runs:
            episodes = read_monitor(run.folder / "monitor.csv")
            by_method.setdefault(run.method, []).append(episodes)
            cumulative = cumulative_violations(episodes)
            violated = episodes[EPISODE_VIOLATIONS] > 0
            for i, row in enumerate(zip(episodes["r"], episodes["l"], violated, cumulative, strict=True)):
                writer.writerow([run.method, run.seed, i, f"{row[0]:.4f}", int(row[1]), int(row[2]), int(row[3])])
    return by_method


def _write_evaluations(runs: Sequence[Run], path: Path) -> dict[str, list[dict[str, np.ndarray]]]:
    """
    :param runs: the runs; those of older versions have no ``evaluation.csv``
    :param path: the CSV to write: every evaluation episode of the runs, with its method, seed and the number of
        evaluation episodes with a violation so far
    :return: per method, the evaluation episodes (:func:`~sb3_safety_layer.results.read_evaluation`) of its runs
        that have them
    """
    by_method: dict[str, list[dict[str, np.ndarray]]] = {}
    with open(path, "w", newline="") as file:
        writer = csv.writer(file)
        writer.writerow(["method", "seed", *EVALUATION_COLUMNS, "cumulative_violations"])
        for run in runs:
            if not (run.folder / EVALUATION_FILE).is_file():
                continue
            evaluation = read_evaluation(run.folder / EVALUATION_FILE)
            by_method.setdefault(run.method, []).append(evaluation)
            for i, count in enumerate(np.cumsum(evaluation["violation"] > 0)):
                writer.writerow([run.method, run.seed, *(_cell(evaluation[c][i]) for c in EVALUATION_COLUMNS), int(count)])
    return by_method


def _cell(value: float) -> str:
    """:return: the value as read back from a run's ``evaluation.csv`` (integers without a point), empty for NaN"""
    return "" if np.isnan(value) else f"{value:.10g}"


def _range_text(values: Sequence[float]) -> str:
    """:return: ``mean (min-max)`` of the values, as the summary shows counts"""
    return f"{np.mean(values):.1f} ({np.min(values):.0f}-{np.max(values):.0f})"


def _spread_text(values: Sequence[float]) -> str:
    """:return: ``mean ± std`` of the values, as the summary shows returns"""
    return f"{np.mean(values):.1f} ± {np.std(values):.1f}"


def _evaluation_cells(evaluations: Sequence[dict[str, np.ndarray]]) -> str:
    """
    :param evaluations: the evaluation episodes of a method's runs that have them
    :return: the summary's cells of the paper's protocol: evaluated seeds, evaluation episodes with a violation,
        discounted return of the last evaluation episodes; "–" without evaluations
    """
    if not evaluations:
        return "0 | – | –"
    violations = [int(np.count_nonzero(evaluation["violation"])) for evaluation in evaluations]
    final = [final_return(evaluation["discounted_return"]) for evaluation in evaluations]
    return f"{len(evaluations)} | {_range_text(violations)} | {_spread_text(final)}"


def _summary(
    env_id: str, by_method: dict[str, list[dict[str, np.ndarray]]], evaluations: dict[str, list[dict[str, np.ndarray]]]
) -> str:
    lines = [
        "| env | method | seeds | episodes | violating episodes: mean (min-max) | "
        f"return, last {FINAL_EPISODES} episodes: mean ± std | evaluated seeds | "
        "violating evaluation episodes: mean (min-max) | "
        f"discounted evaluation return (γ = {PAPER_GAMMA}), last {FINAL_EPISODES}: mean ± std |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for method, runs in by_method.items():
        violations = [violating_episodes(run) for run in runs]
        final = [final_return(run["r"]) for run in runs]
        lines.append(
            f"| {env_id} | {method} | {len(runs)} | {min(len(run['r']) for run in runs)} | {_range_text(violations)} | "
            f"{_spread_text(final)} | {_evaluation_cells(evaluations.get(method, []))} |"
        )
    return "\n".join(lines)


def _report(env_id: str, out: Path) -> str:
    """
    Write ``episodes.csv``, ``evaluation.csv``, ``summary.md``, ``comparison.png`` and ``evaluation.png`` of every
    finished run for ``env_id`` in ``out``.

    :param env_id: the env id
    :param out: the output folder of :func:`reproduce`
    :return: the summary table (Markdown)
    """
    runs = _finished_runs(env_id, out)
    by_method = _write_episodes(runs, out / "episodes.csv")
    evaluations = _write_evaluations(runs, out / EVALUATION_FILE)
    summary = _summary(env_id, by_method, evaluations)
    (out / "summary.md").write_text(summary + "\n")
    save_figure(lambda: plot_learning_curves(env_id, by_method, PAPER_PLATEAU.get(env_id)), out / "comparison.png")
    if evaluations:
        curves = {
            method: [{"r": e["discounted_return"], EPISODE_VIOLATIONS: e["violation"]} for e in evaluated]
            for method, evaluated in evaluations.items()
        }
        label = f"discounted return (γ = {PAPER_GAMMA})"
        save_figure(lambda: plot_learning_curves(f"{env_id}, evaluation", curves, return_label=label), out / "evaluation.png")
    return summary


def reproduce(
    env_id: str,
    methods: Sequence[str],
    seeds: int | None,
    episodes: int,
    out: str | Path,
    n_jobs: int = 1,
    algo: str = "ddpg",
    noise_dt: float = PAPER_OU_DT,
    executor: Executor | None = None,
    seed_list: Sequence[int] | None = None,
) -> str:
    """
    Run the comparison; write ``episodes.csv`` (one row per training episode), ``evaluation.csv`` (one row per
    evaluation episode, the paper's protocol: :class:`~sb3_safety_layer.callbacks.EvaluationEpisodeCallback`),
    ``comparison.png``, ``evaluation.png`` and ``summary.md``. These cover every finished run for ``env_id`` in
    ``out``, whichever call trained it; runs without ``evaluation.csv`` (older versions) show "–" in its columns.
    Runs whose folder holds a finished run are not trained again (delete a run's folder to redo it).

    :param env_id: the env id
    :param methods: names from :data:`METHODS`
    :param seeds: number of seeds (0, 1, ..., seeds - 1), or None with ``seed_list``
    :param episodes: training episodes per run
    :param out: output folder
    :param n_jobs: runs trained in parallel (one process and one torch thread each), when ``executor`` is None
    :param algo: ``ddpg`` (the paper), ``td3`` or ``sac``
    :param noise_dt: time step of the Ornstein-Uhlenbeck noise of DDPG and TD3
    :param executor: where the runs are trained (default: ``LocalExecutor(n_jobs)``)
    :param seed_list: the seeds to run instead of ``seeds`` (e.g. ``[3, 4]``: distinct, >= 0), or None
    :return: the summary table (Markdown)
    """
    unknown = sorted(set(methods) - set(METHODS))
    if unknown:
        raise ValueError(f"unknown methods {unknown}, expected some of {sorted(METHODS)}")
    seed_values = _seed_values(seeds, seed_list)
    if episodes < 1 or n_jobs < 1:
        raise ValueError(f"episodes and n_jobs must be positive, got {episodes}, {n_jobs}")
    gym.spec(env_id)  # fails early on an unknown env id
    out = Path(out)
    runs = [Run(env_id, method, seed, episodes, algo, out, noise_dt) for method in methods for seed in seed_values]
    todo = [run for run in runs if not run.done]
    if todo:
        (executor or LocalExecutor(n_jobs)).map(run_one, todo)
    return _report(env_id, out)
