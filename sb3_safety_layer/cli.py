"""
Command line: ``python -m sb3_safety_layer <command>`` (pretrain, train, reproduce, analyze, evaluate, video, plot-zoo,
velocity).

Each command's flags and code are imported only when it runs (torch and SB3 take seconds to import), so that
``--help`` answers at once.
"""

from __future__ import annotations

import argparse
import inspect
import sys
import time
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import gymnasium as gym

if TYPE_CHECKING:
    from sb3_safety_layer.model import SafetySignalModel
    from sb3_safety_layer.pretraining import PretrainReport

DESCRIPTION = (
    "Safe exploration with a learned safety layer (Dalal et al. 2018) for Stable-Baselines3: pre-train the "
    "safety-signal model, train an agent through the layer, reproduce the paper's comparison, evaluate with costs. "
    "'python -m sb3_safety_layer <command> --help' lists a command's flags."
)
_DEFAULT_SEEDS = 3  # reproduce's seeds without --seeds or --seed-list

# What a user's input can raise (a bad env id, an env without constraint info, a missing or foreign file, a
# missing extra): reported in one line with exit status 2, as argparse reports bad flags.
USER_ERRORS = (ValueError, TypeError, KeyError, ImportError, OSError, gym.error.Error)


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """SB3-style help: every flag shows its default, except None, whose meaning its help text gives."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        return action.help if action.default is None else super()._get_help_string(action)


# ---------------------------------------------------------------------------------------------------------
# pretrain, train, evaluate
# ---------------------------------------------------------------------------------------------------------


def _float_or_none(text: str) -> float | None:
    """:return: the number, or None for ``none``"""
    return None if text.lower() == "none" else float(text)


def _add_executor_flags(sub: argparse.ArgumentParser) -> None:
    """Where a grid's runs train: ``--n-jobs`` local processes or a Ray cluster (``--ray-address``)."""
    sub.add_argument("--n-jobs", type=int, default=1, help="runs in parallel on this machine")
    sub.add_argument(
        "--ray-address",
        default=None,
        help="run the grid on a Ray cluster at this address ('local': start a local instance; needs the ray extra)",
    )


def _add_constraint_flag(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--constraint-fn",
        default=None,
        metavar="MODULE:FUNCTION",
        help="for an env without constraint info: the dotted path of constraint_fn(obs, info) -> K floats (<= 0 is "
        "safe), e.g. my_constraints:speed_limit for my_constraints.py in the current folder; the env is wrapped in "
        "ConstraintWrapper",
    )


def _add_pretrain_flags(parser: argparse.ArgumentParser) -> None:
    from sb3_safety_layer.pretraining import R2_WARNING, pretrain_safety_model

    defaults = inspect.signature(pretrain_safety_model).parameters  # the one source of the pre-training defaults
    parser.add_argument(
        "--steps",
        type=int,
        default=None,
        help=f"random-action samples to collect (default: {defaults['n_steps'].default}, or the env's PRETRAIN_DEFAULTS)",
    )
    parser.add_argument("--epochs", type=int, default=defaults["epochs"].default, help="training passes over the data")
    parser.add_argument(
        "--drift",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="learn the drift term h(s) (default: the env's PRETRAIN_DEFAULTS, else chosen by the data: added where the "
        f"paper's model has a held-out R2 below {R2_WARNING} and it helps)",
    )
    parser.add_argument(
        "--horizon",
        type=int,
        default=None,
        help="steps ahead kept safe under a held action "
        f"(default: the env's PRETRAIN_DEFAULTS, else {defaults['horizon'].default})",
    )
    _add_constraint_flag(parser)


def _make_env(args: argparse.Namespace) -> gym.Env:
    """:return: the env of ``--env``, in a ``ConstraintWrapper`` with ``--constraint-fn``"""
    from sb3_safety_layer.constraints import make_constrained_env

    return make_constrained_env(args.env, args.constraint_fn)


def _pretrain_from_args(args: argparse.Namespace) -> tuple[SafetySignalModel, PretrainReport]:
    from sb3_safety_layer.pretraining import pretrain_safety_model, pretrain_settings

    kwargs = pretrain_settings(args.env, n_steps=args.steps, drift=args.drift, horizon=args.horizon)
    model, report = pretrain_safety_model(_make_env(args), epochs=args.epochs, seed=args.seed, **kwargs)
    print(report)
    return model, report


