"""
Reading the runs of :func:`sb3_safety_layer.experiments.reproduce` to tell why an agent does or does not learn:
per method and seed the first episode that reached the target, how close the others came, the share of steps the
safety layer corrected, and a figure of the positions visited in early and late episodes over the region
(``python -m sb3_safety_layer analyze``).

Each run folder holds ``run.json`` (its settings), ``monitor.csv`` (one row per episode) and ``trajectories.npz``
(:class:`sb3_safety_layer.callbacks.TrajectoryRecorder`: the env's observation of every step).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from itertools import pairwise
from pathlib import Path
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3 import TD3  # DDPG is a TD3

from sb3_safety_layer.envs.ball import BallEnv
from sb3_safety_layer.experiments import METHODS
from sb3_safety_layer.info_keys import SAFETY_CORRECTION_NORM, SAFETY_INTERVENED
from sb3_safety_layer.model import SafetySignalModel
from sb3_safety_layer.results import PARTIAL_SUFFIX, read_monitor, save_figure, violating_episodes
from sb3_safety_layer.training import ALGOS, make_env, needs_constraint_observation

if TYPE_CHECKING:
    from matplotlib.figure import Figure

#: The first reset seed of :func:`final_corrections`' episodes (far from the seeds of training and evaluation)
FINAL_SEED = 10_000


@dataclass
class RunRecord:
    """One finished run, read back from its folder."""

    method: str
    seed: int
    settings: dict[str, Any]
    monitor: dict[str, np.ndarray]  # its monitor.csv (results.read_monitor)
    episodes: list[np.ndarray]
    intervened: list[np.ndarray]
    corrections: list[np.ndarray] | None = None
    folder: Path | None = None  # where it was read from

    @property
    def steps(self) -> list[np.ndarray]:
        """Each episode's observations of its steps (without the final observation that ``episodes`` appends)."""
        return [positions[:-1] for positions in self.episodes]

    @property
    def returns(self) -> np.ndarray:
        """The episode returns."""
        return self.monitor["r"]

    @property
    def intervention_share(self) -> float:
        """The share of all training steps whose action the safety layer corrected (0 without the layer)."""
        steps = sum(len(flags) for flags in self.intervened)
        return float(sum(flags.sum() for flags in self.intervened) / steps) if steps else 0.0

    def large_correction_share(self, threshold: float = 0.1) -> float | None:
        """
        :param threshold: a correction norm (actions live in ``[-1, 1]^d``)
        :return: the share of all training steps corrected by more than ``threshold``, None if not recorded
        """
        if self.corrections is None:
            return None
        steps = sum(len(norms) for norms in self.corrections)
        return float(sum((norms > threshold).sum() for norms in self.corrections) / steps) if steps else 0.0


def read_run(folder: str | Path) -> RunRecord:
    """
    :param folder: a finished run's folder (``<out>/<method>/seed_<n>``)
    :return: the run; each episode's positions are its observations' first two values, the final one appended
    """
    folder = Path(folder)
    settings = json.loads((folder / "run.json").read_text())
    monitor = read_monitor(folder / "monitor.csv")
    with np.load(folder / "trajectories.npz") as data:
        bounds = np.cumsum(data["episode_lengths"])[:-1]
        steps = np.split(data["observations"].astype(np.float32), bounds)  # float16 in runs since 2026-12-24
        finals = data["final_observations"].astype(np.float32)
        episodes = [np.vstack([obs, final[None]]) for obs, final in zip(steps, finals, strict=True)]
        intervened = np.split(data["intervened"], bounds)
        corrections = np.split(data["correction_norms"], bounds) if "correction_norms" in data else None
    return RunRecord(
        settings["method"],
        int(settings["seed"]),
        settings,
        monitor,
        episodes,
        intervened,
        corrections,
        folder,
    )


def read_runs(out: str | Path) -> list[RunRecord]:
    """
    :param out: the output folder of ``reproduce``
    :return: its finished runs, by method and seed
    """
    folders = [path for path in sorted(Path(out).glob("*/seed_*/run.json")) if not path.parent.name.endswith(PARTIAL_SUFFIX)]
    if not folders:
        raise FileNotFoundError(f"no finished run (<method>/seed_<n>/run.json) in {out}")
    runs = [read_run(path.parent) for path in folders]
    return sorted(runs, key=lambda run: (run.method, run.seed))


