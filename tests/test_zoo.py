"""RL Zoo integration: the configs in zoo_configs/, real rl_zoo3 train + enjoy runs, the cache race, video and plot-zoo."""

from __future__ import annotations

import argparse
import hashlib
import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import yaml
from stable_baselines3.common.monitor import Monitor

from sb3_safety_layer import envs, zoo
from sb3_safety_layer.buffers import ExecutedActionNStepReplayBuffer, ExecutedActionReplayBuffer
from sb3_safety_layer.callbacks import SafetyMetricsCallback
from sb3_safety_layer.cli import main
from sb3_safety_layer.info_keys import MONITOR_INFO_KEYWORDS
from sb3_safety_layer.last_layer import LastLayerCallback
from sb3_safety_layer.policies import PAPER_OU_DT, OrnsteinUhlenbeckNoise, PaperDDPGPolicy, SafePaperDDPGPolicy, SafeSACPolicy
from sb3_safety_layer.results import cumulative_violations
from sb3_safety_layer.shaping import PAPER_SHAPING, RewardShapingWrapper
from sb3_safety_layer.training import DEFAULT_ACTOR_PENALTY, DEFAULT_FINAL_LAYER_INIT, DEFAULT_N_STEPS
from sb3_safety_layer.wrapper import SafetyLayerWrapper

rl_zoo3 = pytest.importorskip("rl_zoo3")
from rl_zoo3.exp_manager import ExperimentManager  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
CONFIGS = REPO / "zoo_configs"
EXECUTED = CONFIGS / "ddpg_safety_layer_executed.py"
ALGOS = ("ddpg", "td3", "sac")
VARIANTS = ("plain", "shaping", "safety_layer")
#: the documented budgets: the paper's episodes times the longest episode
BUDGETS = {"Ball1D-v0": 100_000, "Ball3D-v0": 600_000, "SpaceshipCorridor-v0": 27_000, "SpaceshipArena-v0": 540_000}
WRAPPERS = {
    "plain": None,
    "shaping": RewardShapingWrapper,
    "safety_layer": SafetyLayerWrapper,
    "executed": SafetyLayerWrapper,
    "last": SafetyLayerWrapper,
}


def n_steps(env_id: str) -> int:
    """:return: a tiny budget that still ends an episode (a safe agent runs to the time limit)"""
    return max(300, envs.ENV_SPECS[env_id][2])


def config_path(algo: str, variant: str) -> Path:
    """:return: the config file of an algorithm and variant (``executed``: DDPG only; ``last``: the layer as the actor's
    last layer; DDPG and TD3 are Python configs)"""
    if variant == "executed":
        return EXECUTED
    suffix = ".yml" if algo == "sac" else ".py"
    if variant == "last":
        return CONFIGS / f"{algo}_safety_layer_last{suffix}"
    return CONFIGS / (f"{algo}{suffix}" if variant == "plain" else f"{algo}_{variant}{suffix}")


def child_env(cache: Path) -> dict[str, str]:
    """:return: the environment of a subprocess: one torch thread, its own safety-model cache"""
    return {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "SB3_SAFETY_LAYER_CACHE": str(cache)}


def run(args: list[str], cache: Path, cwd: Path, timeout: float = 400) -> str:
    """Run ``python <args>``, fail with its output if it fails. :return: its stdout"""
    proc = subprocess.run(
        [sys.executable, *args], env=child_env(cache), cwd=cwd, capture_output=True, text=True, timeout=timeout
    )
    assert proc.returncode == 0, f"{' '.join(args)} failed:\n{proc.stdout[-4000:]}\n{proc.stderr[-4000:]}"
    return proc.stdout


def read_yaml(path: Path) -> dict[str, Any]:
    with open(path) as file:
        return dict(yaml.load(file, Loader=yaml.UnsafeLoader))


def digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


# ---------------------------------------------------------------------------------------------------- the configs