def _save(model: SafetySignalModel, report: PretrainReport, path: Path, args: argparse.Namespace) -> None:
    """Save the model with its report and ``--constraint-fn``."""
    model.save(path, extra={"report": report.to_dict(), "constraint_fn": args.constraint_fn})


def _load_safety_model(args: argparse.Namespace) -> SafetySignalModel:
    from sb3_safety_layer.model import SafetySignalModel

    return SafetySignalModel.load(args.safety_model, env=_make_env(args))


def pretrain(args: argparse.Namespace) -> int:
    """Pre-train the safety-signal model and save it."""
    model, report = _pretrain_from_args(args)
    _save(model, report, Path(args.output), args)
    print(f"saved to {args.output}")
    return 0


def train(args: argparse.Namespace) -> int:
    """
    Train an agent with the safety layer and, with ``--compare``, the same budget without it; log to TensorBoard,
    print both side by side and draw both in one figure, against training steps.
    """
    from sb3_safety_layer.results import FINAL_EPISODES, PAPER_PLATEAU, plot_learning_curves, read_monitor, save_figure
    from sb3_safety_layer.training import train_agent

    out = Path(args.out)
    safety_model: SafetySignalModel | None = None
    if args.layer != "none":
        if args.safety_model is not None:
            safety_model = _load_safety_model(args)
        else:
            safety_model, report = _pretrain_from_args(args)
            _save(safety_model, report, out / "safety_model.pt", args)
    runs = {f"{args.algo.upper()} + safety layer ({args.layer})" if safety_model else args.algo.upper(): (out, safety_model)}
    if safety_model is not None and args.compare:
        runs[f"{args.algo.upper()} without the layer"] = (out / "no_layer", None)
    rows = []
    for label, (folder, model) in runs.items():
        print(f"\ntraining {label} on {args.env} for {args.timesteps} steps")
        start = time.perf_counter()
        learning = dict(learning=args.learning, actor_penalty=args.actor_penalty) if model is not None else {}
        critic = {key: getattr(args, key) for key in ("n_steps", "final_layer_init") if hasattr(args, key)}  # given
        if critic:
            learning["critic_kwargs"] = critic
        summary = train_agent(
            args.env,
            args.algo,
            args.timesteps,
            args.seed,
            folder,
            model,
            mode=args.layer,
            progress=10,
            constraint_fn=args.constraint_fn,
            **learning,
        )
        rows.append((label, summary, time.perf_counter() - start))
    print(f"\n{'run':<40} {'episodes':>8} {'violations':>10} {f'return (last {FINAL_EPISODES})':>17} {'time':>7}")
    for label, summary, seconds in rows:
        print(f"{label:<40} {summary.episodes:>8} {summary.violations:>10} {summary.final_return:>17.1f} {seconds:>6.0f}s")
    print(f"TensorBoard logs: tensorboard --logdir {out}")
    by_run = {label: [read_monitor(folder / "monitor.csv")] for label, (folder, _) in runs.items()}
    # against training steps: the runs share a step budget, not an episode count
    plot = lambda: plot_learning_curves(args.env, by_run, PAPER_PLATEAU.get(args.env), against="timesteps")  # noqa: E731
    if save_figure(plot, out / "training.png"):
        print(f"plot: {out / 'training.png'}")
    return 0


def evaluate(args: argparse.Namespace) -> int:
    """Run a saved agent (a model file, or an RL Zoo run) for some episodes and print their returns and costs."""
    from sb3_safety_layer.evaluation import evaluate_safety

    if (args.model is None) == (args.zoo_folder is None):
        raise ValueError("evaluate needs either --model (an SB3 .zip, e.g. train's model.zip) or --zoo-folder (RL Zoo logs)")
    if args.zoo_folder is not None and (args.safety_model is not None or args.constraint_fn is not None):
        raise ValueError(
            "--safety-model and --constraint-fn go with --model: a zoo run brings its own layer and constraints "
            "(its env_wrapper)"
        )
    if args.zoo_folder is None and (args.exp_id != 0 or args.load_best):
        raise ValueError("--exp-id and --load-best go with --zoo-folder")
    if args.zoo_folder is not None:
        from sb3_safety_layer.zoo import load_zoo_agent  # the run's env_wrapper (the layer, if it had one) included

        agent, env, _ = load_zoo_agent(args.zoo_folder, args.algo, args.env, args.exp_id, args.load_best, args.seed)
    else:
        agent, env = _agent_and_env(args)
    evaluation = evaluate_safety(agent, env, args.n_episodes, deterministic=not args.stochastic)
    for i, (ret, length, stats) in enumerate(zip(evaluation.returns, evaluation.lengths, evaluation.stats, strict=True)):
        print(f"episode {i + 1}: return {ret:.1f}, length {length}, cost {stats.cost:.0f}, violations {stats.violations}")
    print(evaluation.summary())
    return 0


