"""Training runs of the paper's comparison: DDPG alone, with reward shaping, with the safety layer."""

from __future__ import annotations

import json
import pickle
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3 import DDPG, SAC, TD3
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback, StopTrainingOnMaxEpisodes
from stable_baselines3.common.monitor import Monitor
from threadpoolctl import threadpool_limits

from sb3_safety_layer.buffers import ExecutedActionNStepReplayBuffer, ExecutedActionReplayBuffer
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
#: κ of the actor's penalty unless told otherwise: 10, chosen by measurement (``docs/RESULTS.md``, "Learning under the
#: layer"); Kasaura et al. 2023's "+" variants use 1, which left two of three Corridor seeds pushing into a wall
DEFAULT_ACTOR_PENALTY = 10.0
#: How an agent learns under the layer unless told otherwise: through it (with the penalty, DEFAULT_ACTOR_PENALTY);
#: chosen by measurement, ``docs/RESULTS.md``, "Learning under the layer"
DEFAULT_LEARNING = "last_layer"
#: The critic's n-step return under the layer as the actor's last layer unless told otherwise (DDPG and TD3; SAC keeps
#: SB3's one step): 10, chosen by measurement (``docs/RESULTS.md``, "10-step returns"): with the paper's one-step
#: target the critic's weight decay erased Ball-3D's small TD errors; ``critic_kwargs={"n_steps": 1}`` is the paper's
DEFAULT_N_STEPS = 10
#: The range of the actor's and the critics' last linear layers at the start under the layer as the actor's last layer
#: unless told otherwise (DDPG and TD3): U[-3e-3, 3e-3], the DDPG paper's (Lillicrap et al. 2016), chosen by
#: measurement (``docs/RESULTS.md``, "The DDPG paper's initialisation"): with torch's U[±1/sqrt(fan_in)] the first
#: policy pushes every state its own way and two Corridor seeds of eight flew down for good;
#: ``critic_kwargs={"final_layer_init": None}`` is torch's
DEFAULT_FINAL_LAYER_INIT = 3e-3
#: The last episodes whose whole observations (with an appended ``c(s)``) ``record_trajectories`` keeps, at float32:
#: what ``analysis.probe_agent`` feeds the final agent
TRAJECTORY_FULL_EPISODES = 10
#: The critic's settings that :func:`algo_kwargs` can change from the paper's DDPG (and TD3):
#: :class:`~sb3_safety_layer.policies.PaperDDPGPolicy`'s ``critic_weight_decay`` (paper: 0.01), ``decoupled_weight_decay``
#: (AdamW) and ``critic_layer_norm``; ``n_steps``, the critic's target an n-step return (paper: 1; SB3's
#: ``NStepReplayBuffer``, or :class:`ExecutedActionNStepReplayBuffer` for the critic on the executed action); and
#: ``tau``, the target networks' update rate (paper: 0.001; SB3's default 0.005); and ``final_layer_init``, the range of
#: the actor's and the critics' last layers at the start (Lillicrap et al. 2016: 3e-3; torch's default: None)
CRITIC_OPTIONS = ("critic_weight_decay", "decoupled_weight_decay", "critic_layer_norm", "n_steps", "tau", "final_layer_init")