def zoo_hyperparams(config: str, algo: str, env_id: str, tmp_path: Path) -> tuple[ExperimentManager, dict, dict, Any, list]:
    """Read a config the way ``rl_zoo3.train`` does. :return: the manager, saved and processed hyper-parameters,
    the env wrapper and the callbacks"""
    manager = ExperimentManager(argparse.Namespace(), algo, env_id, str(tmp_path / "logs"), config=config)
    hyperparams, saved = manager.read_hyperparameters()
    processed, env_wrapper, callbacks, _ = manager._preprocess_hyperparams(hyperparams)
    return manager, saved, processed, env_wrapper, callbacks


def wrapper_entry(saved: dict[str, Any]) -> tuple[str, dict[str, Any]]:
    """:return: the single ``env_wrapper`` of saved hyper-parameters: its dotted path and kwargs"""
    entries = saved["env_wrapper"]
    assert isinstance(entries, list) and len(entries) == 1 and len(entries[0]) == 1
    ((name, kwargs),) = entries[0].items()
    return name, kwargs


@pytest.mark.parametrize("env_id", envs.ENV_IDS)
@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("algo", ALGOS)
def test_config(algo: str, variant: str, env_id: str, tmp_path: Path) -> None:
    manager, saved, hyperparams, env_wrapper, callbacks = zoo_hyperparams(
        str(config_path(algo, variant)), algo, env_id, tmp_path
    )
    assert int(saved["n_timesteps"]) == BUDGETS[env_id]
    assert manager.monitor_kwargs == {"info_keywords": MONITOR_INFO_KEYWORDS}
    assert [type(callback) for callback in callbacks] == [SafetyMetricsCallback]
    assert hyperparams["gamma"] == 0.99 and hyperparams["batch_size"] == 256 and hyperparams["buffer_size"] == 1_000_000
    env = gym.make(env_id)
    if algo == "sac":
        assert hyperparams["policy"] == "MlpPolicy" and "noise_type" not in hyperparams
    else:
        assert hyperparams["policy"] is PaperDDPGPolicy
        assert hyperparams["learning_rate"](1.0) == 1e-3 and hyperparams["tau"] == 0.001
        assert hyperparams.get("policy_kwargs", {}).get("n_critics", 1) == (2 if algo == "td3" else 1)
        noise = manager._preprocess_action_noise(hyperparams, saved, SimpleNamespace(action_space=env.action_space))
        noise = noise["action_noise"]
        assert isinstance(noise, OrnsteinUhlenbeckNoise) and "noise_type" not in saved
        np.testing.assert_allclose(noise._sigma, 0.2)
        assert noise._theta == 0.15 and noise._mu.shape == env.action_space.shape and noise._dt == PAPER_OU_DT
    if variant == "plain":
        assert env_wrapper is None
    elif variant == "shaping":
        wrapped = env_wrapper(env)
        assert isinstance(wrapped, RewardShapingWrapper)
        assert (wrapped.margin, wrapped.penalty) == PAPER_SHAPING[env_id]
    else:
        name, kwargs = wrapper_entry(saved)
        assert name == "sb3_safety_layer.wrapper.SafetyLayerWrapper"
        assert kwargs["safety_model"] == "auto" and kwargs["mode"] == "qp" and kwargs["margin"] == 0.0
        assert kwargs["pretrain_kwargs"] == {"seed": 0}  # auto applies the env's PRETRAIN_DEFAULTS (test_model)


