"""Training runs of the paper's comparison: DDPG alone, with reward shaping, with the safety layer."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3 import DDPG, SAC, TD3
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback, StopTrainingOnMaxEpisodes
from stable_baselines3.common.monitor import Monitor
from threadpoolctl import threadpool_limits

from sb3_safety_layer.buffers import ExecutedActionReplayBuffer
from sb3_safety_layer.callbacks import EvaluationEpisodeCallback, SafetyMetricsCallback, TrajectoryRecorder
from sb3_safety_layer.constraints import make_constrained_env
from sb3_safety_layer.info_keys import MONITOR_INFO_KEYWORDS
from sb3_safety_layer.last_layer import ConstraintObservationWrapper, LastLayerCallback
from sb3_safety_layer.model import SafetySignalModel
from sb3_safety_layer.policies import PAPER_OU_DT, SafePaperDDPGPolicy, SafeSACPolicy, paper_ddpg_kwargs
from sb3_safety_layer.results import EVALUATION_FILE, FINAL_EPISODES, final_return, read_monitor, violating_episodes
from sb3_safety_layer.shaping import CorrectionPenaltyWrapper, RewardShapingWrapper
from sb3_safety_layer.wrapper import SafetyLayerWrapper

ALGOS: dict[str, type[BaseAlgorithm]] = {"ddpg": DDPG, "td3": TD3, "sac": SAC}
#: How the agent learns under the safety layer (``docs/safety_layer.md``, "Learning under the layer"):
#: ``proposed``, the critic on the policy's proposal (SB3's default: the layer is part of the env); ``executed``, the
#: critic on the executed action (:class:`ExecutedActionReplayBuffer`); ``last_layer``, the critic on the executed
#: action and the actor's loss through the differentiable layer (:class:`~sb3_safety_layer.policies.SafeActor`).
LEARNING = ("proposed", "executed", "last_layer")
#: κ of the actor's penalty where a method uses it: 1, the constant of Kasaura et al. 2023's "+" variants
DEFAULT_ACTOR_PENALTY = 1.0
#: How an agent learns under the layer unless told otherwise: through it (with the penalty, DEFAULT_ACTOR_PENALTY);
#: chosen by measurement, ``docs/RESULTS.md``, "Learning under the layer"
DEFAULT_LEARNING = "last_layer"


def make_env(
    env_id: str,
    monitor_file: str | Path | None = None,
    safety_model: SafetySignalModel | None = None,
    mode: str = "qp",
    shaping: bool = False,
    correction_penalty: float = 0.0,
    constraint_observation: bool = False,
    constraint_fn: str | None = None,
) -> gym.Env:
    """
    The env of one method: ``Monitor`` (true reward and cost columns) inside, then reward shaping or the layer (and a
    penalty on its corrections), then the constraint values appended to the observation.

    :param env_id: the env id
    :param monitor_file: where the ``Monitor`` writes its CSV, or None
    :param safety_model: the safety-signal model, or None for no safety layer
    :param mode: the safety layer's mode, ``"qp"`` or ``"dalal"``
    :param shaping: add the paper's reward-shaping baseline
    :param correction_penalty: the weight of :class:`CorrectionPenaltyWrapper` around the layer, 0 for none
    :param constraint_observation: append ``c(s)`` to the observation (:class:`ConstraintObservationWrapper`), for
        a policy whose actor ends in the layer
    :param constraint_fn: for an env without constraint info, the dotted path ``"module:function"`` of its
        ``constraint_fn(obs, info)`` (:func:`~sb3_safety_layer.constraints.make_constrained_env`), or None
    :return: the env
    """
    env: gym.Env = Monitor(
        make_constrained_env(env_id, constraint_fn),
        None if monitor_file is None else str(monitor_file),
        info_keywords=MONITOR_INFO_KEYWORDS,
    )
    if shaping:
        env = RewardShapingWrapper(env)
    if safety_model is not None:
        env = SafetyLayerWrapper(env, safety_model, mode=mode)
    if correction_penalty:
        if safety_model is None:
            raise ValueError("correction_penalty penalises the safety layer's corrections: it needs a safety_model")
        env = CorrectionPenaltyWrapper(env, correction_penalty)
    if constraint_observation:
        env = ConstraintObservationWrapper(env)
    return env


def needs_constraint_observation(learning: str, actor_penalty: float) -> bool:
    """
    :param learning: one of :data:`LEARNING`
    :param actor_penalty: κ of the actor's penalty
    :return: whether the policy reads ``c(s)`` in its observation (the layer as its last layer, or the penalty)
    """
    return learning == "last_layer" or actor_penalty > 0


def algo_kwargs(
    algo: str,
    action_dim: int,
    noise_dt: float = PAPER_OU_DT,
    learning: str = "proposed",
    actor_penalty: float = 0.0,
) -> dict[str, Any]:
    """
    :param algo: ``ddpg``, ``td3`` or ``sac``
    :param action_dim: size of the action
    :param noise_dt: time step of the Ornstein-Uhlenbeck noise of DDPG and TD3
    :param learning: how the agent learns under the layer, one of :data:`LEARNING`
    :param actor_penalty: κ, the weight of the actor's penalty on proposals beyond the linearised constraints
    :return: the keyword arguments of the algorithm: the paper's for DDPG (and TD3, with two critics), SB3's for SAC;
        with ``last_layer`` or the penalty, a policy of :mod:`sb3_safety_layer.policies` that
        :class:`~sb3_safety_layer.last_layer.LastLayerCallback` binds to the env's layer
    """
    if learning not in LEARNING:
        raise ValueError(f"learning must be one of {LEARNING}, got {learning!r}")
    kwargs: dict[str, Any] = {"policy": "MlpPolicy"} if algo == "sac" else paper_ddpg_kwargs(action_dim, noise_dt=noise_dt)
    if algo == "td3":
        kwargs["policy_kwargs"] = {"n_critics": 2}
    if learning != "proposed":
        kwargs["replay_buffer_class"] = ExecutedActionReplayBuffer
    if needs_constraint_observation(learning, actor_penalty):
        kwargs["policy"] = SafeSACPolicy if algo == "sac" else SafePaperDDPGPolicy
        kwargs["policy_kwargs"] = dict(
            kwargs.get("policy_kwargs", {}), last_layer=learning == "last_layer", actor_penalty=actor_penalty
        )
    return kwargs


class EpisodeProgress(BaseCallback):
    """
    Print a line every ``every`` episodes: episodes, violations so far, the last episode's return, steps per second.

    :param metrics: the run's :class:`SafetyMetricsCallback`, which counts the episodes and violations
    :param every: episodes between two lines
    """

    def __init__(self, metrics: SafetyMetricsCallback, every: int = 10) -> None:
        super().__init__()
        self.metrics, self.every, self._printed = metrics, every, 0
        self._start = time.perf_counter()

    def _on_step(self) -> bool:
        episodes = self.metrics.num_episodes
        if episodes >= self._printed + self.every:
            self._printed = episodes
            rate = self.num_timesteps / (time.perf_counter() - self._start)
            last = self.locals["infos"][0].get("episode", {}).get("r", float("nan"))
            print(
                f"  episode {episodes}: {self.metrics.cumulative_violations} violations so far, return {last:.1f}, "
                f"{rate:.0f} steps/s",
                flush=True,
            )
        return True


@dataclass
class TrainingSummary:
    """What a training run did, read back from its ``monitor.csv``."""

    episodes: int
    violations: int  # episodes that had a violation
    final_return: float  # the mean return of the last FINAL_EPISODES episodes
    interventions: int | None

    def __str__(self) -> str:
        text = (
            f"episodes: {self.episodes}, violations: {self.violations}, "
            f"mean return (last {FINAL_EPISODES}): {self.final_return:.1f}"
        )
        if self.interventions is not None:
            text += f", safety-layer interventions: {self.interventions}"
        return text


def train_agent(
    env_id: str,
    algo: str,
    timesteps: int,
    seed: int,
    out: str | Path,
    safety_model: SafetySignalModel | None = None,
    mode: str = "qp",
    shaping: bool = False,
    verbose: int = 1,
    max_episodes: int | None = None,
    noise_dt: float = PAPER_OU_DT,
    record_trajectories: bool = False,
    progress: int | None = None,
    learning: str | None = None,
    actor_penalty: float | None = None,
    correction_penalty: float = 0.0,
    eval_episodes: bool = False,
    constraint_fn: str | None = None,
) -> TrainingSummary:
    """
    Train one agent; write ``monitor.csv`` and TensorBoard logs (``tb/``) into ``out``.

    :param env_id: the env id
    :param algo: ``ddpg``, ``td3`` or ``sac``
    :param timesteps: training steps (at most)
    :param seed: seed of the algorithm and the env
    :param out: output folder
    :param safety_model: the safety-signal model, or None for no safety layer
    :param mode: the safety layer's mode
    :param shaping: use the reward-shaping baseline
    :param verbose: verbosity of the callback (1: summary at the end)
    :param max_episodes: stop after this many episodes (the paper's budgets are in episodes), or None
    :param noise_dt: time step of the Ornstein-Uhlenbeck noise of DDPG and TD3
    :param record_trajectories: also write ``trajectories.npz`` (:class:`TrajectoryRecorder`)
    :param progress: print a line every this many episodes, or None
    :param learning: how the agent learns under the layer, one of :data:`LEARNING` (all but ``proposed`` need it);
        None: :data:`DEFAULT_LEARNING` with a layer, ``proposed`` without
    :param actor_penalty: κ, the weight of the actor's penalty on proposals beyond the linearised constraints
        (needs the layer); None: :data:`DEFAULT_ACTOR_PENALTY` with a layer, 0 without
    :param correction_penalty: the weight of a penalty on the layer's corrections
        (:class:`~sb3_safety_layer.shaping.CorrectionPenaltyWrapper`), 0 for none
    :param eval_episodes: after each training episode, one deterministic episode on a second env built like the
        training one, written to ``evaluation.csv`` (:class:`~sb3_safety_layer.callbacks.EvaluationEpisodeCallback`,
        the paper's protocol)
    :param constraint_fn: for an env without constraint info, the dotted path ``"module:function"`` of its
        ``constraint_fn(obs, info)``, or None
    :return: the summary
    """
    if algo not in ALGOS:
        raise ValueError(f"algo must be one of {sorted(ALGOS)}, got {algo!r}")
    layer = safety_model is not None
    learning = (DEFAULT_LEARNING if layer else "proposed") if learning is None else learning
    actor_penalty = (DEFAULT_ACTOR_PENALTY if layer else 0.0) if actor_penalty is None else actor_penalty
    if (learning != "proposed" or actor_penalty) and safety_model is None:
        raise ValueError(f"learning={learning!r} with actor_penalty={actor_penalty} needs a safety_model")
    observes_constraints = needs_constraint_observation(learning, actor_penalty)
    # One torch thread: torch.set_flush_denormal (PaperDDPGPolicy) holds for the calling thread only, and with
    # more threads the subnormal floats came back (measured: 160 ms per DDPG step instead of ~16 ms).
    th.set_num_threads(1)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    env_kwargs: dict[str, Any] = dict(
        safety_model=safety_model,
        mode=mode,
        shaping=shaping,
        correction_penalty=correction_penalty,
        constraint_observation=observes_constraints,
        constraint_fn=constraint_fn,
    )
    env = make_env(env_id, out / "monitor.csv", **env_kwargs)
    action_dim = int(np.prod(env.action_space.shape))  # type: ignore[arg-type]
    kwargs = algo_kwargs(algo, action_dim, noise_dt, learning, actor_penalty)
    agent = ALGOS[algo](env=env, seed=seed, tensorboard_log=str(out / "tb"), verbose=0, **kwargs)
    callback = SafetyMetricsCallback(verbose=verbose)
    callbacks: list[BaseCallback] = [callback]
    if observes_constraints:
        callbacks.append(LastLayerCallback())
    if max_episodes is not None:
        callbacks.append(StopTrainingOnMaxEpisodes(max_episodes))
    if record_trajectories:
        callbacks.append(TrajectoryRecorder(str(out / "trajectories.npz")))
    if progress is not None:
        callbacks.append(EpisodeProgress(callback, progress))
    eval_env = make_env(env_id, None, **env_kwargs) if eval_episodes else None
    if eval_env is not None:
        callbacks.append(EvaluationEpisodeCallback(eval_env, out / EVALUATION_FILE, seed=seed))
    # One BLAS thread too: the last layer's batched model pass (numpy) took 23 ms instead of 1 ms with two OpenBLAS
    # threads on a machine whose other core trained another run.
    with threadpool_limits(1):
        agent.learn(total_timesteps=timesteps, callback=callbacks, tb_log_name=algo)
    agent.save(out / "model.zip")
    env.close()
    if eval_env is not None:
        eval_env.close()
    episodes = read_monitor(out / "monitor.csv")
    return TrainingSummary(
        episodes=len(episodes["r"]),
        violations=violating_episodes(episodes),
        final_return=final_return(episodes["r"]),
        interventions=callback.totals.interventions if safety_model is not None else None,
    )
