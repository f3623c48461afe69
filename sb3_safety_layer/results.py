"""
Training results, read the same way by every command (``train``, ``reproduce``, ``plot-zoo``, ``velocity``): SB3
``Monitor`` files written with :data:`~sb3_safety_layer.info_keys.MONITOR_INFO_KEYWORDS`, the per-episode metrics
derived from them, and the one learning-curve figure (:func:`plot_learning_curves`).

Two counts, never mixed up: *violations* are the episodes that left the feasible region (the paper's Fig. 3-4; on
this repository's envs an episode ends at its violation), *cost* is the number of over-limit steps (Safety-Gymnasium's
convention, for envs that go on after a violation, such as the velocity tasks).
"""

from __future__ import annotations

import csv
import importlib.util
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from sb3_safety_layer.callbacks import EVALUATION_COLUMNS
from sb3_safety_layer.info_keys import EPISODE_COST, EPISODE_VIOLATIONS, MONITOR_INFO_KEYWORDS

# The evaluation column that files written before 2026-12-24 do not have.
_LATER_COLUMN = "correction_norm_mean"

if TYPE_CHECKING:
    from matplotlib.figure import Figure

#: The suffix of a run folder still being written (renamed when the run has finished).
PARTIAL_SUFFIX = ".partial"
#: A run's evaluation episodes (:class:`~sb3_safety_layer.callbacks.EvaluationEpisodeCallback`), beside ``monitor.csv``.
EVALUATION_FILE = "evaluation.csv"
#: The return plateau of the paper's DDPG with the safety layer (SPEC §4, read off its figures), marked in the figures.
PAPER_PLATEAU = {"Ball1D-v0": 165.0, "Ball3D-v0": 255.0, "SpaceshipCorridor-v0": 1000.0, "SpaceshipArena-v0": 1000.0}
#: A run's final return is the mean return of its last this many episodes.
FINAL_EPISODES = 10
#: What :func:`plot_learning_curves` can draw the curves against.
AXES = ("episode", "timesteps")
# Points of the common step grid on which runs of different episode lengths are averaged.
_GRID_POINTS = 200


def read_monitor(path: str | Path) -> dict[str, np.ndarray]:
    """
    :param path: a ``monitor.csv`` file written with :data:`~sb3_safety_layer.info_keys.MONITOR_INFO_KEYWORDS`
    :return: one entry per column, one value per episode: return ``r``, length ``l``, time ``t``, ``episode_cost``,
        ``episode_violations``
    """
    with open(path, newline="") as file:
        file.readline()  # the JSON header of SB3's Monitor
        rows = list(csv.DictReader(file))
    columns = ("r", "l", "t", *MONITOR_INFO_KEYWORDS)
    try:
        return {column: np.array([float(row[column]) for row in rows]) for column in columns}
    except KeyError as error:
        raise ValueError(
            f"{path} has no column {error}: write it with Monitor(env, info_keywords={MONITOR_INFO_KEYWORDS}) "
            f'(RL Zoo: monitor_kwargs: "dict(info_keywords={MONITOR_INFO_KEYWORDS})", as zoo_configs/*.yml do)'
        ) from None


def read_monitors(paths: Sequence[str | Path]) -> dict[str, np.ndarray]:
    """
    :param paths: the ``monitor.csv`` files of the envs of one vectorised run (RL Zoo: ``<rank>.monitor.csv``)
    :return: their episodes merged in the order they ended (columns of :func:`read_monitor`)
    """
    if not paths:
        raise FileNotFoundError("no monitor file to read")
    parts = [read_monitor(path) for path in paths]
    merged = {column: np.concatenate([part[column] for part in parts]) for column in parts[0]}
    order = np.argsort(merged["t"], kind="stable")
    return {column: values[order] for column, values in merged.items()}


def read_evaluation(path: str | Path) -> dict[str, np.ndarray]:
    """
    :param path: a CSV of :class:`~sb3_safety_layer.callbacks.EvaluationEpisodeCallback`
    :return: one entry per column of :data:`~sb3_safety_layer.callbacks.EVALUATION_COLUMNS`, one float per evaluation
        episode; NaN for an empty cell (``intervention_rate`` without the safety layer) and for
        ``correction_norm_mean`` in a file written before it existed (2026-12-24)
    """
    with open(path, newline="") as file:
        reader = csv.DictReader(file)
        rows = list(reader)
        missing = [column for column in EVALUATION_COLUMNS if column not in (reader.fieldnames or [])]
    if missing not in ([], [_LATER_COLUMN]):
        raise ValueError(f"{path} has no column {missing[0]!r}: expected the columns {EVALUATION_COLUMNS}")
    return {column: np.array([float(row.get(column) or "nan") for row in rows]) for column in EVALUATION_COLUMNS}


def final_return(returns: np.ndarray) -> float:
    """
    :param returns: the episode returns of a run, in order
    :return: the mean of the last :data:`FINAL_EPISODES`, NaN without episodes
    """
    return float(np.mean(returns[-FINAL_EPISODES:])) if len(returns) else float("nan")