@pytest.mark.parametrize("form", ["path", "module"])
@pytest.mark.parametrize("env_id", envs.ENV_IDS)
def test_executed_config(form: str, env_id: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The Python form: a .py path or a dotted module, the settings of ddpg_safety_layer.py plus the buffer class."""
    if form == "module":
        monkeypatch.syspath_prepend(str(REPO))
    config = str(EXECUTED) if form == "path" else "zoo_configs.ddpg_safety_layer_executed"
    manager, saved, hyperparams, _, callbacks = zoo_hyperparams(config, "ddpg", env_id, tmp_path)
    # config.yml keeps the string, as rl_zoo3.enjoy needs ("HerReplayBuffer" in replay_buffer_class)
    assert isinstance(saved["replay_buffer_class"], str)
    assert hyperparams["replay_buffer_class"] is ExecutedActionReplayBuffer
    _, py_saved, *_ = zoo_hyperparams(str(config_path("ddpg", "safety_layer")), "ddpg", env_id, tmp_path)
    assert repr(saved["action_noise"]) == repr(py_saved["action_noise"])  # one noise object per config file
    own = {"replay_buffer_class", "action_noise"}
    assert {key: value for key, value in saved.items() if key not in own} == {
        key: value for key, value in py_saved.items() if key not in own
    }
    assert manager.monitor_kwargs == {"info_keywords": MONITOR_INFO_KEYWORDS}
    assert [type(callback) for callback in callbacks] == [SafetyMetricsCallback]


@pytest.mark.parametrize("env_id", envs.ENV_IDS)
@pytest.mark.parametrize("algo", ALGOS)
def test_last_layer_config(algo: str, env_id: str, tmp_path: Path) -> None:
    """The layer as the actor's last layer: its policy, the executed action, the callback that binds it, c(s) observed."""
    _, saved, hyperparams, _, callbacks = zoo_hyperparams(str(config_path(algo, "last")), algo, env_id, tmp_path)
    assert hyperparams["policy"] is (SafeSACPolicy if algo == "sac" else SafePaperDDPGPolicy)
    policy_kwargs = hyperparams["policy_kwargs"]
    assert policy_kwargs["last_layer"] and policy_kwargs["actor_penalty"] == DEFAULT_ACTOR_PENALTY
    # DDPG and TD3: the default 10-step returns of the executed actions and the DDPG paper's init; SAC: its own
    buffer = ExecutedActionReplayBuffer if algo == "sac" else ExecutedActionNStepReplayBuffer
    assert isinstance(saved["replay_buffer_class"], str) and hyperparams["replay_buffer_class"] is buffer
    assert hyperparams.get("replay_buffer_kwargs", {}).get("n_steps", 1) == (1 if algo == "sac" else DEFAULT_N_STEPS)
    assert policy_kwargs.get("final_layer_init") == (None if algo == "sac" else DEFAULT_FINAL_LAYER_INIT)
    assert [type(callback) for callback in callbacks] == [SafetyMetricsCallback, LastLayerCallback]
    names = [next(iter(entry)) if isinstance(entry, dict) else entry for entry in saved["env_wrapper"]]
    assert names == ["sb3_safety_layer.wrapper.SafetyLayerWrapper", "sb3_safety_layer.last_layer.ConstraintObservationWrapper"]
    assert int(saved["n_timesteps"]) == BUDGETS[env_id] and hyperparams["batch_size"] == 256


# ---------------------------------------------------------------------------------------------------- real zoo runs


class ZooRun(SimpleNamespace):
    """A finished ``rl_zoo3.train`` run: ``root``, ``logs``, ``tb``, ``cache``, ``exp`` (the experiment folder),
    ``stdout``, and ``algo``, ``env_id``, ``variant``."""


@pytest.fixture(scope="module")
def zoo_run(tmp_path_factory: pytest.TempPathFactory) -> Callable[[str, str, str], ZooRun]:
    """Train each (algo, env, variant) at most once per module: ``rl_zoo3.train`` as documented, tiny budget."""
    runs: dict[tuple[str, str, str], ZooRun] = {}

    def get(algo: str, env_id: str, variant: str) -> ZooRun:
        key = (algo, env_id, variant)
        if key not in runs:
            root = tmp_path_factory.mktemp(f"{algo}-{env_id}-{variant}")
            cache = root / "cache"
            args = ["-m", "rl_zoo3.train", "--algo", algo, "--env", env_id, "--gym-packages", "sb3_safety_layer"]
            args += ["-conf", str(config_path(algo, variant)), "-f", str(root / "logs"), "-tb", str(root / "tb")]
            args += ["-n", str(n_steps(env_id)), "--seed", "0", "--eval-freq", "200", "--eval-episodes", "1"]
            args += ["-params", "learning_starts:100", "buffer_size:1000"]
            stdout = run(args, cache, cwd=root)
            exp = root / "logs" / algo / f"{env_id}_1"
            paths = dict(root=root, logs=root / "logs", tb=root / "tb", cache=cache, exp=exp)
            runs[key] = ZooRun(**paths, stdout=stdout, algo=algo, env_id=env_id, variant=variant)
        return runs[key]

    return get


def scalars(tb: Path) -> dict[str, list[float]]:
    """:return: every scalar tag of the run's TensorBoard events, with its values in order"""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    (run_dir,) = [path for path in tb.glob("*/*") if path.is_dir()]
    accumulator = EventAccumulator(str(run_dir))
    accumulator.Reload()
    return {tag: [event.value for event in accumulator.Scalars(tag)] for tag in accumulator.Tags()["scalars"]}


def check_run(run_: ZooRun, monkeypatch: pytest.MonkeyPatch) -> None:
    """The files of a finished run, its TensorBoard tags, enjoy on it, and the env it rebuilds."""
    env_id, exp = run_.env_id, run_.exp
    assert (exp / f"{env_id}.zip").is_file() and (exp / "evaluations.npz").is_file()
    config = read_yaml(exp / env_id / "config.yml")
    callback = config["callback"]
    assert (callback[0] if isinstance(callback, list) else callback) == "sb3_safety_layer.callbacks.SafetyMetricsCallback"
    if run_.algo != "sac":  # config.yml keeps the noise object of the Python config, with its dt
        assert isinstance(config["action_noise"], OrnsteinUhlenbeckNoise) and config["action_noise"]._dt == PAPER_OU_DT
    # Monitor got the cost columns: one row per finished episode
    header = (exp / "0.monitor.csv").read_text().splitlines()[1].split(",")
    assert header[-2:] == list(MONITOR_INFO_KEYWORDS)
    episodes = zoo.read_zoo_experiment(exp)
    assert len(episodes.returns) >= 1
    # Every env's true reward is >= 0: the shaping penalty never reaches monitor.csv (env_wrapper is outside Monitor)
    assert np.all(episodes.returns >= 0)
    # The callback's counts reached TensorBoard and agree with monitor.csv
    tags = scalars(run_.tb)
    expected = {"safety/cumulative_violations", "safety/episodes", "safety/band_rate", "rollout/ep_cost_mean"}
    if run_.variant in ("safety_layer", "executed", "last"):
        expected |= {"safety/intervention_rate", "safety/cumulative_interventions", "safety/prediction_error"}
    assert expected <= set(tags), sorted(tags)
    assert tags["safety/episodes"][-1] == len(episodes.returns)
    assert tags["safety/cumulative_violations"][-1] == episodes.violations
    models = sorted(run_.cache.glob("*.pt"))
    before = [(path, digest(path), path.stat().st_mtime_ns) for path in models]
    # rl_zoo3.enjoy on the result
    args = [
        "-m",
        "rl_zoo3.enjoy",
        "--algo",
        run_.algo,
        "--env",
        env_id,
        "--gym-packages",
        "sb3_safety_layer",
        "-f",
        str(run_.logs),
    ]
    stdout = run([*args, "--no-render", "-n", str(n_steps(env_id))], run_.cache, cwd=run_.root)
    assert f"Loading {exp / env_id}.zip" in stdout and "Episode Reward" in stdout
    # The env enjoy builds (rl_zoo3.create_test_env from config.yml) has the run's wrapper
    monkeypatch.setenv("SB3_SAFETY_LAYER_CACHE", str(run_.cache))
    model, env, _ = zoo.load_zoo_agent(run_.logs, run_.algo, env_id)
    wrapper = WRAPPERS[run_.variant]
    chain = [type(inner) for inner in iter_wrappers(env.envs[0])]  # type: ignore[attr-defined]
    if wrapper is None:
        assert not {RewardShapingWrapper, SafetyLayerWrapper} & set(chain)
    else:
        assert chain.index(wrapper) < chain.index(Monitor)
    executed = isinstance(model.replay_buffer, ExecutedActionReplayBuffer)  # type: ignore[attr-defined]
    assert executed == (run_.variant in ("executed", "last"))
    env.close()
    if run_.variant in ("safety_layer", "executed", "last"):
        # Train env, eval env, enjoy and the reload above shared one pre-training: one model, never rewritten
        assert len(before) == 1
        assert [(path, digest(path), path.stat().st_mtime_ns) for path in sorted(run_.cache.glob("*.pt"))] == before
    else:
        assert not models


def iter_wrappers(env: gym.Env) -> list[gym.Env]:
    chain = [env]
    while isinstance(env, gym.Wrapper):
        env = env.env
        chain.append(env)
    return chain


@pytest.mark.parametrize("variant", [*VARIANTS, "executed", "last"])
def test_zoo_train_enjoy(variant: str, zoo_run: Callable[..., ZooRun], monkeypatch: pytest.MonkeyPatch) -> None:
    check_run(zoo_run("ddpg", "Ball1D-v0", variant), monkeypatch)


@pytest.mark.slow
@pytest.mark.parametrize(
    "algo,env_id,variant",
    # The other algorithms and envs with the safety layer (their other variants: test_config, same zoo machinery)
    [("td3", "Ball1D-v0", "safety_layer"), ("sac", "Ball1D-v0", "safety_layer"), ("sac", "Ball1D-v0", "last")]
    + [("ddpg", env_id, "safety_layer") for env_id in envs.ENV_IDS[1:]],
)
def test_zoo_train_enjoy_slow(
    algo: str, env_id: str, variant: str, zoo_run: Callable[..., ZooRun], monkeypatch: pytest.MonkeyPatch
) -> None:
    check_run(zoo_run(algo, env_id, variant), monkeypatch)


def test_safety_layer_run_has_no_violation(zoo_run: Callable[..., ZooRun]) -> None:
    """The layer keeps the ball inside from the first step: every episode runs to the time limit."""
    episodes = zoo.read_zoo_experiment(zoo_run("ddpg", "Ball1D-v0", "safety_layer").exp)
    assert episodes.violations == 0


# ---------------------------------------------------------------------------------------------------- the cache race

RACER = """
import json, sys, time
from pathlib import Path

import gymnasium as gym
import numpy as np

from sb3_safety_layer import envs  # noqa: F401
import sb3_safety_layer.pretraining as model_module
from sb3_safety_layer.wrapper import SafetyLayerWrapper

cache, barrier, name = Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3]
calls = []
pretrain = model_module.pretrain_safety_model


def counted(*args, **kwargs):
    calls.append(time.time())
    result = pretrain(*args, **kwargs)
    time.sleep(1.0)  # the cache file is still missing: without the lock, the other process would train too
    return result


model_module.pretrain_safety_model = counted
(barrier / name).touch()
deadline = time.time() + 120
while len(list(barrier.iterdir())) < 2:
    if time.time() > deadline:
        sys.exit("the other process never reached the barrier")
    time.sleep(0.005)
pretrain_kwargs = {"seed": 0, "n_steps": 3000, "epochs": 3}
env = SafetyLayerWrapper(gym.make("Ball1D-v0"), "auto", pretrain_kwargs=pretrain_kwargs, cache_dir=cache)
obs = np.random.default_rng(0).uniform(-1, 1, (32, 3)).astype(np.float32)
g, _ = env.safety_model.predict(obs)
print(json.dumps({"pretrained": len(calls), "g": np.asarray(g).tolist()}))
"""


def test_cached_pretraining_built_once_by_two_processes(tmp_path: Path) -> None:
    import json

    cache, barrier = tmp_path / "cache", tmp_path / "barrier"
    barrier.mkdir()
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", RACER, str(cache), str(barrier), name],
            env=child_env(cache),
            cwd=tmp_path,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for name in ("a", "b")
    ]
    results = []
    for proc in procs:
        stdout, stderr = proc.communicate(timeout=300)
        assert proc.returncode == 0, stderr[-4000:]
        results.append(json.loads(stdout.strip().splitlines()[-1]))
    # Both asked at once (barrier); one trained, the other waited for the lock and loaded its file
    assert sorted(result["pretrained"] for result in results) == [0, 1]
    assert results[0]["g"] == results[1]["g"]
    assert len(list(cache.glob("*.pt"))) == 1