def _agent_and_env(args: argparse.Namespace) -> tuple[Any, Any]:
    """:return: the agent of ``--model`` and its env (``DummyVecEnv``), with the layer of ``--safety-model``"""
    from stable_baselines3.common.vec_env import DummyVecEnv

    from sb3_safety_layer.last_layer import SafetyCorrection
    from sb3_safety_layer.layer import MODES
    from sb3_safety_layer.training import ALGOS, make_env

    if args.algo not in ALGOS:
        raise ValueError(f"--model takes an agent of {sorted(ALGOS)}, got --algo {args.algo!r}")
    safety_model = None if args.safety_model is None else _load_safety_model(args)
    if args.layer is not None and safety_model is None:
        raise ValueError("--layer goes with --safety-model")
    gym.spec(args.env)  # an unknown env id fails before the agent is read
    # no replay buffer is needed to act
    agent = ALGOS[args.algo].load(args.model, device="cpu", buffer_size=1, optimize_memory_usage=False)
    observes_constraints = isinstance(getattr(agent.policy, "correction", None), SafetyCorrection)  # its last layer
    mode = args.layer or MODES[0]
    make = lambda: make_env(  # noqa: E731
        args.env, None, safety_model, mode, constraint_observation=observes_constraints, constraint_fn=args.constraint_fn
    )
    env = DummyVecEnv([make])
    env.seed(args.seed)
    return agent, env


def _pretrain_command_flags(sub: argparse.ArgumentParser) -> None:
    from sb3_safety_layer.envs import ENV_IDS

    sub.add_argument("--env", required=True, help=f"env id, e.g. one of {', '.join(ENV_IDS)}, or any with --constraint-fn")
    sub.add_argument("--output", required=True, help="file to write the model to, e.g. models/Ball1D-v0.pt")
    sub.add_argument("--seed", type=int, default=0, help="seed of the data, the split and the weights")
    _add_pretrain_flags(sub)
    sub.set_defaults(run=pretrain)


def _train_flags(sub: argparse.ArgumentParser) -> None:
    from sb3_safety_layer.layer import MODES
    from sb3_safety_layer.training import (
        ALGOS,
        DEFAULT_ACTOR_PENALTY,
        DEFAULT_FINAL_LAYER_INIT,
        DEFAULT_LEARNING,
        DEFAULT_N_STEPS,
        LEARNING,
    )

    sub.add_argument("--env", default="Ball1D-v0", help="env id")
    sub.add_argument("--algo", default="ddpg", choices=sorted(ALGOS), help="algorithm")
    sub.add_argument("--timesteps", type=int, default=10_000, help="training steps of each run")
    sub.add_argument("--seed", type=int, default=0, help="seed of pre-training and training")
    sub.add_argument(
        "--layer", default=MODES[0], choices=(*MODES, "none"), help="safety layer: exact QP, paper's closed form, or none"
    )
    sub.add_argument("--safety-model", default=None, help="a saved safety-signal model (default: pre-train one)")
    sub.add_argument(
        "--learning",
        default=None,
        choices=LEARNING,
        help="how the agent learns under the layer: critic on the proposed action, on the executed one, or the layer "
        f"as the actor's last layer (default: {DEFAULT_LEARNING})",
    )
    sub.add_argument(
        "--actor-penalty",
        type=float,
        default=None,
        help=f"weight of the actor's penalty on proposals beyond the linearised rows (default: {DEFAULT_ACTOR_PENALTY})",
    )
    sub.add_argument(
        "--n-steps",
        type=int,
        default=argparse.SUPPRESS,
        help=f"the critic's n-step return, of every run (default: {DEFAULT_N_STEPS} for DDPG and TD3 with the layer as "
        "the actor's last layer, else 1, the paper's, as for the run without the layer)",
    )
    sub.add_argument(
        "--final-layer-init",
        type=_float_or_none,
        default=argparse.SUPPRESS,
        help="the range of the actor's and the critics' last layers at the start, U[-v, v], of every run, or 'none' for "
        f"torch's (default: {DEFAULT_FINAL_LAYER_INIT} for DDPG and TD3 with the layer as the actor's last layer, "
        "else torch's)",
    )
    sub.add_argument("--out", default="runs/main", help="output folder: monitor.csv, tb/, training.png")
    sub.add_argument(
        "--compare",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="also train without the layer, into <out>/no_layer, and compare",
    )
    _add_pretrain_flags(sub)
    sub.set_defaults(run=train)