def cumulative_violations(episodes: dict[str, np.ndarray]) -> np.ndarray:
    """
    :param episodes: the monitor columns of a run (:func:`read_monitor`)
    :return: after each episode, the number of episodes so far that had a violation
    """
    return np.cumsum(episodes[EPISODE_VIOLATIONS] > 0)


def violating_episodes(episodes: dict[str, np.ndarray]) -> int:
    """
    :param episodes: the monitor columns of a run (:func:`read_monitor`)
    :return: the number of episodes that had a violation
    """
    return int(np.count_nonzero(episodes[EPISODE_VIOLATIONS]))


def cumulative_cost(episodes: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """
    :param episodes: the monitor columns of a run (:func:`read_monitor`)
    :return: the training steps at the end of each episode, and the over-limit steps up to there
    """
    return np.cumsum(episodes["l"]).astype(int), np.cumsum(episodes[EPISODE_COST])


def save_figure(draw: Callable[[], Figure], path: str | Path, dpi: int = 100) -> Path | None:
    """
    Draw a figure and save it, for the commands whose figure comes beside their tables: without matplotlib (the
    ``plots`` extra) they skip it.

    :param draw: makes the figure
    :param path: the PNG to write
    :param dpi: its resolution
    :return: the path, or None without matplotlib
    """
    if importlib.util.find_spec("matplotlib") is None:
        return None
    draw().savefig(path, dpi=dpi)
    return Path(path)


def _curves(runs: list[dict[str, np.ndarray]], against: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """
    :return: the x values, and one row per run of return and of the cumulative count (violating episodes against
        episodes; over-limit steps against training steps, on a common grid up to the shortest run)
    """
    if against == "episode":
        n = min(len(run["r"]) for run in runs)
        counts = np.stack([cumulative_violations(run)[:n] for run in runs])
        return np.arange(1, n + 1), np.stack([run["r"][:n] for run in runs]), counts
    curves = [cumulative_cost(run) for run in runs]
    grid = np.linspace(max(ends[0] for ends, _ in curves), min(ends[-1] for ends, _ in curves), _GRID_POINTS)
    returns = np.stack([np.interp(grid, ends, run["r"]) for (ends, _), run in zip(curves, runs, strict=True)])
    return grid, returns, np.stack([np.interp(grid, ends, costs) for ends, costs in curves])


def plot_learning_curves(
    title: str,
    by_method: dict[str, list[dict[str, np.ndarray]]],
    plateau: float | None = None,
    against: str = "episode",
    return_label: str = "return",
) -> Figure:
    """
    Return and a cumulative count, the mean over the runs of each method and their min-max band. Against
    ``"episode"``: the count is of violating episodes, as in Fig. 3-4 of Dalal et al. 2018; against ``"timesteps"``:
    of over-limit steps (the cost), for envs that go on after a violation. Draws on a new ``Figure`` without pyplot,
    so the process's matplotlib backend is left alone (save it with ``figure.savefig``).

    :param title: the figure's title, e.g. the env id (above the panels, whose titles say what they show)
    :param by_method: per method, the monitor columns (:func:`read_monitor`) of each of its runs; runs without a
        finished episode are left out
    :param plateau: a return to mark as the paper's plateau, or None
    :param against: one of :data:`AXES`
    :param return_label: what the returns are, for the left axis (e.g. ``"discounted return"``)
    :return: the figure
    """
    if against not in AXES:
        raise ValueError(f"against must be one of {AXES}, got {against!r}")
    from matplotlib.figure import Figure
    from matplotlib.ticker import EngFormatter, MaxNLocator

    figure = Figure(figsize=(11, 4), layout="tight")
    left, right = figure.subplots(1, 2)
    for method, all_runs in by_method.items():
        runs = [run for run in all_runs if len(run["r"])]
        if not runs:
            continue
        x, returns, counts = _curves(runs, against)
        for axis, values in ((left, returns), (right, counts)):
            label = f"{method} ({len(runs)} {'run' if len(runs) == 1 else 'runs'})"
            line = axis.plot(x, values.mean(axis=0), label=label)[0]
            axis.fill_between(x, values.min(axis=0), values.max(axis=0), color=line.get_color(), alpha=0.2)
    if plateau is not None:
        left.axhline(plateau, color="grey", linestyle="--", linewidth=1, label=f"paper's plateau (~{plateau:g})")
    xlabel, count, what = (
        ("episode", "violations", "cumulative constraint violations")
        if against == "episode"
        else ("training steps", "over-limit steps", "cumulative training cost")
    )
    figure.suptitle(title)  # once, above both panels: a long env id does not cut the panels' titles
    left.set(xlabel=xlabel, ylabel=return_label, title=return_label)
    right.set(xlabel=xlabel, ylabel=count, title=what)
    if against == "episode":
        for axis in (left.xaxis, right.xaxis, right.yaxis):
            axis.set_major_locator(MaxNLocator(integer=True))
    else:  # a safe run's cost and an unconstrained one's lie orders of magnitude apart: both visible
        right.set_yscale("symlog", linthresh=10)
        for axis in (left.xaxis, right.xaxis):
            axis.set_major_formatter(EngFormatter(sep=""))  # 50k, 100k, ...
        right.set_ylabel(f"{count} (log scale above 10)")
    left.legend(fontsize="small")
    return figure
