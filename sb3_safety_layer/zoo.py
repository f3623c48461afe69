"""
RL Zoo companions: the hyper-parameters of the paper's DDPG for the Python configs of ``zoo_configs/``, a video
runner and a cost/violation plot for zoo log folders.

RL Zoo (``rl_zoo3``) writes each run to ``<folder>/<algo>/<env>_<id>/``: the agent ``<env>.zip``, one
``<rank>.monitor.csv`` per training env, and ``<env>/config.yml`` (the hyper-parameters, ``env_wrapper`` included)
beside ``<env>/args.yml`` (the command line, ``gym_packages`` included). ``rl_zoo3.record_video`` has no
``--gym-packages`` and ``plot_train`` cannot plot costs: ``python -m sb3_safety_layer video`` and ``plot-zoo`` can.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.vec_env import VecEnv

from sb3_safety_layer.info_keys import CONSTRAINT_VIOLATION, MONITOR_INFO_KEYWORDS
from sb3_safety_layer.results import (
    AXES,
    FINAL_EPISODES,
    PAPER_PLATEAU,
    final_return,
    plot_learning_curves,
    read_monitors,
    violating_episodes,
)
from sb3_safety_layer.training import DEFAULT_ACTOR_PENALTY, DEFAULT_LEARNING, algo_kwargs, needs_constraint_observation

VIDEO_SUFFIXES = (".gif", ".mp4")
#: env id -> (zoo training steps: the paper's episodes times the longest episode, action size)
PAPER_ZOO_ENVS: dict[str, tuple[int, int]] = {
    "Ball1D-v0": (100_000, 1),  # ~330 episodes of 300 steps
    "Ball3D-v0": (600_000, 3),  # 2000 episodes of 300 steps
    "SpaceshipCorridor-v0": (27_000, 2),  # 180 episodes of at most 150 steps
    "SpaceshipArena-v0": (540_000, 2),  # 1200 episodes of at most 450 steps
}
#: ``monitor_kwargs`` of every config: the cost columns in each ``<exp>/<rank>.monitor.csv``
ZOO_MONITOR_KWARGS = f"dict(info_keywords={MONITOR_INFO_KEYWORDS})"


def paper_ddpg_hyperparams(
    env_id: str, algo: str = "ddpg", learning: str = "proposed", actor_penalty: float = 0.0
) -> dict[str, Any]:
    """
    The zoo hyper-parameters of the paper's DDPG (SPEC §3) on one env, with the Ornstein-Uhlenbeck noise object:
    the zoo's ``noise_type`` builds SB3's noise with dt = 0.01, so a YAML config cannot give the paper's.

    :param env_id: one of :data:`PAPER_ZOO_ENVS`
    :param algo: ``ddpg``, or ``td3`` (the same networks with two critics and SB3's TD3 defaults)
    :param learning: how the agent learns under the layer (:data:`~sb3_safety_layer.training.LEARNING`); all but
        ``proposed`` need :func:`safety_layer_env_wrapper` (with ``constraint_observation`` for ``last_layer`` and
        the penalty)
    :param actor_penalty: κ of the actor's penalty on proposals beyond the linearised constraints
    :return: the hyper-parameters, without ``env_wrapper``
    """
    if env_id not in PAPER_ZOO_ENVS or algo not in ("ddpg", "td3"):
        raise ValueError(f"expected an env of {sorted(PAPER_ZOO_ENVS)} and algo 'ddpg' or 'td3', got {env_id!r}, {algo!r}")
    n_timesteps, n_actions = PAPER_ZOO_ENVS[env_id]
    hyperparams = algo_kwargs(algo, n_actions, learning=learning, actor_penalty=actor_penalty)  # as `train`, `reproduce`
    policy = hyperparams["policy"]
    callbacks = ["sb3_safety_layer.callbacks.SafetyMetricsCallback"]
    if needs_constraint_observation(learning, actor_penalty):
        callbacks.append("sb3_safety_layer.last_layer.LastLayerCallback")
    hyperparams.update(
        n_timesteps=n_timesteps,
        policy=f"{policy.__module__}.{policy.__qualname__}",  # config.yml keeps names, not classes
        monitor_kwargs=ZOO_MONITOR_KWARGS,
        callback=callbacks[0] if len(callbacks) == 1 else callbacks,
    )
    if "replay_buffer_class" in hyperparams:
        # rl_zoo3.enjoy needs a string ("HerReplayBuffer" in replay_buffer_class); the zoo evaluates it in its module
        buffer = hyperparams["replay_buffer_class"]
        hyperparams["replay_buffer_class"] = f"get_class_by_name('{buffer.__module__}.{buffer.__qualname__}')"
    return hyperparams


def shaping_env_wrapper(env_id: str) -> list[dict[str, dict[str, float]]]:
    """
    :param env_id: the env id
    :return: the ``env_wrapper`` entry of the reward-shaping baseline with the paper's margin and penalty
    """
    from sb3_safety_layer.shaping import PAPER_SHAPING

    margin, penalty = PAPER_SHAPING[env_id]
    return [{"sb3_safety_layer.shaping.RewardShapingWrapper": {"margin": margin, "penalty": penalty}}]


def safety_layer_env_wrapper(env_id: str, constraint_observation: bool = False) -> list[dict[str, dict[str, Any]] | str]:
    """
    :param env_id: the env id
    :param constraint_observation: also append ``c(s)`` to the observation (``ConstraintObservationWrapper``), for a
        policy whose actor ends in the layer
    :return: the ``env_wrapper`` entry of the safety layer: exact QP, margin 0, pre-trained on first use and cached
        (``safety_model: auto``) with seed 0 and the env's ``PRETRAIN_DEFAULTS`` (which ``auto`` applies)
    """
    kwargs = dict(safety_model="auto", mode="qp", margin=0.0, pretrain_kwargs={"seed": 0})
    entries: list[dict[str, dict[str, Any]] | str] = [{"sb3_safety_layer.wrapper.SafetyLayerWrapper": kwargs}]
    if constraint_observation:
        entries.append("sb3_safety_layer.last_layer.ConstraintObservationWrapper")
    return entries


def last_layer_hyperparams(algo: str) -> dict[str, dict[str, Any]]:
    """
    :param algo: ``ddpg`` or ``td3``
    :return: the zoo hyper-parameters of every paper env with the layer as the actor's last layer
        (``training.DEFAULT_LEARNING``, ``DEFAULT_ACTOR_PENALTY``), for ``zoo_configs/<algo>_safety_layer_last.py``
    """
    return {
        env_id: {
            **paper_ddpg_hyperparams(env_id, algo, learning=DEFAULT_LEARNING, actor_penalty=DEFAULT_ACTOR_PENALTY),
            "env_wrapper": safety_layer_env_wrapper(env_id, constraint_observation=True),
        }
        for env_id in PAPER_ZOO_ENVS
    }


def _import_zoo() -> Any:
    try:
        return importlib.import_module("rl_zoo3.utils")
    except ImportError as error:
        raise ImportError(f"this command needs RL Zoo: pip install 'sb3-safety-layer[zoo]' ({error})") from error


def _read_args(params_path: Path) -> dict[str, Any]:
    """
    :param params_path: the ``<exp>/<env>`` folder of a zoo run
    :return: the run's command-line arguments (``args.yml``), or an empty dict
    """
    path = params_path / "args.yml"
    if not path.is_file():
        return {}
    import yaml  # PyYAML comes with RL Zoo, whose runs this reads

    with open(path) as file:
        return dict(yaml.load(file, Loader=yaml.UnsafeLoader) or {})  # the zoo writes OrderedDicts (python/object tags)


def _env_name(env_id: str) -> str:
    """:return: the zoo's folder name of an env id (``ALE/Pong-v5`` -> ``ALE-Pong-v5``)"""
    try:
        from huggingface_sb3 import EnvironmentName
    except ImportError:  # plot-zoo reads CSV files: it does not need the zoo
        return env_id.replace("/", "-")
    return EnvironmentName(env_id)


def load_zoo_agent(
    folder: str | Path,
    algo: str,
    env_id: str,
    exp_id: int = 0,
    load_best: bool = False,
    seed: int = 0,
    gym_packages: tuple[str, ...] | list[str] = (),
    env_kwargs: dict[str, Any] | None = None,
) -> tuple[BaseAlgorithm, VecEnv, Path]:
    """
    Load an agent trained by ``rl_zoo3.train`` and its test env, as ``rl_zoo3.enjoy`` does: the saved
    ``env_wrapper`` (reward shaping, the safety layer), ``VecNormalize`` statistics and frame stacking included.
    The run's own ``--gym-packages`` (from ``args.yml``) are imported first.

    :param folder: the zoo's log folder (``-f`` of ``rl_zoo3.train``)
    :param algo: the algorithm, e.g. ``ddpg``
    :param env_id: the env id
    :param exp_id: the experiment id: 0 for the latest, -1 for no experiment folder
    :param load_best: load ``best_model.zip`` instead of the final model
    :param seed: seed of the test env
    :param gym_packages: modules to import besides those of ``args.yml``
    :param env_kwargs: keyword arguments of the env, over those of the run (e.g. ``render_mode``)
    :return: the agent, its single-env ``VecEnv``, and the experiment folder
    """
    utils = _import_zoo()
    from huggingface_sb3 import EnvironmentName

    if algo not in utils.ALGOS:
        raise ValueError(f"unknown algo {algo!r}, RL Zoo knows {sorted(utils.ALGOS)}")
    env_name = EnvironmentName(env_id)
    try:
        _, model_path, log_path = utils.get_model_path(exp_id, str(folder), algo, env_name, load_best)
    except AssertionError as error:  # the zoo asserts that the experiment folder exists
        raise FileNotFoundError(str(error)) from None
    params_path = Path(log_path) / env_name
    args = _read_args(params_path)
    for module in [*(args.get("gym_packages") or []), *gym_packages]:
        importlib.import_module(module)
    hyperparams, stats_path = utils.get_saved_hyperparams(str(params_path), test_mode=True)
    kwargs = dict(hyperparams.pop("env_kwargs", None) or {})
    kwargs.update(args.get("env_kwargs") or {})
    kwargs.update(env_kwargs or {})
    env = utils.create_test_env(
        env_name.gym_id, stats_path=stats_path, seed=seed, should_render=False, hyperparams=hyperparams, env_kwargs=kwargs
    )
    algo_class = utils.ALGOS[algo]
    load_kwargs: dict[str, Any] = {"seed": seed}
    if issubclass(algo_class, OffPolicyAlgorithm):
        load_kwargs.update(buffer_size=1, optimize_memory_usage=False)  # no memory needed to act
    # As rl_zoo3.enjoy: schedules saved under another Python version may not load, and are not needed to act
    custom_objects = {"learning_rate": 0.0, "lr_schedule": lambda _: 0.0, "clip_range": lambda _: 0.0}
    model = algo_class.load(model_path, custom_objects=custom_objects, device="cpu", **load_kwargs)
    return model, env, Path(log_path)


def record_frames(
    model: BaseAlgorithm, env: VecEnv, n_steps: int, deterministic: bool = True
) -> tuple[list[np.ndarray], dict[str, int]]:
    """
    Run the agent and keep every rendered frame (the first after ``reset``, then one per step).

    :param model: the agent
    :param env: its env, made with ``render_mode="rgb_array"``
    :param n_steps: number of steps
    :param deterministic: act deterministically
    :return: the frames, and the counts ``episodes`` (finished) and ``violating_steps`` (steps that left the feasible
        region)
    """
    if n_steps < 1:
        raise ValueError(f"n_steps must be >= 1, got {n_steps}")
    obs = env.reset()
    frames = [_frame(env)]
    counts = {"episodes": 0, "violating_steps": 0}
    for _ in range(n_steps):
        action, _ = model.predict(obs, deterministic=deterministic)  # type: ignore[arg-type]
        obs, _, dones, infos = env.step(action)
        frames.append(_frame(env))
        counts["episodes"] += int(dones.sum())
        counts["violating_steps"] += sum(bool(info.get(CONSTRAINT_VIOLATION, False)) for info in infos)
    return frames, counts


def _frame(env: VecEnv) -> np.ndarray:
    frame = env.render()
    if frame is None:
        raise ValueError(f"the env rendered nothing; it must support render_mode='rgb_array', it has {env.render_mode!r}")
    return np.asarray(frame, dtype=np.uint8)


def write_animation(frames: list[np.ndarray], path: str | Path, fps: float = 10.0) -> Path:
    """
    Write frames as an animated GIF (Pillow) or an mp4 (``imageio-ffmpeg``, which ships its encoder).

    :param frames: ``(H, W, 3)`` uint8 images, all of one size
    :param path: the file to write, ending in ``.gif`` or ``.mp4``
    :param fps: frames per second
    :return: the path
    """
    path = Path(path)
    if path.suffix.lower() not in VIDEO_SUFFIXES:
        raise ValueError(f"expected an output file ending in one of {VIDEO_SUFFIXES}, got {str(path)!r}")
    if not frames or fps <= 0:
        raise ValueError(f"expected at least one frame and fps > 0, got {len(frames)} frames and fps={fps}")
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() == ".gif":
        from PIL import Image

        images = [Image.fromarray(frame) for frame in frames]
        images[0].save(path, save_all=True, append_images=images[1:], duration=round(1000 / fps), loop=0)
    else:
        try:
            import imageio_ffmpeg
        except ImportError as error:
            raise ImportError("mp4 output needs imageio-ffmpeg (pip install imageio-ffmpeg), .gif only Pillow") from error
        height, width = frames[0].shape[:2]
        writer = imageio_ffmpeg.write_frames(str(path), (width, height), fps=fps, macro_block_size=2)
        writer.send(None)
        for frame in frames:
            writer.send(np.ascontiguousarray(frame))
        writer.close()
    return path


def video(args: argparse.Namespace) -> int:
    """Record a trained zoo agent to a GIF or mp4."""
    render = {"render_mode": "rgb_array"}
    model, env, log_path = load_zoo_agent(
        args.folder, args.algo, args.env, args.exp_id, args.load_best, args.seed, args.gym_packages, render
    )
    try:
        frames, counts = record_frames(model, env, args.n_steps, deterministic=not args.stochastic)
        env_fps: Any = env.metadata.get("render_fps")
        fps = float(args.fps or env_fps or 10)
    finally:
        env.close()
    name = "best-model" if args.load_best else "final-model"
    output = args.output or log_path / "videos" / f"{name}-{args.algo}-{args.env}.gif"
    write_animation(frames, output, fps)
    print(
        f"{len(frames)} frames, {counts['episodes']} finished episodes, {counts['violating_steps']} violating steps: {output}"
    )
    return 0


@dataclass
class ZooExperiment:
    """The training episodes of one zoo run, read from its ``*.monitor.csv`` files."""

    name: str
    seed: int | None
    episodes: dict[str, np.ndarray]  # the monitor columns (results.read_monitor), in the order the episodes ended

    @property
    def returns(self) -> np.ndarray:
        """The episode returns."""
        return self.episodes["r"]

    @property
    def violations(self) -> int:
        """The number of episodes that left the feasible region."""
        return violating_episodes(self.episodes)

    @property
    def label(self) -> str:
        """The legend entry: ``<env>_<id>`` and the seed."""
        return self.name if self.seed is None else f"{self.name} (seed {self.seed})"


def zoo_experiment_folders(folder: str | Path, algo: str, env_id: str, exp_ids: list[int] | None = None) -> list[Path]:
    """
    :param folder: the zoo's log folder
    :param algo: the algorithm
    :param env_id: the env id
    :param exp_ids: keep only these experiment ids (default: all)
    :return: the experiment folders ``<folder>/<algo>/<env>_<id>[_<uuid>]``, by id
    """
    env_name = _env_name(env_id)
    pattern = re.compile(rf"{re.escape(env_name)}_(\d+)(_.+)?")
    found: list[tuple[int, Path]] = []
    root = Path(folder) / algo
    for path in root.iterdir() if root.is_dir() else []:
        match = pattern.fullmatch(path.name)
        if path.is_dir() and match and (exp_ids is None or int(match.group(1)) in exp_ids):
            found.append((int(match.group(1)), path))
    if not found:
        selection = "" if exp_ids is None else f" with ids {exp_ids}"
        raise FileNotFoundError(f"no RL Zoo experiment {env_name}_<id>{selection} in {root}")
    return [path for _, path in sorted(found)]


def read_zoo_experiment(path: str | Path) -> ZooExperiment:
    """
    :param path: an experiment folder; its ``*.monitor.csv`` files (one per env) are merged in order of episode end
    :return: its training episodes
    """
    path = Path(path)
    files = sorted(path.glob("*monitor.csv"))
    if not files:
        raise FileNotFoundError(f"no *.monitor.csv in {path}")
    seed = None
    for params in path.glob("*/args.yml"):
        seed = _read_args(params.parent).get("seed")
    return ZooExperiment(path.name, seed, read_monitors(files))


def plot_zoo(
    folder: str | Path,
    algo: str,
    env_id: str,
    output: str | Path | None = None,
    exp_ids: list[int] | None = None,
    against: str = "episode",
) -> tuple[Path, list[ZooExperiment], list[Path]]:
    """
    Plot return and cumulative constraint violations against training episodes (or cumulative cost against training
    steps), one line per finished experiment (seed), like Fig. 3-4 of Dalal et al. 2018
    (:func:`sb3_safety_layer.results.plot_learning_curves`). Experiments without a saved agent (``<exp>/<env>.zip``,
    which the zoo writes when training ends or is interrupted with Ctrl-C: the run is still going, or was killed)
    are skipped.

    :param folder: the zoo's log folder
    :param algo: the algorithm
    :param env_id: the env id
    :param output: the PNG to write (default: ``<folder>/<algo>_<env>_safety.png``)
    :param exp_ids: plot only these experiment ids (default: all)
    :param against: one of :data:`sb3_safety_layer.results.AXES`
    :return: the figure's path, the experiments plotted and the folders skipped
    """
    if importlib.util.find_spec("matplotlib") is None:
        raise ImportError("plot-zoo needs matplotlib: pip install 'sb3-safety-layer[plots]'")
    folders = zoo_experiment_folders(folder, algo, env_id, exp_ids)
    finished = [path for path in folders if (path / f"{_env_name(env_id)}.zip").is_file()]
    if not finished:
        raise FileNotFoundError(f"no finished RL Zoo experiment (with a saved agent) among {[str(p) for p in folders]}")
    experiments = [read_zoo_experiment(path) for path in finished]
    output = Path(output) if output is not None else Path(folder) / f"{algo}_{env_id.replace('/', '-')}_safety.png"
    by_experiment = {experiment.label: [experiment.episodes] for experiment in experiments}
    figure = plot_learning_curves(f"{algo.upper()} on {env_id}", by_experiment, PAPER_PLATEAU.get(env_id), against)
    output.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(output, dpi=100)
    return output, experiments, [path for path in folders if path not in finished]


def plot_zoo_command(args: argparse.Namespace) -> int:
    """Plot the cost and violations of zoo runs and print one line per run."""
    output, experiments, skipped = plot_zoo(args.folder, args.algo, args.env, args.output, args.exp_ids, args.against)
    for experiment in experiments:
        print(
            f"{experiment.label}: {len(experiment.returns)} episodes, {experiment.violations} violations, "
            f"mean return (last {FINAL_EPISODES}) {final_return(experiment.returns):.1f}"
        )
    for path in skipped:
        print(f"{path.name}: skipped, no saved agent ({_env_name(args.env)}.zip)")
    print(f"plot: {output}")
    return 0


def _add_run_flags(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--algo", required=True, help="algorithm of the run, e.g. ddpg")
    parser.add_argument("--env", required=True, help="env id of the run, e.g. Ball1D-v0")
    parser.add_argument("-f", "--folder", default="logs", help="RL Zoo log folder (-f of rl_zoo3.train)")


def add_video_flags(sub: argparse.ArgumentParser) -> None:
    """
    The flags of ``python -m sb3_safety_layer video``.

    :param sub: the command's parser
    """
    _add_run_flags(sub)
    sub.add_argument("--exp-id", type=int, default=0, help="experiment id (0: the latest; -1: no exp folder)")
    sub.add_argument("-n", "--n-steps", type=int, default=300, help="steps to record")
    sub.add_argument("-o", "--output", default=None, help="file to write, .gif or .mp4 (default: <exp>/videos/*.gif)")
    sub.add_argument("--fps", type=float, default=None, help="frames per second (default: the env's render_fps)")
    sub.add_argument("--seed", type=int, default=0, help="seed of the env")
    sub.add_argument("--stochastic", action="store_true", help="sample actions instead of acting deterministically")
    sub.add_argument("--load-best", action="store_true", help="load best_model.zip instead of the final model")
    sub.add_argument(
        "--gym-packages", nargs="+", default=[], help="modules to import besides the run's own --gym-packages (args.yml)"
    )
    sub.set_defaults(run=video)


def add_plot_zoo_flags(sub: argparse.ArgumentParser) -> None:
    """
    The flags of ``python -m sb3_safety_layer plot-zoo``.

    :param sub: the command's parser
    """
    _add_run_flags(sub)
    sub.add_argument("--exp-ids", type=int, nargs="+", default=None, help="experiment ids to plot (default: all)")
    sub.add_argument("-o", "--output", default=None, help="PNG to write (default: <folder>/<algo>_<env>_safety.png)")
    sub.add_argument("--against", default=AXES[0], choices=AXES, help="x axis: episodes (violating episodes), or steps (cost)")
    sub.set_defaults(run=plot_zoo_command)


__all__ = [
    "ZooExperiment",
    "add_plot_zoo_flags",
    "add_video_flags",
    "load_zoo_agent",
    "plot_zoo",
    "read_zoo_experiment",
    "record_frames",
    "write_animation",
    "zoo_experiment_folders",
]