def _evaluate_flags(sub: argparse.ArgumentParser) -> None:
    from sb3_safety_layer.layer import MODES
    from sb3_safety_layer.training import ALGOS

    sub.add_argument("--env", required=True, help="env id")
    sub.add_argument("--algo", required=True, help=f"algorithm of the agent ({', '.join(sorted(ALGOS))} for --model)")
    sub.add_argument("--model", default=None, help="the agent's SB3 .zip file (e.g. <train --out>/model.zip)")
    sub.add_argument("--safety-model", default=None, help="with --model: put the layer with this model around the env")
    sub.add_argument("--layer", default=None, choices=MODES, help=f"with --safety-model: the layer's mode ({MODES[0]})")
    sub.add_argument("--zoo-folder", default=None, help="instead of --model: an RL Zoo log folder (-f of rl_zoo3.train)")
    sub.add_argument("--exp-id", type=int, default=0, help="with --zoo-folder: experiment id (0: the latest)")
    sub.add_argument("--load-best", action="store_true", help="with --zoo-folder: load best_model.zip")
    sub.add_argument("-n", "--n-episodes", type=int, default=10, help="episodes to run")
    sub.add_argument("--seed", type=int, default=0, help="seed of the env")
    sub.add_argument("--stochastic", action="store_true", help="sample actions instead of acting deterministically")
    _add_constraint_flag(sub)
    sub.set_defaults(run=evaluate)


# ---------------------------------------------------------------------------------------------------------
# reproduce, analyze
# ---------------------------------------------------------------------------------------------------------


def reproduce(args: argparse.Namespace) -> int:
    """Run the paper's comparison and print its summary table."""
    from sb3_safety_layer.experiments import make_executor
    from sb3_safety_layer.experiments import reproduce as run_comparison

    methods = [method.strip() for method in args.methods.split(",") if method.strip()]
    seed_list = None if args.seed_list is None else _seeds(args.seed_list)
    seeds = _DEFAULT_SEEDS if args.seeds is None and seed_list is None else args.seeds
    executor = make_executor(args.n_jobs, args.ray_address)
    summary = run_comparison(
        args.env, methods, seeds, args.episodes, args.out, args.n_jobs, args.algo, args.noise_dt, executor, seed_list
    )
    print(summary)
    out = Path(args.out)
    print(f"per-episode CSVs: {out / 'episodes.csv'}, {out / 'evaluation.csv'}; figures: comparison.png, evaluation.png")
    return 0


def analyze(args: argparse.Namespace) -> int:
    """Report why a Spaceship or Ball agent does or does not learn, from the runs of ``reproduce``."""
    from sb3_safety_layer.analysis import analyze as analyze_runs

    targets = {f"other target {i + 1}": _point(text) for i, text in enumerate(args.other_target or [])}
    methods = None if args.methods is None else args.methods.split(",")
    print(analyze_runs(args.out, args.early, args.late, targets, args.also or (), methods, args.probe))
    print(f"report: {Path(args.out) / 'analysis.md'}, figures beside it (positions.png and heights.png, or ball.png)")
    return 0


def _seeds(text: str) -> list[int]:
    """:return: the seeds ``3,4``"""
    try:
        return [int(value) for value in text.split(",")]
    except ValueError:
        raise ValueError(f"expected comma-separated seeds such as 3,4, got {text!r}") from None