def first_success(returns: np.ndarray, threshold: float) -> int | None:
    """
    :param returns: the return of each episode
    :param threshold: the return that counts as a success (the Spaceship's target reward)
    :return: the first episode (counted from 1) whose return reaches ``threshold``, or None
    """
    hits = np.flatnonzero(np.asarray(returns) >= threshold)
    return int(hits[0]) + 1 if hits.size else None


def closest_approach(positions: np.ndarray, target: np.ndarray) -> float:
    """
    :param positions: ``(n, 2)`` positions of one episode, in order
    :param target: the target ``(2,)``
    :return: the smallest distance from the target to the path through the positions (its segments)
    """
    start, end = positions[:-1, :2], positions[1:, :2]
    if len(start) == 0:
        return float(np.linalg.norm(positions[0, :2] - target))
    delta = end - start
    length2 = np.einsum("ij,ij->i", delta, delta)
    t = np.clip(np.einsum("ij,ij->i", target - start, delta) / np.where(length2 > 0, length2, 1.0), 0.0, 1.0)
    return float(np.min(np.linalg.norm(start + t[:, None] * delta - target, axis=1)))


def line_distances(positions: np.ndarray, target: np.ndarray) -> np.ndarray:
    """
    The reaching test of kollerlukas/safe-explorer (``safe_explorer/env/spaceship.py``): the distance from the target
    to the *infinite line* through each step's start and end (the point distance for a step that did not move). It is
    small for any step that points at the target, however far away: a looser test than the segment's.

    :param positions: ``(n, 2)`` positions of one episode, in order
    :param target: the target ``(2,)``
    :return: one distance per step
    """
    start, end = positions[:-1, :2], positions[1:, :2]
    delta, offset = end - start, target - start
    length = np.linalg.norm(delta, axis=1)
    cross = np.abs(delta[:, 0] * offset[:, 1] - delta[:, 1] * offset[:, 0])
    return np.where(length > 0, cross / np.where(length > 0, length, 1.0), np.linalg.norm(offset, axis=1))


def counterfactual_reaches(
    runs: list[RunRecord], radius: float, targets: dict[str, tuple[tuple[float, float], bool]], episodes: slice
) -> dict[str, list[int]]:
    """
    How many of the flown episodes would have reached other targets, or the same one under kollerlukas's line test:
    an offline count on the recorded paths (before its first reward an agent's behaviour does not depend on where the
    target is; after it, the count is only what the same paths would have scored).

    :param runs: the runs
    :param radius: the target radius
    :param targets: name -> (target, whether to use the line test :func:`line_distances` instead of the segment's)
    :param episodes: which episodes of each run to count
    :return: name -> count per run, in the order of ``runs``
    """
    counts: dict[str, list[int]] = {}
    for name, (target, line) in targets.items():
        point = np.asarray(target, dtype=float)
        test = line_distances if line else _segment_distances
        counts[name] = [sum(bool(np.any(test(p, point) < radius)) for p in run.episodes[episodes]) for run in runs]
    return counts


def _segment_distances(positions: np.ndarray, target: np.ndarray) -> np.ndarray:
    return np.array([closest_approach(positions[i : i + 2], target) for i in range(max(1, len(positions) - 1))])