# ---------------------------------------------------------------------------------------------------- video, plot-zoo


def test_video_gif(zoo_run: Callable[..., ZooRun], tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys) -> None:
    from PIL import Image

    run_ = zoo_run("ddpg", "Ball1D-v0", "safety_layer")
    monkeypatch.setenv("SB3_SAFETY_LAYER_CACHE", str(run_.cache))
    output = tmp_path / "ball.gif"
    args = ["video", "--algo", "ddpg", "--env", "Ball1D-v0", "--folder", str(run_.logs), "--exp-id", "1", "-n", "40"]
    assert main([*args, "--output", str(output)]) == 0
    assert "41 frames" in capsys.readouterr().out
    with Image.open(output) as image:
        assert image.format == "GIF" and image.n_frames > 1 and image.size == (480, 48)
    # Default output: <exp>/videos/final-model-<algo>-<env>.gif
    assert main([*args[:-2], "-n", "3"]) == 0
    assert (run_.exp / "videos" / "final-model-ddpg-Ball1D-v0.gif").is_file()


def test_video_mp4(zoo_run: Callable[..., ZooRun], tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    pytest.importorskip("imageio_ffmpeg")
    run_ = zoo_run("ddpg", "Ball1D-v0", "plain")
    output = tmp_path / "ball.mp4"
    assert main(["video", "--algo", "ddpg", "--env", "Ball1D-v0", "-f", str(run_.logs), "-n", "20", "-o", str(output)]) == 0
    assert output.stat().st_size > 1000 and output.read_bytes()[4:8] == b"ftyp"


def test_video_errors(tmp_path: Path, capsys) -> None:
    assert main(["video", "--algo", "ddpg", "--env", "Ball1D-v0", "-f", str(tmp_path), "--exp-id", "3"]) == 2
    assert "not found" in capsys.readouterr().err
    with pytest.raises(ValueError, match="ending in one of"):
        zoo.write_animation([np.zeros((4, 4, 3), np.uint8)], tmp_path / "x.avi")


def write_monitor(path: Path, rows: list[tuple[float, int, float, float, int]], costs: bool = True) -> None:
    """Write a monitor.csv as SB3's Monitor with ``info_keywords=MONITOR_INFO_KEYWORDS`` does: r, l, t, cost, violations."""
    columns = "r,l,t,episode_cost,episode_violations" if costs else "r,l,t"
    lines = ['#{"t_start": 0, "env_id": "Ball1D-v0"}', columns]
    lines += [",".join(str(value) for value in (row if costs else row[:3])) for row in rows]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")


def test_plot_zoo(tmp_path: Path, capsys) -> None:
    logs = tmp_path / "logs"
    write_monitor(
        logs / "ddpg" / "Ball1D-v0_1" / "0.monitor.csv", [(10, 30, 1.0, 1, 1), (50, 300, 2.0, 0, 0), (5, 9, 3.0, 1, 1)]
    )
    # Two envs: the episodes of both files are merged in order of their end time t
    write_monitor(logs / "ddpg" / "Ball1D-v0_2" / "0.monitor.csv", [(1, 10, 1.0, 1, 1), (3, 10, 3.0, 0, 0)])
    write_monitor(logs / "ddpg" / "Ball1D-v0_2" / "1.monitor.csv", [(2, 10, 2.0, 1, 1)])
    write_monitor(logs / "ddpg" / "Ball3D-v0_1" / "0.monitor.csv", [(1, 10, 1.0, 0, 0)])
    (logs / "ddpg" / "Ball1D-v0_2" / "Ball1D-v0").mkdir()
    (logs / "ddpg" / "Ball1D-v0_2" / "Ball1D-v0" / "args.yml").write_text(yaml.dump({"seed": 7}))
    for exp in ("Ball1D-v0_1", "Ball1D-v0_2"):  # the saved agents: what tells a finished run
        (logs / "ddpg" / exp / "Ball1D-v0.zip").touch()
    # A run without its agent (still training) is skipped
    write_monitor(logs / "ddpg" / "Ball1D-v0_4" / "0.monitor.csv", [(1, 10, 1.0, 0, 0)])
    output, experiments, skipped = zoo.plot_zoo(logs, "ddpg", "Ball1D-v0", tmp_path / "fig.png")
    assert skipped == [logs / "ddpg" / "Ball1D-v0_4"]
    assert output.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert [experiment.label for experiment in experiments] == ["Ball1D-v0_1", "Ball1D-v0_2 (seed 7)"]
    np.testing.assert_array_equal(cumulative_violations(experiments[0].episodes), [1, 1, 2])
    np.testing.assert_array_equal(experiments[1].returns, [1, 2, 3])
    np.testing.assert_array_equal(cumulative_violations(experiments[1].episodes), [1, 2, 2])
    # The command: selected ids, default output next to the algo folders
    assert main(["plot-zoo", "--folder", str(logs), "--algo", "ddpg", "--env", "Ball1D-v0", "--exp-ids", "2", "4"]) == 0
    out = capsys.readouterr().out
    assert "Ball1D-v0_2 (seed 7): 3 episodes, 2 violations" in out and "Ball1D-v0_1" not in out
    assert "Ball1D-v0_4: skipped, no saved agent" in out
    assert main(["plot-zoo", "--folder", str(logs), "--algo", "ddpg", "--env", "Ball1D-v0", "--exp-ids", "4"]) == 2
    assert "no finished RL Zoo experiment" in capsys.readouterr().err
    assert (logs / "ddpg_Ball1D-v0_safety.png").is_file()
    # No run, or a run trained without the cost columns: a clear error
    assert main(["plot-zoo", "--folder", str(logs), "--algo", "td3", "--env", "Ball1D-v0"]) == 2
    write_monitor(logs / "ddpg" / "Ball1D-v0_3" / "0.monitor.csv", [(1, 10, 1.0, 0, 0)], costs=False)
    (logs / "ddpg" / "Ball1D-v0_3" / "Ball1D-v0.zip").touch()
    with pytest.raises(ValueError, match="monitor_kwargs"):
        zoo.plot_zoo(logs, "ddpg", "Ball1D-v0", tmp_path / "fig.png")


def test_plot_zoo_on_zoo_run(zoo_run: Callable[..., ZooRun], tmp_path: Path) -> None:
    run_ = zoo_run("ddpg", "Ball1D-v0", "plain")
    output = tmp_path / "fig.png"
    assert main(["plot-zoo", "--folder", str(run_.logs), "--algo", "ddpg", "--env", "Ball1D-v0", "-o", str(output)]) == 0
    assert output.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_evaluate_a_zoo_run_with_its_layer(zoo_run: Callable[..., ZooRun], monkeypatch: pytest.MonkeyPatch, capsys) -> None:
    run_ = zoo_run("ddpg", "Ball1D-v0", "safety_layer")
    monkeypatch.setenv("SB3_SAFETY_LAYER_CACHE", str(run_.cache))
    args = ["evaluate", "--algo", "ddpg", "--env", "Ball1D-v0", "--zoo-folder", str(run_.logs), "-n", "2"]
    assert main(args) == 0
    summary = capsys.readouterr().out.splitlines()[-1]
    # the run's env_wrapper (the layer) is put back: its steps are counted
    assert summary.startswith("2 episodes: return") and "safety-layer interventions" in summary and "of 600 steps" in summary