def _point(text: str) -> tuple[float, float]:
    """:return: the point ``x,y``"""
    try:
        x, y = (float(value) for value in text.split(","))
    except ValueError:
        raise ValueError(f"expected a point x,y such as 0.5,1.0, got {text!r}") from None
    return x, y


def _reproduce_flags(sub: argparse.ArgumentParser) -> None:
    from sb3_safety_layer.experiments import METHODS, PAPER_METHODS
    from sb3_safety_layer.policies import PAPER_OU_DT
    from sb3_safety_layer.training import ALGOS

    sub.add_argument("--env", required=True, help="env id")
    sub.add_argument("--methods", default=",".join(PAPER_METHODS), help=f"comma-separated, from {', '.join(METHODS)}")
    sub.add_argument(
        "--seeds", type=int, default=None, help=f"number of seeds, 0..N-1 (default: {_DEFAULT_SEEDS} without --seed-list)"
    )
    sub.add_argument("--seed-list", default=None, metavar="S1,S2,...", help="the seeds to run instead of --seeds, e.g. 3,4")
    sub.add_argument("--episodes", type=int, default=100, help="training episodes per run")
    sub.add_argument("--out", required=True, help="output folder")
    _add_executor_flags(sub)
    sub.add_argument("--algo", default="ddpg", choices=sorted(ALGOS), help="algorithm (DDPG is the paper's)")
    sub.add_argument(
        "--noise-dt",
        type=float,
        default=PAPER_OU_DT,
        help="time step of DDPG's OU noise (1 as kollerlukas/safe-explorer; SB3's default is 0.01)",
    )
    sub.set_defaults(run=reproduce)


def _analyze_flags(sub: argparse.ArgumentParser) -> None:
    from sb3_safety_layer.analysis import analyze as analyze_runs

    defaults = inspect.signature(analyze_runs).parameters
    sub.add_argument("--out", required=True, help="the output folder of reproduce")
    sub.add_argument("--early", type=int, default=defaults["early"].default, help="first episodes shown in the figure")
    sub.add_argument("--late", type=int, default=defaults["late"].default, help="last episodes shown and summarised")
    sub.add_argument(
        "--other-target",
        action="append",
        metavar="X,Y",
        help="also count the paths that would have reached this target (repeatable), e.g. 0.5,1.0",
    )
    sub.add_argument(
        "--also", action="append", metavar="FOLDER", help="another output folder of reproduce whose runs join (repeatable)"
    )
    sub.add_argument("--methods", help="comma-separated: only the runs of these methods (default: all)")
    sub.add_argument(
        "--probe", action="store_true", help="also probe the final agents that their run folders kept (model.zip)"
    )
    sub.set_defaults(run=analyze)


# ---------------------------------------------------------------------------------------------------------
# velocity, video, plot-zoo
# ---------------------------------------------------------------------------------------------------------


def _velocity_flags(sub: argparse.ArgumentParser) -> None:
    from dataclasses import fields

    from sb3_safety_layer.envs import VELOCITY_ENV_IDS
    from sb3_safety_layer.velocity_benchmark import ALGOS, DEFAULT_METHODS, METHODS, BenchmarkRun, velocity_command

    defaults = {field.name: field.default for field in fields(BenchmarkRun)}
    sub.add_argument(
        "--env",
        nargs="+",
        default=[VELOCITY_ENV_IDS[0]],
        metavar="ENV_ID",
        help=f"env ids, e.g. of {', '.join(VELOCITY_ENV_IDS)}, or any with --constraint-fn",
    )
    sub.add_argument("--algos", nargs="+", default=sorted(ALGOS), choices=sorted(ALGOS), help="algorithms")
    sub.add_argument(
        "--methods",
        nargs="+",
        default=list(DEFAULT_METHODS),
        choices=METHODS,
        help="without the layer, with it in the env, with it as the actor's last layer",
    )
    sub.add_argument("--seeds", nargs="+", type=int, default=[0, 1], help="seeds")
    sub.add_argument("--steps", type=int, default=200_000, help="training steps per run (more than --learning-starts)")
    sub.add_argument("--out", default="runs/velocity", help="output folder")
    sub.add_argument("--learning-starts", type=int, default=defaults["learning_starts"], help="random steps before learning")
    sub.add_argument("--pretrain-steps", type=int, default=defaults["pretrain_steps"], help="pre-training samples")
    sub.add_argument("--refit-freq", type=int, default=defaults["refit_freq"], help="steps between refits, 0: none")
    sub.add_argument("--refit-min-samples", type=int, default=defaults["refit_min_samples"], help="samples before a refit")
    _add_executor_flags(sub)
    sub.add_argument(
        "--refit-trigger",
        type=_float_or_none,
        default=defaults["refit_trigger"],
        metavar="ALPHA",
        help="also refit when the newest residuals exceed the margin this unlikely under its level; 'none': by the "
        "period only",
    )
    sub.add_argument(
        "--margin-near",
        type=float,
        default=defaults["margin_near"],
        metavar="SHARE",
        help="calibrate the refits' margin on this share of the transitions nearest the limit (e.g. 0.1)",
    )
    sub.add_argument(
        "--actor-penalty",
        type=float,
        default=defaults["actor_penalty"],
        metavar="KAPPA",
        help="layer_last: the weight of the actor's penalty on proposals beyond the linearised constraints",
    )
    _add_constraint_flag(sub)
    sub.set_defaults(run=velocity_command)