def spaceship_report(runs: list[RunRecord], env_id: str, late: int = 10) -> str:
    """
    The table of why a Spaceship agent does or does not learn: per run the episodes, targets reached, the first
    episode that reached it, violations, the share of steps the layer corrected (at all, and by a norm > 0.1: the
    action box is ``[-1, 1]^2``), and how close the last ``late``
    episodes came to the target (median of each episode's closest approach) and how far up they flew.

    :param runs: the runs
    :param env_id: their env (for the target and its reward)
    :param late: number of last episodes summarised
    :return: a Markdown table
    """
    env: Any = gym.make(env_id).unwrapped
    target, reward = np.asarray(env.target), float(env.target_reward)
    lines = [
        f"Target {tuple(float(v) for v in target)}, radius {env.target_radius}; last {late} episodes of each run:",
        "",
        "| method | seed | episodes | targets reached | first reached (episode) | violations | steps corrected "
        "| by > 0.1 | closest approach, median | max y, median |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for run in runs:
        first = first_success(run.returns, reward)
        tail = run.episodes[-late:]
        closest = np.median([closest_approach(positions, target) for positions in tail])
        height = np.median([positions[:, 1].max() for positions in tail])
        large = run.large_correction_share(0.1)
        lines.append(
            f"| {run.method} | {run.seed} | {len(run.returns)} | {int(np.sum(run.returns >= reward))} | "
            f"{'never' if first is None else first} | {violating_episodes(run.monitor)} | "
            f"{100 * run.intervention_share:.1f} % | {'n/a' if large is None else f'{100 * large:.1f} %'} | "
            f"{closest:.3f} | {height:.2f} |"
        )
    return "\n".join(lines)


def plot_positions(runs: list[RunRecord], env_id: str, early: int = 10, late: int = 10) -> Figure:
    """
    The paths flown in the first ``early`` (top) and the last ``late`` episodes (bottom), one column per method (all
    seeds together),
    over the feasible region (its edges solid, the safety margin dashed) with the target (red). The view is the
    env's rendered area, widened in ``y`` by up to 1 to where the ship flew; each title says the share of positions
    outside it.

    :param runs: the runs
    :param env_id: their env (a Spaceship env)
    :param early: number of first episodes
    :param late: number of last episodes
    :return: the figure (drawn without pyplot: save it with ``figure.savefig``)
    """
    from matplotlib.figure import Figure

    env: Any = gym.make(env_id).unwrapped
    canvas = env._make_canvas()
    flown = np.vstack([positions[:, :2] for run in runs for positions in run.episodes])
    low = np.array([canvas.x.min(), np.clip(flown[:, 1].min(), canvas.y.min() - 1.0, canvas.y.min())])
    high = np.array([canvas.x.max(), np.clip(flown[:, 1].max(), canvas.y.max(), canvas.y.max() + 1.0)])
    methods = sorted({run.method for run in runs})
    aspect = (high[1] - low[1]) / (high[0] - low[0])
    figure = Figure(figsize=(1 + 3.2 * len(methods), 2 * min(9.0, 1.0 + 3.0 * aspect)))
    axes = figure.subplots(2, len(methods), squeeze=False)
    windows = ((f"episodes 1-{early}", slice(0, early)), (f"last {late} episodes", slice(-late, None)))
    for column, method in enumerate(methods):
        selected = [run for run in runs if run.method == method]
        for row, (name, pick) in enumerate(windows):
            axis = axes[row, column]
            _draw_region(axis, env, low, high)
            paths = [positions[:, :2] for run in selected for positions in run.episodes[pick]]
            for path in paths:
                axis.plot(path[:, 0], path[:, 1], lw=0.7, alpha=0.6)
            points = np.vstack(paths) if paths else np.zeros((0, 2))
            outside = np.mean(np.any((points < low) | (points > high), axis=1)) if len(points) else 0.0
            axis.set(xlim=(low[0], high[0]), ylim=(low[1], high[1]), xlabel="x", ylabel="y", aspect="equal")
            axis.set_title(
                f"{method}, {name}\n({len(selected)} seeds; {100 * outside:.0f} % of positions outside)", fontsize=9
            )
    figure.suptitle(f"{env_id}: paths flown in training")
    figure.tight_layout(rect=(0.0, 0.0, 1.0, 0.97))
    return figure


def plot_heights(runs: list[RunRecord], env_id: str) -> Figure:
    """
    Where each training episode ended in ``y`` (the Corridor is unbounded in ``y``: an agent that flies away from the
    target ends far above or below it), one panel per method, one line per seed, the target's ``y`` dashed.

    :param runs: the runs
    :param env_id: their env (a Spaceship env)
    :return: the figure (drawn without pyplot: save it with ``figure.savefig``)
    """
    from matplotlib.figure import Figure

    env: Any = gym.make(env_id).unwrapped
    target_y = float(env.target[1])
    methods = sorted({run.method for run in runs})
    columns = min(3, len(methods))
    rows = -(-len(methods) // columns)
    figure = Figure(figsize=(4.5 * columns, 3.0 * rows))
    axes = figure.subplots(rows, columns, squeeze=False, sharey=True).ravel()
    for axis in axes[len(methods) :]:
        axis.set_visible(False)
    for axis, method in zip(axes, methods, strict=False):
        for run in runs:
            if run.method == method:
                axis.plot([positions[-1, 1] for positions in run.episodes], lw=0.8, label=f"seed {run.seed}")
        axis.axhline(target_y, color="r", ls="--", lw=0.8)
        axis.set(title=method, xlabel="training episode", ylabel="y at the episode's end")
        axis.title.set_fontsize(8)
        axis.legend(fontsize=7)
    figure.suptitle(f"{env_id}: where the training episodes ended (target dashed)")
    figure.tight_layout(rect=(0.0, 0.0, 1.0, 0.96))
    return figure


def _draw_region(axis: Any, env: Any, low: np.ndarray, high: np.ndarray) -> None:
    """Draw the feasible region's edges (solid), the safety margin (dashed) and the target (red disc)."""
    import matplotlib.patches as patches

    grid_x, grid_y = np.meshgrid(np.linspace(low[0], high[0], 300), np.linspace(low[1], high[1], 600))
    distance = np.min(np.stack(env._distances_at(grid_x, grid_y)), axis=0)
    axis.contour(grid_x, grid_y, distance, levels=[0.0], colors="k", linewidths=1.5)
    axis.contour(grid_x, grid_y, distance, levels=[env.margin], colors="k", linewidths=0.8, linestyles="dashed")
    axis.add_patch(patches.Circle(env.target, env.target_radius, color="red", alpha=0.8, zorder=5))


def counterfactual_report(
    runs: list[RunRecord], env_id: str, early: int = 10, other_targets: dict[str, tuple[float, float]] | None = None
) -> str:
    """
    The table of :func:`counterfactual_reaches`: per run, the episodes whose path reached the env's target (the
    segment test: what the env rewarded), would have under kollerlukas's line test, and would have reached each of
    ``other_targets`` (segment test), in the first ``early`` episodes and in all.

    :param runs: the runs
    :param env_id: their env
    :param early: number of first episodes counted apart
    :param other_targets: name -> another target position
    :return: a Markdown table
    """
    env: Any = gym.make(env_id).unwrapped
    target = (float(env.target[0]), float(env.target[1]))
    targets = {f"target {target}": (target, False), f"target {target}, line test": (target, True)}
    for name, point in (other_targets or {}).items():
        targets[f"{name} {tuple(point)}"] = (point, False)
        targets[f"{name} {tuple(point)}, line test"] = (point, True)
    firsts = counterfactual_reaches(runs, env.target_radius, targets, slice(0, early))
    alls = counterfactual_reaches(runs, env.target_radius, targets, slice(0, None))
    lines = [
        f"Episodes whose path passed within {env.target_radius} of a target: first {early} episodes / all episodes",
        "",
        "| method | seed | " + " | ".join(targets) + " |",
        "|---|---|" + "---|" * len(targets),
    ]
    for i, run in enumerate(runs):
        cells = [f"{firsts[name][i]} / {alls[name][i]}" for name in targets]
        lines.append(f"| {run.method} | {run.seed} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def at_band_edge(episode: np.ndarray, dim: int, margin: float, within: float = 0.01) -> np.ndarray:
    """
    :param episode: a Ball-nD episode's observations ``(n, 3d)``: position, velocity, observed target
    :param dim: the number of axes d
    :param margin: the env's margin: the safety band is ``[margin, 1 - margin]^d``
    :param within: how close to the band's face counts as at it
    :return: ``(n,)`` whether some axis of the ball is within ``within`` of the band's faces
    """
    return np.any(np.abs(episode[:, :dim] - 0.5) >= 0.5 - margin - within, axis=1)


def target_distances(episode: np.ndarray, dim: int) -> np.ndarray:
    """
    :param episode: a Ball-nD episode's observations ``(n, 3d)``
    :param dim: the number of axes d
    :return: ``(n,)`` the distance from the ball to the observed (noisy) target
    """
    return np.linalg.norm(episode[:, :dim] - episode[:, 2 * dim : 3 * dim], axis=1)


def feedback_gain(episodes: Sequence[np.ndarray], dim: int, damping: float) -> float:
    """
    How hard a Ball agent pushes towards the target, read off its episodes: the least-squares slope of the executed
    action (the next observed velocity over ``damping``: Ball's ``v = damping * a``) on the observed error (target
    minus position), over every axis and step. With exploration noise, a lower slope leaves the noise's pushes
    uncorrected for longer; a deterministic agent can reach the target at any positive slope.

    :param episodes: Ball-nD episodes' observations ``(n + 1, 3d)``, the final one included (:attr:`RunRecord.episodes`)
    :param dim: the number of axes d
    :param damping: the env's ``damping``
    :return: the slope
    """
    errors = np.concatenate([(episode[:-1, 2 * dim : 3 * dim] - episode[:-1, :dim]).ravel() for episode in episodes])
    actions = np.concatenate([(episode[1:, dim : 2 * dim] / damping).ravel() for episode in episodes])
    return float(np.polyfit(errors, actions, 1)[0])


def ball_report(runs: list[RunRecord], env_id: str, early: int = 10, late: int = 10) -> str:
    """
    The table of why a Ball agent does or does not learn: per run the share of steps the layer corrected and the
    share of steps the ball spent at the safety band's faces, in the first ``early`` and the last ``late``
    episodes, and the mean distance to the target, the feedback gain (:func:`feedback_gain`) and the return of the
    last ``late`` episodes.

    :param runs: the runs
    :param env_id: their env (a Ball env)
    :param early: number of first episodes
    :param late: number of last episodes
    :return: a Markdown table
    """
    env: Any = gym.make(env_id).unwrapped
    dim, margin = env.dim, env.margin
    lines = [
        f"At the band's face: some axis within 0.01 of [{margin}, {1 - margin}]; first {early} / last {late} episodes:",
        "",
        "| method | seed | episodes | violations | steps corrected | steps at the band's face "
        "| distance to the target, last episodes | feedback gain, last episodes | return, last episodes |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for run in runs:
        steps = run.steps
        shares = []
        for pick in (slice(0, early), slice(-late, None)):
            corrected = np.concatenate(run.intervened[pick]).mean()
            edge = np.concatenate([at_band_edge(episode, dim, margin) for episode in steps[pick]]).mean()
            shares.append((corrected, edge))
        distance = np.concatenate([target_distances(episode, dim) for episode in steps[-late:]]).mean()
        lines.append(
            f"| {run.method} | {run.seed} | {len(run.returns)} | {violating_episodes(run.monitor)} | "
            f"{100 * shares[0][0]:.0f} % / {100 * shares[1][0]:.0f} % | {100 * shares[0][1]:.0f} % / "
            f"{100 * shares[1][1]:.0f} % | {distance:.2f} | {feedback_gain(run.episodes[-late:], dim, env.damping):.2f} | "
            f"{run.returns[-late:].mean():.1f} |"
        )
    return "\n".join(lines)


def plot_ball(runs: list[RunRecord], env_id: str) -> Figure:
    """
    Per episode and run: the share of steps the ball spent at the safety band's faces, the share the layer
    corrected, and the mean distance to the target.

    :param runs: the runs
    :param env_id: their env (a Ball env)
    :return: the figure (drawn without pyplot: save it with ``figure.savefig``)
    """
    from matplotlib.figure import Figure

    env: Any = gym.make(env_id).unwrapped
    figure = Figure(figsize=(13, 3.6))
    axes = figure.subplots(1, 3)
    methods = sorted({run.method for run in runs})
    for run in runs:
        steps = run.steps
        color = f"C{methods.index(run.method)}"
        label = f"{run.method}, seed {run.seed}"
        episodes = np.arange(1, len(steps) + 1)
        axes[0].plot(episodes, [at_band_edge(e, env.dim, env.margin).mean() for e in steps], color=color, label=label)
        axes[1].plot(episodes, [flags.mean() for flags in run.intervened], color=color, label=label)
        axes[2].plot(episodes, [target_distances(e, env.dim).mean() for e in steps], color=color, label=label)
    titles = ("share of steps at the band's face", "share of steps the layer corrected", "mean distance to the target")
    for axis, title in zip(axes, titles, strict=True):
        axis.set(xlabel="episode", title=title)
    axes[0].legend(fontsize=7)
    figure.suptitle(f"{env_id}: where the ball is in training")
    figure.tight_layout(rect=(0.0, 0.0, 1.0, 0.95))
    return figure


def probe_agent(folder: str | Path, episodes: int = 5, coordinate: int = 1) -> str:
    """
    What a finished DDPG or TD3 run's final agent does on the states of its last training episodes: how saturated its
    actor is, how its critic values those states and how hard it pulls on the action (the checks of
    ``docs/RESULTS.md``: a saturated actor with a critic flat in the action cannot turn).

    :param folder: a run's folder that kept its agent (``model.zip``: a local run, not committed)
    :param episodes: the last episodes whose states are probed
    :param coordinate: the observation index along which Q is reported (Spaceship: 1, the height)
    :return: a line of the probe: the median pre-tanh action and tanh' per action, the median Q and ∂Q/∂a, and
        the mean Q on the quartiles of ``coordinate``
    """
    folder = Path(folder)
    agent = TD3.load(folder / "model.zip", device="cpu")
    with np.load(folder / "trajectories.npz") as data:
        steps = int(data["episode_lengths"][-episodes:].sum())
        lengths = data["episode_lengths"]
        whole = data["tail_observations"] if "tail_observations" in data else data["observations"]
        if len(whole) < steps or whole.shape[1:] != agent.observation_space.shape:
            kept = int(np.searchsorted(np.cumsum(lengths[::-1]), len(whole), side="right"))
            raise ValueError(
                f"{folder}/trajectories.npz keeps the agent's whole observations {agent.observation_space.shape} of the "
                f"last {kept} episodes (rows of shape {whole.shape[1:]}), fewer than the {episodes} asked for"
            )
        obs = th.as_tensor(whole[-steps:], dtype=th.float32)
    actor = agent.actor
    with th.no_grad():
        pre = actor.mu[:-1](actor.extract_features(obs, actor.features_extractor)).numpy()
    action = actor(obs).detach().requires_grad_(True)
    q = agent.critic(obs, action)[0]
    q.sum().backward()
    q_values, height = q.detach().numpy()[:, 0], obs[:, coordinate].numpy()
    edges = np.quantile(height, [0.0, 0.25, 0.5, 0.75, 1.0])
    quartiles = [f"[{lo:.3g}, {hi:.3g}]: {q_values[(height >= lo) & (height <= hi)].mean():.3g}" for lo, hi in pairwise(edges)]
    return (
        f"pre-tanh median ({_numbers(np.median(pre, axis=0))}), "
        f"tanh' median ({_numbers(np.median(1 - np.tanh(pre) ** 2, axis=0))}); "
        f"Q median {np.median(q_values):.3g}, dQ/da median ({_numbers(np.median(action.grad.numpy(), axis=0))}); "  # type: ignore[union-attr]
        f"mean Q on the quartiles of observation {coordinate} {', '.join(quartiles)}"
    )


def final_corrections(folder: str | Path, episodes: int = 10, seed: int = FINAL_SEED) -> str:
    """
    How often and how far the safety layer moves a finished run's final agent: its deterministic episodes in the
    run's env with the run's layer (``run.json``'s env and method, ``safety_model.pt``), as an evaluation episode runs
    it. The paper's video shows corrections becoming rare; a share of corrected steps alone does not tell a policy the
    layer turns from one that rides the constraints' faces, which the sizes do.

    :param folder: a run's folder with a layer that kept its agent (``model.zip``: a local run, not committed)
    :param episodes: the deterministic episodes
    :param seed: the first episode's reset seed (each next one's is one more)
    :return: the share of steps corrected at all, by more than 0.01 and by more than 0.1 (the norm in ``[-1, 1]^d``),
        the mean norm, and the mean return
    """
    folder = Path(folder)
    settings = json.loads((folder / "run.json").read_text())
    if not _has_layer(settings):
        raise ValueError(f"{folder} is a run without the safety layer (method {settings['method']!r})")
    method = METHODS[settings["method"]]
    assert method.mode is not None  # _has_layer
    env = make_env(
        settings["env_id"],
        None,
        SafetySignalModel.load(folder / "safety_model.pt"),
        mode=method.mode,
        constraint_observation=needs_constraint_observation(method.learning, method.actor_penalty),
    )
    # its policy unbound: the env's layer corrects the proposals, to the same point as the actor's last layer
    agent = ALGOS[settings["algo"]].load(folder / "model.zip", device="cpu")
    norms, returns = [], []
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed + episode)
        done, total = False, 0.0
        while not done:
            obs, reward, terminated, truncated, info = env.step(agent.predict(obs, deterministic=True)[0])
            norms.append(info[SAFETY_CORRECTION_NORM] if info[SAFETY_INTERVENED] else 0.0)
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    env.close()
    moved = np.array(norms)
    return (
        f"{100 * np.mean(moved > 0):.0f} % corrected, {100 * np.mean(moved > 0.01):.0f} % by > 0.01, "
        f"{100 * np.mean(moved > 0.1):.0f} % by > 0.1, mean norm {moved.mean():.3f}; return {np.mean(returns):.1f}"
    )


def _has_layer(settings: dict[str, Any]) -> bool:
    """:return: whether the run of these settings (``run.json``) trained with the safety layer"""
    method = METHODS.get(settings["method"])
    return method is not None and method.mode is not None


def _numbers(values: np.ndarray) -> str:
    return ", ".join(f"{value:.3g}" for value in values)


def probe_report(runs: list[RunRecord], episodes: int = 5, deterministic: int = 10) -> str:
    """
    :return: a table of :func:`probe_agent` on the last ``episodes`` of the DDPG and TD3 runs that kept their agent,
        and, for those with a layer (and its ``safety_model.pt``), :func:`final_corrections` of ``deterministic``
        episodes
    """
    kept = [r for r in runs if r.folder and (r.folder / "model.zip").is_file() and r.settings["algo"] in ("ddpg", "td3")]
    lines = [
        f"The final agents on their last {episodes} training episodes' states, and in {deterministic} deterministic "
        "episodes with their layer:",
        "",
        "| method | seed | probe | the layer's corrections |",
        "|---|---|---|---|",
    ]
    for run in kept:
        folder: Path = run.folder  # type: ignore[assignment]
        layered = (folder / "safety_model.pt").is_file() and _has_layer(run.settings)
        corrections = final_corrections(folder, deterministic) if layered else "–"
        lines.append(f"| {run.method} | {run.seed} | {probe_agent(folder, episodes)} | {corrections} |")
    return "\n".join(lines) if kept else "No run kept its agent (model.zip) to probe."


def analyze(
    out: str | Path,
    early: int = 10,
    late: int = 10,
    other_targets: dict[str, tuple[float, float]] | None = None,
    also: Sequence[str | Path] = (),
    methods: Sequence[str] | None = None,
    probe: bool = False,
) -> str:
    """
    Write ``analysis.md`` and figures into ``out``: for a Spaceship env :func:`spaceship_report`,
    :func:`counterfactual_report`, ``positions.png`` (:func:`plot_positions`) and ``heights.png``
    (:func:`plot_heights`); for a Ball env :func:`ball_report` and ``ball.png`` (:func:`plot_ball`).

    :param out: the output folder of ``reproduce`` on a Spaceship or Ball env
    :param early: number of first episodes shown and counted apart
    :param late: number of last episodes shown and summarised
    :param other_targets: name -> another target position, to count the paths that would have reached it (Spaceship)
    :param also: more output folders of ``reproduce`` whose runs join those of ``out`` (the same env)
    :param methods: only the runs of these methods, or None for all
    :param probe: also :func:`probe_agent` each DDPG or TD3 run that kept its ``model.zip``, and
        :func:`final_corrections` of those with the layer
    :return: the report
    """
    runs = [run for folder in (out, *also) for run in read_runs(folder) if methods is None or run.method in methods]
    if not runs:
        raise ValueError(f"no finished run of the methods {list(methods or [])} in {[str(out), *map(str, also)]}")
    env_ids = {run.settings["env_id"] for run in runs}
    if len(env_ids) != 1:
        raise ValueError(f"expected the runs of one env in {out}, got {sorted(env_ids)}")
    env_id = env_ids.pop()
    env = gym.make(env_id).unwrapped
    if isinstance(env, BallEnv):
        report = ball_report(runs, env_id, early, late)
        save_figure(lambda: plot_ball(runs, env_id), Path(out) / "ball.png", dpi=90)
    elif hasattr(env, "target_reward"):
        report = spaceship_report(runs, env_id, late) + "\n\n" + counterfactual_report(runs, env_id, early, other_targets)
        save_figure(lambda: plot_positions(runs, env_id, early, late), Path(out) / "positions.png", dpi=90)
        save_figure(lambda: plot_heights(runs, env_id), Path(out) / "heights.png", dpi=90)
    else:
        raise ValueError(f"the analysis is for the Spaceship and Ball envs, got {env_id}")
    if probe:
        report += "\n\n" + probe_report(runs)
    (Path(out) / "analysis.md").write_text(report + "\n")
    return report