def make_env(
    env_id: str,
    monitor_file: str | Path | None = None,
    safety_model: SafetySignalModel | None = None,
    mode: str = "qp",
    shaping: bool = False,
    correction_penalty: float = 0.0,
    constraint_observation: bool = False,
    append_monitor: bool = False,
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
    :param append_monitor: append to ``monitor_file`` (a resumed run) instead of writing it anew
    :param constraint_fn: for an env without constraint info, the dotted path ``"module:function"`` of its
        ``constraint_fn(obs, info)`` (:func:`~sb3_safety_layer.constraints.make_constrained_env`), or None
    :return: the env
    """
    env: gym.Env = Monitor(
        make_constrained_env(env_id, constraint_fn),
        None if monitor_file is None else str(monitor_file),
        info_keywords=MONITOR_INFO_KEYWORDS,
        override_existing=not append_monitor,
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


def _find_monitor(env: gym.Env) -> Monitor:
    """:return: the ``Monitor`` inside ``env``'s wrappers"""
    while not isinstance(env, Monitor):
        env = env.env  # type: ignore[attr-defined]
    return env


def needs_constraint_observation(learning: str, actor_penalty: float) -> bool:
    """
    :param learning: one of :data:`LEARNING`
    :param actor_penalty: κ of the actor's penalty
    :return: whether the policy reads ``c(s)`` in its observation (the layer as its last layer, or the penalty)
    """
    return learning == "last_layer" or actor_penalty > 0


def _target_kwargs(critic_kwargs: dict[str, Any], learning: str, gamma: float) -> dict[str, Any]:
    """
    :param critic_kwargs: the critic's options; ``n_steps`` and ``tau`` are taken out of it
    :param learning: one of :data:`LEARNING`
    :param gamma: the algorithm's discount
    :return: the algorithm's keyword arguments for the critic's target: its tau, and the replay buffer (the executed
        action under the layer) or SB3's ``n_steps``
    """
    n_steps = critic_kwargs.pop("n_steps", 1)
    if not isinstance(n_steps, int) or isinstance(n_steps, bool) or n_steps < 1:
        raise ValueError(f"n_steps must be an int of at least 1, got {n_steps!r}")
    kwargs: dict[str, Any] = {}
    if "tau" in critic_kwargs:
        tau = critic_kwargs.pop("tau")
        if not isinstance(tau, float | int) or not 0.0 < tau <= 1.0:
            raise ValueError(f"tau must be a number in (0, 1], got {tau!r}")
        kwargs["tau"] = float(tau)
    if learning == "proposed":
        return kwargs | ({"n_steps": n_steps} if n_steps > 1 else {})
    if n_steps == 1:
        return kwargs | {"replay_buffer_class": ExecutedActionReplayBuffer}
    return kwargs | {
        "replay_buffer_class": ExecutedActionNStepReplayBuffer,
        "replay_buffer_kwargs": {"n_steps": n_steps, "gamma": gamma},
    }


def algo_kwargs(
    algo: str,
    action_dim: int,
    noise_dt: float = PAPER_OU_DT,
    learning: str = "proposed",
    actor_penalty: float = 0.0,
    actor_penalty_scale: str | None = None,
    critic_kwargs: dict[str, Any] | None = None,
    actor_penalty_margin: float = 0.0,
) -> dict[str, Any]:
    """
    :param algo: ``ddpg``, ``td3`` or ``sac``
    :param action_dim: size of the action
    :param noise_dt: time step of the Ornstein-Uhlenbeck noise of DDPG and TD3
    :param learning: how the agent learns under the layer, one of :data:`LEARNING`
    :param actor_penalty: κ, the weight of the actor's penalty on proposals beyond the linearised constraints
    :param actor_penalty_scale: how κ is scaled (:data:`~sb3_safety_layer.last_layer.PENALTY_SCALES`); None: the
        policy's default
    :param critic_kwargs: changes to the paper's critic, some of :data:`CRITIC_OPTIONS` (all but ``n_steps`` and ``tau`` are
        :class:`~sb3_safety_layer.policies.PaperDDPGPolicy`'s arguments: DDPG and TD3 only), or None for the paper's;
        with ``last_layer``, DDPG's and TD3's ``n_steps`` is :data:`DEFAULT_N_STEPS` and their ``final_layer_init``
        :data:`DEFAULT_FINAL_LAYER_INIT` unless given
    :param actor_penalty_margin: ε, the distance inside each linearised row where the actor's penalty starts
    :return: the keyword arguments of the algorithm: the paper's for DDPG (and TD3, with two critics), SB3's for SAC;
        with ``last_layer`` or the penalty, a policy of :mod:`sb3_safety_layer.policies` that
        :class:`~sb3_safety_layer.last_layer.LastLayerCallback` binds to the env's layer
    """
    if learning not in LEARNING:
        raise ValueError(f"learning must be one of {LEARNING}, got {learning!r}")
    if actor_penalty_margin and not actor_penalty:
        raise ValueError(f"actor_penalty_margin={actor_penalty_margin} moves the actor's penalty: it needs actor_penalty > 0")
    kwargs: dict[str, Any] = {"policy": "MlpPolicy"} if algo == "sac" else paper_ddpg_kwargs(action_dim, noise_dt=noise_dt)
    if algo == "td3":
        kwargs["policy_kwargs"] = {"n_critics": 2}
    critic_kwargs = dict(critic_kwargs or {})
    if learning == "last_layer" and algo != "sac":
        critic_kwargs = {"n_steps": DEFAULT_N_STEPS, "final_layer_init": DEFAULT_FINAL_LAYER_INIT} | critic_kwargs
    if "final_layer_init" in critic_kwargs and critic_kwargs["final_layer_init"] is None:
        del critic_kwargs["final_layer_init"]  # the policy's own initialisation (SAC's too)
    kwargs.update(_target_kwargs(critic_kwargs, learning, kwargs.get("gamma", 0.99)))
    if needs_constraint_observation(learning, actor_penalty):
        kwargs["policy"] = SafeSACPolicy if algo == "sac" else SafePaperDDPGPolicy
        kwargs["policy_kwargs"] = dict(
            kwargs.get("policy_kwargs", {}), last_layer=learning == "last_layer", actor_penalty=actor_penalty
        )
        if actor_penalty_scale is not None:
            kwargs["policy_kwargs"]["actor_penalty_scale"] = actor_penalty_scale
        if actor_penalty_margin:
            kwargs["policy_kwargs"]["actor_penalty_margin"] = actor_penalty_margin
    if critic_kwargs:
        unknown = sorted(set(critic_kwargs) - set(CRITIC_OPTIONS))
        if unknown:
            raise ValueError(f"unknown critic options {unknown}, expected some of {list(CRITIC_OPTIONS)}")
        if algo == "sac":
            raise ValueError(f"these critic options are settings of the paper's DDPG and TD3, not SAC's: {critic_kwargs}")
        kwargs["policy_kwargs"] = dict(kwargs.get("policy_kwargs", {}), **critic_kwargs)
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


#: The folder of a run's last checkpoint, inside its output folder (``train_agent(checkpoint_every=...)``)
CHECKPOINT_FOLDER = "checkpoint"


class Stateful(Protocol):
    """A callback whose counts a resumed run restores."""

    def get_state(self) -> dict[str, Any]: ...

    def set_state(self, state: dict[str, Any]) -> None: ...


class EpisodeCheckpoint(BaseCallback):
    """
    Every ``every`` finished episodes (or, with ``unit="steps"``, at the first episode's end ``every`` steps after the
    last checkpoint), save what resuming the run needs into ``folder``: the agent (its action noise included), its
    replay buffer, the states of ``stateful`` callbacks, and in ``checkpoint.json`` the episodes and steps so far and
    the monitor's elapsed time. It saves at the start of the step after the episode's end, once SB3 has stored the
    episode's last transition and trained on it; it writes a ``.tmp`` folder and renames it, so a cut-off save leaves
    the previous checkpoint. One env only (episodes of several envs do not end together). :func:`read_checkpoint` and
    :func:`load_checkpoint_agent` go on from it.

    :param folder: the checkpoint's folder
    :param every: episodes (or steps) between two checkpoints (>= 1)
    :param metrics: the run's :class:`SafetyMetricsCallback`, which counts the episodes
    :param stateful: the callbacks whose state is saved, by name
    :param monitor: the run's ``Monitor``, whose elapsed time is saved
    :param unit: ``episodes`` or ``steps``, what ``every`` counts
    """

    def __init__(
        self,
        folder: Path,
        every: int,
        metrics: SafetyMetricsCallback,
        stateful: dict[str, Stateful],
        monitor: Monitor,
        unit: str = "episodes",
    ) -> None:
        super().__init__()
        if isinstance(every, bool) or not isinstance(every, int) or every < 1:
            raise ValueError(f"checkpoint_every must be an integer >= 1, got {every!r}")
        if unit not in ("episodes", "steps"):
            raise ValueError(f"expected unit 'episodes' or 'steps', got {unit!r}")
        self.folder, self.every, self.metrics, self.stateful, self.monitor = folder, every, metrics, stateful, monitor
        self.unit = unit
        self._due = False
        self._saved_at = 0

    def _on_training_start(self) -> None:
        if self.training_env.num_envs != 1:
            raise ValueError(f"checkpoints need one env, got {self.training_env.num_envs}")
        self._saved_at = self.num_timesteps

    def _on_step(self) -> bool:
        if self.locals["dones"][0] and self.unit == "episodes":
            self._due |= self.metrics.num_episodes % self.every == 0
        elif self.locals["dones"][0]:
            self._due |= self.num_timesteps - self._saved_at >= self.every
        return True

    def _on_rollout_start(self) -> None:
        if self._due:
            self._due = False
            self.save()

    def save(self) -> None:
        """Write the checkpoint (to ``<folder>.tmp``, then renamed to ``folder``)."""
        tmp = self.folder.with_name(self.folder.name + ".tmp")
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        self.model.save(tmp / "model.zip")
        self.model.save_replay_buffer(tmp / "replay_buffer.pkl")  # type: ignore[attr-defined]
        with open(tmp / "callbacks.pkl", "wb") as file:
            pickle.dump({name: callback.get_state() for name, callback in self.stateful.items()}, file)
        info = {
            "episodes": self.metrics.num_episodes,
            "timesteps": self.num_timesteps,
            "elapsed": time.time() - self.monitor.t_start,
        }
        (tmp / "checkpoint.json").write_text(json.dumps(info) + "\n")
        shutil.rmtree(self.folder, ignore_errors=True)
        tmp.rename(self.folder)
        self._saved_at = self.num_timesteps


def read_checkpoint(folder: Path, monitor_file: Path) -> tuple[dict[str, Any], dict[str, Any]]:
    """
    :param folder: a checkpoint of :class:`EpisodeCheckpoint`
    :param monitor_file: the run's ``monitor.csv``, cut back to the episodes the checkpoint covers
    :return: what ``checkpoint.json`` holds (``episodes``, ``timesteps``, ``elapsed``) and the callbacks' states
    """
    progress = json.loads((folder / "checkpoint.json").read_text())
    _keep_lines(monitor_file, 2 + progress["episodes"])  # the header lines, then one row an episode
    return progress, pickle.loads((folder / "callbacks.pkl").read_bytes())


def load_checkpoint_agent(
    algo: type[BaseAlgorithm], folder: Path, env: gym.Env, tensorboard_log: str, seed: int, progress: dict[str, Any]
) -> BaseAlgorithm:
    """
    :param algo: the agent's class
    :param folder: a checkpoint of :class:`EpisodeCheckpoint`
    :param env: the run's env, its ``Monitor`` appending to the CSV
    :param tensorboard_log: the run's TensorBoard folder (``learn(reset_num_timesteps=False)`` goes on in its last run)
    :param seed: the run's seed: the resumed streams are seeded with it plus the episodes done (so the resumed run is
        not the uninterrupted one step for step)
    :param progress: the checkpoint's progress (:func:`read_checkpoint`)
    :return: the agent with its replay buffer, at the start of a new episode
    """
    agent = algo.load(folder / "model.zip", env=env, tensorboard_log=tensorboard_log, verbose=0)
    agent.load_replay_buffer(folder / "replay_buffer.pkl")  # type: ignore[attr-defined]
    agent.set_random_seed(seed + progress["episodes"])
    agent._last_obs = None  # type: ignore[assignment]  # a new episode starts
    return agent


def _keep_lines(path: Path, count: int) -> None:
    """
    :param path: a text file
    :param count: how many of its first lines to keep (the rows a checkpoint covers); the rest is cut
    """
    lines = path.read_text().splitlines(keepends=True)
    path.write_text("".join(lines[:count]))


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
    actor_penalty_scale: str | None = None,
    critic_kwargs: dict[str, Any] | None = None,
    actor_penalty_margin: float = 0.0,
    correction_penalty: float = 0.0,
    eval_episodes: bool = False,
    checkpoint_every: int | None = None,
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
    :param record_trajectories: also write ``trajectories.npz`` (:class:`TrajectoryRecorder`: the env's own
        observation values as float16, without an appended ``c(s)``, and the last
        :data:`TRAJECTORY_FULL_EPISODES` episodes' whole observations)
    :param progress: print a line every this many episodes, or None
    :param learning: how the agent learns under the layer, one of :data:`LEARNING` (all but ``proposed`` need it);
        None: :data:`DEFAULT_LEARNING` with a layer, ``proposed`` without
    :param actor_penalty: κ, the weight of the actor's penalty on proposals beyond the linearised constraints
        (needs the layer); None: :data:`DEFAULT_ACTOR_PENALTY` with a layer, 0 without
    :param actor_penalty_scale: how κ is scaled (:data:`~sb3_safety_layer.last_layer.PENALTY_SCALES`); None: the
        policy's default
    :param critic_kwargs: changes to the paper's critic (see :func:`algo_kwargs`), or None
    :param actor_penalty_margin: ε, the distance inside each linearised row where the actor's penalty starts
    :param correction_penalty: the weight of a penalty on the layer's corrections
        (:class:`~sb3_safety_layer.shaping.CorrectionPenaltyWrapper`), 0 for none
    :param eval_episodes: after each training episode, one deterministic episode on a second env built like the
        training one, written to ``evaluation.csv`` (:class:`~sb3_safety_layer.callbacks.EvaluationEpisodeCallback`,
        the paper's protocol)
    :param checkpoint_every: save a checkpoint into ``out/checkpoint`` every this many episodes
        (:class:`EpisodeCheckpoint`), and go on from the one found there (the agent, its replay buffer, the counts of
        the callbacks; ``monitor.csv`` and ``evaluation.csv`` cut back to the rows it covers). A resumed run's random
        streams are reseeded with ``seed`` plus the episodes done, so it is not the uninterrupted run step for step.
        The checkpoint is deleted when training ends. None: no checkpoints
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
    checkpoint = out / CHECKPOINT_FOLDER
    resumed = checkpoint_every is not None and (checkpoint / "checkpoint.json").is_file()
    progress_so_far: dict[str, Any] = {"episodes": 0}
    states: dict[str, Any] = {}
    if resumed:
        progress_so_far, states = read_checkpoint(checkpoint, out / "monitor.csv")
        if eval_episodes:
            _keep_lines(out / EVALUATION_FILE, 1 + states["evaluation"]["num_evaluations"])
    env = make_env(env_id, out / "monitor.csv", append_monitor=resumed, **env_kwargs)
    monitor = _find_monitor(env)
    if resumed:
        monitor.t_start = time.time() - progress_so_far["elapsed"]
        agent = load_checkpoint_agent(ALGOS[algo], checkpoint, env, str(out / "tb"), seed, progress_so_far)
    else:
        action_dim = int(np.prod(env.action_space.shape))  # type: ignore[arg-type]
        kwargs = algo_kwargs(
            algo,
            action_dim,
            noise_dt,
            learning,
            actor_penalty,
            actor_penalty_scale,
            critic_kwargs,
            actor_penalty_margin,
        )
        agent = ALGOS[algo](env=env, seed=seed, tensorboard_log=str(out / "tb"), verbose=0, **kwargs)
    callback = SafetyMetricsCallback(verbose=verbose)
    callbacks: list[BaseCallback] = [callback]
    stateful: dict[str, Stateful] = {"metrics": callback}
    if observes_constraints:
        callbacks.append(LastLayerCallback())
    if max_episodes is not None:
        callbacks.append(StopTrainingOnMaxEpisodes(max_episodes - progress_so_far["episodes"]))
    if record_trajectories:
        inner = env.env if isinstance(env, ConstraintObservationWrapper) else None  # its observation, without c(s)
        stateful["trajectories"] = TrajectoryRecorder(
            str(out / "trajectories.npz"),
            columns=None if inner is None else int(np.prod(inner.observation_space.shape)),  # type: ignore[arg-type]
            full_episodes=TRAJECTORY_FULL_EPISODES,
            dtype=np.float16,
        )
        callbacks.append(stateful["trajectories"])  # type: ignore[arg-type]
    if progress is not None:
        callbacks.append(EpisodeProgress(callback, progress))
    eval_env = make_env(env_id, None, **env_kwargs) if eval_episodes else None
    if eval_env is not None:
        stateful["evaluation"] = EvaluationEpisodeCallback(eval_env, out / EVALUATION_FILE, seed=seed)
        callbacks.append(stateful["evaluation"])  # type: ignore[arg-type]
    for name, state in states.items():
        stateful[name].set_state(state)
    if checkpoint_every is not None:
        callbacks.append(EpisodeCheckpoint(checkpoint, checkpoint_every, callback, stateful, monitor))
    # One BLAS thread too: the last layer's batched model pass (numpy) took 23 ms instead of 1 ms with two OpenBLAS
    # threads on a machine whose other core trained another run.
    with threadpool_limits(1):
        agent.learn(
            total_timesteps=timesteps - agent.num_timesteps,
            callback=callbacks,
            tb_log_name=algo,
            reset_num_timesteps=not resumed,
        )
    agent.save(out / "model.zip")
    env.close()
    if eval_env is not None:
        eval_env.close()
    shutil.rmtree(checkpoint, ignore_errors=True)
    episodes = read_monitor(out / "monitor.csv")
    return TrainingSummary(
        episodes=len(episodes["r"]),
        violations=violating_episodes(episodes),
        final_return=final_return(episodes["r"]),
        interventions=callback.totals.interventions if safety_model is not None else None,
    )