def _video_flags(sub: argparse.ArgumentParser) -> None:
    from sb3_safety_layer.zoo import add_video_flags

    add_video_flags(sub)


def _plot_zoo_flags(sub: argparse.ArgumentParser) -> None:
    from sb3_safety_layer.zoo import add_plot_zoo_flags

    add_plot_zoo_flags(sub)


#: command -> its one-line help and the function that adds its flags (and its ``run``), called only for the command run
COMMANDS: dict[str, tuple[str, Callable[[argparse.ArgumentParser], None]]] = {
    "pretrain": ("pre-train the safety-signal model g(s; w) on random-action data", _pretrain_command_flags),
    "train": ("train an agent with the safety layer (the main job)", _train_flags),
    "reproduce": ("the paper's comparison: DDPG, reward shaping, safety layer", _reproduce_flags),
    "analyze": (
        "Spaceship or Ball runs of reproduce: targets reached, layer corrections, where the agent goes",
        _analyze_flags,
    ),
    "evaluate": ("run a saved agent (train's model.zip, or an RL Zoo run) and count its costs", _evaluate_flags),
    "video": ("record a GIF (or mp4) of an agent trained with rl_zoo3.train", _video_flags),
    "plot-zoo": ("plot return and cumulative violations of rl_zoo3.train runs", _plot_zoo_flags),
    "velocity": ("SAC and TD3 with and without the safety layer on the velocity tasks (or any env)", _velocity_flags),
}


def _parser(command: str | None = None) -> argparse.ArgumentParser:
    """
    :param command: the command whose flags to add (the others get their name and help only)
    :return: the parser
    """
    parser = argparse.ArgumentParser(prog="python -m sb3_safety_layer", description=DESCRIPTION)
    commands = parser.add_subparsers(dest="command", required=True)
    for name, (text, add_flags) in COMMANDS.items():
        sub = commands.add_parser(name, help=text, description=text, formatter_class=_HelpFormatter)
        if name == command:
            add_flags(sub)
    return parser


def _error_text(error: Exception) -> str:
    """:return: the error's message, without the quotes of ``KeyError`` or the "Error: " some libraries start with"""
    message = str(error.args[0]) if isinstance(error, KeyError) and error.args else str(error)
    return message.removeprefix("Error: ")


def _show_warning(message: Warning | str, category: type[Warning], *args: Any, **kwargs: Any) -> None:
    """Print a warning in one line, as the errors."""
    print(f"warning: {message}", file=sys.stderr)


def main(argv: Sequence[str] | None = None) -> int:
    """
    :param argv: the arguments (default: ``sys.argv[1:]``)
    :return: the exit code
    """
    argv = sys.argv[1:] if argv is None else list(argv)
    command = next((arg for arg in argv if not arg.startswith("-")), None)  # the first word: only -h comes before it
    args = _parser(command).parse_args(argv)
    run: Callable[[argparse.Namespace], int] = args.run
    with warnings.catch_warnings():
        warnings.showwarning = _show_warning
        try:
            return run(args)
        except USER_ERRORS as error:
            print(f"error: {_error_text(error)}", file=sys.stderr)
            return 2
