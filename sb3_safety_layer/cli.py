"""
Command line: ``python -m sb3_safety_layer <command>`` (pretrain, train, evaluate, reproduce, analyze, velocity, video,
plot-zoo).
"""

from __future__ import annotations

import argparse
import inspect
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import gymnasium as gym
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_safety_layer.analysis import analyze as analyze_runs
from sb3_safety_layer.benchmark import add_benchmark_commands
from sb3_safety_layer.envs import ENV_IDS
from sb3_safety_layer.experiments import METHODS, PAPER_METHODS
from sb3_safety_layer.last_layer import SafetyCorrection
from sb3_safety_layer.model import SafetySignalModel
from sb3_safety_layer.policies import PAPER_OU_DT
from sb3_safety_layer.pretraining import pretrain_safety_model, pretrain_settings
from sb3_safety_layer.results import FINAL_EPISODES, PAPER_PLATEAU, plot_learning_curves, read_monitor, save_figure
from sb3_safety_layer.training import ALGOS, DEFAULT_ACTOR_PENALTY, DEFAULT_LEARNING, LEARNING, make_env, train_agent
from sb3_safety_layer.wrapper import MODES
from sb3_safety_layer.zoo import add_zoo_commands

_PRETRAIN = inspect.signature(pretrain_safety_model).parameters  # the one source of the pre-training defaults
_ANALYZE = inspect.signature(analyze_runs).parameters
_DEFAULT_SEEDS = 3  # reproduce's seeds without --seeds or --seed-list


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """SB3-style help: every flag shows its default, except None, whose meaning its help text gives."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        return action.help if action.default is None else super()._get_help_string(action)


# What a user's input can raise (a bad env id, an env without constraint info, a missing or foreign file, a
# missing extra): reported in one line with exit status 2, as argparse reports bad flags.
USER_ERRORS = (ValueError, TypeError, KeyError, ImportError, OSError, gym.error.Error)


def _add_pretrain_flags(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--steps",
        type=int,
        default=None,
        help=f"random-action samples to collect (default: {_PRETRAIN['n_steps'].default}, or the env's PRETRAIN_DEFAULTS)",
    )
    parser.add_argument("--epochs", type=int, default=_PRETRAIN["epochs"].default, help="training passes over the data")
    parser.add_argument(
        "--drift",
        action=argparse.BooleanOptionalAction,
        default=None,
        help=f"learn the drift term h(s) (default: the env's PRETRAIN_DEFAULTS, else {_PRETRAIN['drift'].default})",
    )
    parser.add_argument(
        "--horizon",
        type=int,
        default=None,
        help="steps ahead kept safe under a held action "
        f"(default: the env's PRETRAIN_DEFAULTS, else {_PRETRAIN['horizon'].default})",
    )


def _pretrain_from_args(args: argparse.Namespace) -> SafetySignalModel:
    kwargs = pretrain_settings(args.env, n_steps=args.steps, drift=args.drift, horizon=args.horizon)
    model, report = pretrain_safety_model(args.env, epochs=args.epochs, seed=args.seed, **kwargs)
    print(report)
    return model


def pretrain(args: argparse.Namespace) -> int:
    """Pre-train the safety-signal model and save it."""
    model = _pretrain_from_args(args)
    model.save(args.output)
    print(f"saved to {args.output}")
    return 0


def train(args: argparse.Namespace) -> int:
    """
    Train an agent with the safety layer and, with ``--compare``, the same budget without it; log to TensorBoard,
    print both side by side and draw both in one figure.
    """
    out = Path(args.out)
    safety_model: SafetySignalModel | None = None
    if args.layer != "none":
        if args.safety_model is not None:
            safety_model = SafetySignalModel.load(args.safety_model, env=gym.make(args.env))
        else:
            safety_model = _pretrain_from_args(args)
            safety_model.save(out / "safety_model.pt")
    runs = {f"{args.algo.upper()} + safety layer ({args.layer})" if safety_model else args.algo.upper(): (out, safety_model)}
    if safety_model is not None and args.compare:
        runs[f"{args.algo.upper()} without the layer"] = (out / "no_layer", None)
    rows = []
    for label, (folder, model) in runs.items():
        print(f"\ntraining {label} on {args.env} for {args.timesteps} steps")
        start = time.perf_counter()
        learning = dict(learning=args.learning, actor_penalty=args.actor_penalty) if model is not None else {}
        summary = train_agent(
            args.env, args.algo, args.timesteps, args.seed, folder, model, mode=args.layer, progress=10, **learning
        )
        rows.append((label, summary, time.perf_counter() - start))
    print(f"\n{'run':<40} {'episodes':>8} {'violations':>10} {f'return (last {FINAL_EPISODES})':>17} {'time':>7}")
    for label, summary, seconds in rows:
        print(f"{label:<40} {summary.episodes:>8} {summary.violations:>10} {summary.final_return:>17.1f} {seconds:>6.0f}s")
    print(f"TensorBoard logs: tensorboard --logdir {out}")
    by_run = {label: [read_monitor(folder / "monitor.csv")] for label, (folder, _) in runs.items()}
    if save_figure(lambda: plot_learning_curves(args.env, by_run, PAPER_PLATEAU.get(args.env)), out / "training.png"):
        print(f"plot: {out / 'training.png'}")
    return 0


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
    targets = {f"other target {i + 1}": _point(text) for i, text in enumerate(args.other_target or [])}
    print(analyze_runs(args.out, early=args.early, late=args.late, other_targets=targets))
    print(f"report: {Path(args.out) / 'analysis.md'}, figure beside it (positions.png: Spaceship, ball.png: Ball)")
    return 0


def evaluate(args: argparse.Namespace) -> int:
    """Run a saved agent (a model file, or an RL Zoo run) for some episodes and print their returns and costs."""
    from sb3_safety_layer.evaluation import evaluate_safety

    if (args.model is None) == (args.zoo_folder is None):
        raise ValueError("evaluate needs either --model (an SB3 .zip, e.g. train's model.zip) or --zoo-folder (RL Zoo logs)")
    if args.zoo_folder is not None and args.safety_model is not None:
        raise ValueError("--safety-model goes with --model: a zoo run brings its own layer (its env_wrapper)")
    if args.zoo_folder is None and (args.exp_id != 0 or args.load_best):
        raise ValueError("--exp-id and --load-best go with --zoo-folder")
    if args.zoo_folder is not None:
        from sb3_safety_layer.zoo import load_zoo_agent  # the run's env_wrapper (the layer, if it had one) included

        agent, env, _ = load_zoo_agent(args.zoo_folder, args.algo, args.env, args.exp_id, args.load_best, args.seed)
    else:
        if args.algo not in ALGOS:
            raise ValueError(f"--model takes an agent of {sorted(ALGOS)}, got --algo {args.algo!r}")
        safety_model = None
        if args.safety_model is not None:
            safety_model = SafetySignalModel.load(args.safety_model, env=gym.make(args.env))
        if args.layer is not None and safety_model is None:
            raise ValueError("--layer goes with --safety-model")
        gym.spec(args.env)  # an unknown env id fails before the agent is read
        # no replay buffer is needed to act
        agent = ALGOS[args.algo].load(args.model, device="cpu", buffer_size=1, optimize_memory_usage=False)
        observes_constraints = isinstance(getattr(agent.policy, "correction", None), SafetyCorrection)  # its last layer
        env = DummyVecEnv(
            [
                lambda: make_env(
                    args.env, None, safety_model, args.layer or MODES[0], constraint_observation=observes_constraints
                )
            ]
        )
        env.seed(args.seed)
    evaluation = evaluate_safety(agent, env, args.n_episodes, deterministic=not args.stochastic)
    for i, (ret, length, stats) in enumerate(zip(evaluation.returns, evaluation.lengths, evaluation.stats, strict=True)):
        print(f"episode {i + 1}: return {ret:.1f}, length {length}, cost {stats.cost:.0f}, violations {stats.violations}")
    print(evaluation.summary())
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


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m sb3_safety_layer", description=__doc__)
    commands = parser.add_subparsers(dest="command", required=True)

    sub = commands.add_parser("pretrain", help="pre-train the safety-signal model g(s; w) on random-action data")
    sub.add_argument("--env", required=True, help=f"env id, e.g. one of {', '.join(ENV_IDS)}")
    sub.add_argument("--output", required=True, help="file to write the model to, e.g. models/Ball1D-v0.pt")
    sub.add_argument("--seed", type=int, default=0, help="seed of the data, the split and the weights")
    _add_pretrain_flags(sub)
    sub.set_defaults(run=pretrain)

    sub = commands.add_parser("train", help="train an agent with the safety layer (the main job)")
    sub.add_argument("--env", default="Ball1D-v0", help="env id")
    sub.add_argument("--algo", default="ddpg", choices=sorted(ALGOS), help="algorithm")
    sub.add_argument("--timesteps", type=int, default=10_000, help="training steps of each run (~2 minutes each)")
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
    sub.add_argument("--out", default="runs/main", help="output folder: monitor.csv, tb/, training.png")
    sub.add_argument(
        "--compare",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="also train without the layer, into <out>/no_layer, and compare",
    )
    _add_pretrain_flags(sub)
    sub.set_defaults(run=train)
    sub = commands.add_parser("reproduce", help="the paper's comparison: DDPG, reward shaping, safety layer")
    sub.add_argument("--env", required=True, help="env id")
    sub.add_argument(
        "--methods",
        default=",".join(PAPER_METHODS),
        help=f"comma-separated, from {', '.join(METHODS)}",
    )
    sub.add_argument(
        "--seeds", type=int, default=None, help=f"number of seeds, 0..N-1 (default: {_DEFAULT_SEEDS} without --seed-list)"
    )
    sub.add_argument("--seed-list", default=None, metavar="S1,S2,...", help="the seeds to run instead of --seeds, e.g. 3,4")
    sub.add_argument("--episodes", type=int, default=100, help="training episodes per run")
    sub.add_argument("--out", required=True, help="output folder")
    sub.add_argument("--n-jobs", type=int, default=1, help="runs in parallel on this machine")
    sub.add_argument(
        "--ray-address",
        default=None,
        help="run the grid on a Ray cluster at this address ('local': start a local instance; needs the ray extra)",
    )
    sub.add_argument("--algo", default="ddpg", choices=sorted(ALGOS), help="algorithm (DDPG is the paper's)")
    sub.add_argument(
        "--noise-dt",
        type=float,
        default=PAPER_OU_DT,
        help="time step of DDPG's OU noise (1 as kollerlukas/safe-explorer; SB3's default is 0.01)",
    )
    sub.set_defaults(run=reproduce)
    sub = commands.add_parser(
        "analyze", help="Spaceship or Ball runs of reproduce: targets reached, layer corrections, where the agent goes"
    )
    sub.add_argument("--out", required=True, help="the output folder of reproduce")
    sub.add_argument("--early", type=int, default=_ANALYZE["early"].default, help="first episodes shown in the figure")
    sub.add_argument("--late", type=int, default=_ANALYZE["late"].default, help="last episodes shown and summarised")
    sub.add_argument(
        "--other-target",
        action="append",
        metavar="X,Y",
        help="also count the paths that would have reached this target (repeatable), e.g. 0.5,1.0",
    )
    sub.set_defaults(run=analyze)
    sub = commands.add_parser("evaluate", help="run a saved agent (train's model.zip, or an RL Zoo run) and count its costs")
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
    sub.set_defaults(run=evaluate)
    add_zoo_commands(commands)
    add_benchmark_commands(commands)
    for sub in commands.choices.values():
        sub.formatter_class = _HelpFormatter
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """
    :param argv: the arguments (default: ``sys.argv[1:]``)
    :return: the exit code
    """
    args = _parser().parse_args(argv)
    run: Callable[[argparse.Namespace], int] = args.run
    try:
        return run(args)
    except USER_ERRORS as error:
        message = error.args[0] if isinstance(error, KeyError) and error.args else error  # KeyError's str() adds quotes
        print(f"error: {message}", file=sys.stderr)
        return 2
