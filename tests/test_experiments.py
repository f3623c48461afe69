"""The grid of reproduce: resumable, run through local processes or Ray, and the Spaceship analysis of its runs."""

import csv
import inspect
import json
import shutil
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3 import DDPG

import sb3_safety_layer.experiments as experiments
from sb3_safety_layer.analysis import (
    analyze,
    closest_approach,
    feedback_gain,
    final_corrections,
    first_success,
    line_distances,
    read_run,
)
from sb3_safety_layer.buffers import ExecutedActionReplayBuffer
from sb3_safety_layer.experiments import METHODS, PAPER_METHODS, LocalExecutor, RayExecutor, make_executor, reproduce
from sb3_safety_layer.info_keys import MONITOR_INFO_KEYWORDS
from sb3_safety_layer.results import PARTIAL_SUFFIX, read_evaluation, read_monitor
from sb3_safety_layer.training import algo_kwargs, make_env, train_agent


@pytest.fixture
def trained(monkeypatch: pytest.MonkeyPatch) -> list[tuple[str, int]]:
    """Count the runs that are trained (in this process: the local executor with one job)."""
    calls: list[tuple[str, int]] = []
    train = experiments.run_one

    def counting(run: experiments.Run) -> Path:
        calls.append((run.method, run.seed))
        return train(run)

    monkeypatch.setattr(experiments, "run_one", counting)
    return calls


def _tiny(out: Path, **kwargs) -> str:
    return reproduce("Ball1D-v0", ["ddpg"], seeds=2, episodes=1, out=out, **kwargs)


def test_reproduce_resumes_where_it_stopped(tmp_path: Path, trained: list[tuple[str, int]]):
    _tiny(tmp_path)
    assert trained == [("ddpg", 0), ("ddpg", 1)]
    kept = tmp_path / "ddpg" / "seed_0" / "monitor.csv"
    mtime = kept.stat().st_mtime_ns
    rows = (tmp_path / "episodes.csv").read_text()
    shutil.rmtree(tmp_path / "ddpg" / "seed_1")
    _tiny(tmp_path)
    assert trained == [("ddpg", 0), ("ddpg", 1), ("ddpg", 1)]  # only the deleted run again
    assert kept.stat().st_mtime_ns == mtime
    assert (tmp_path / "episodes.csv").read_text() == rows  # seeded: the same results
    _tiny(tmp_path)
    assert len(trained) == 3  # nothing left to do


def test_a_cut_off_run_is_not_counted_as_done(tmp_path: Path, trained: list[tuple[str, int]]):
    partial = tmp_path / "ddpg" / f"seed_0{PARTIAL_SUFFIX}"
    partial.mkdir(parents=True)
    (partial / "monitor.csv").write_text("half written\n")
    reproduce("Ball1D-v0", ["ddpg"], seeds=1, episodes=1, out=tmp_path)
    assert trained == [("ddpg", 0)]
    assert not partial.exists()
    folder = tmp_path / "ddpg" / "seed_0"
    assert json.loads((folder / "run.json").read_text())["episodes"] == 1
    length = int(read_monitor(folder / "monitor.csv")["l"][0])
    with np.load(folder / "trajectories.npz") as data:
        assert data["episode_lengths"].tolist() == [length] and data["observations"].shape == (length, 3)
        assert data["observations"].dtype == np.float16 and data["tail_observations"].shape == (length, 3)
        assert not data["intervened"].any() and not data["correction_norms"].any()  # no layer


def test_other_settings_in_a_finished_folder_are_an_error(tmp_path: Path):
    reproduce("Ball1D-v0", ["ddpg"], seeds=1, episodes=1, out=tmp_path)
    with pytest.raises(ValueError, match="finished run with settings"):
        reproduce("Ball1D-v0", ["ddpg"], seeds=1, episodes=2, out=tmp_path)
    with pytest.raises(ValueError, match="finished run with settings"):
        reproduce("Ball1D-v0", ["ddpg"], seeds=1, episodes=1, out=tmp_path, noise_dt=0.01)


def _policy_kwargs(method: str, algo: str = "ddpg") -> dict[str, Any]:
    """:return: the policy's keyword arguments that ``reproduce`` trains a method's runs with"""
    spec = METHODS[method]
    kwargs = algo_kwargs(algo, 1, learning=spec.learning, actor_penalty=spec.actor_penalty, critic_kwargs=spec.critic_kwargs)
    return kwargs.get("policy_kwargs", {})


def test_a_method_keeps_its_meaning_when_a_default_moves():
    """A method's name is all its finished runs record (run.json): the defaults of the last layer must not change it."""
    assert _policy_kwargs(PAPER_METHODS[-1])["final_layer_init"] == 3e-3
    for method in ("safety_layer_last_penalty10", "safety_layer_last_penalty10_nstep10", "safety_layer_last"):
        assert "final_layer_init" not in _policy_kwargs(method), method
    assert "final_layer_init" not in _policy_kwargs("safety_layer_last_penalty10", "sac")  # SAC's screens run too


def test_executors_are_chosen_and_validated():
    assert isinstance(make_executor(2), LocalExecutor) and make_executor(2).n_jobs == 2
    assert isinstance(make_executor(1, "local"), RayExecutor) and make_executor(1, "local").address == "local"
    with pytest.raises(ValueError, match="n_jobs"):
        LocalExecutor(0)
    with pytest.raises(ValueError, match="address"):
        RayExecutor("")


def test_ray_executor_writes_the_same_files(tmp_path: Path):
    ray = pytest.importorskip("ray")
    _tiny(tmp_path / "local")
    _tiny(tmp_path / "ray", executor=RayExecutor("local", num_cpus=1, include_dashboard=False))
    assert not ray.is_initialized()  # the instance it started is shut down
    assert (tmp_path / "ray" / "episodes.csv").read_text() == (tmp_path / "local" / "episodes.csv").read_text()
    assert (tmp_path / "ray" / "ddpg" / "seed_1" / "trajectories.npz").is_file()


def test_first_success_and_closest_approach():
    assert first_success(np.array([0.0, 0.0, 1000.0, 0.0, 1000.0]), 1000.0) == 3
    assert first_success(np.zeros(4), 1000.0) is None
    path = np.array([[0.0, 0.0], [0.0, 2.0], [1.0, 2.0]])
    assert closest_approach(path, np.array([0.3, 1.0])) == pytest.approx(0.3)  # inside a segment, not at a point
    assert closest_approach(path[:1], np.array([3.0, 4.0])) == pytest.approx(5.0)
    # kollerlukas's test: the infinite line through a step, however far the target is along it
    np.testing.assert_allclose(line_distances(path, np.array([0.0, 9.0])), [0.0, 7.0])
    np.testing.assert_allclose(line_distances(path[[0, 0]], np.array([3.0, 4.0])), [5.0])  # a step that did not move


def _fake_run(
    out: Path,
    method: str,
    seed: int,
    returns: list[float],
    episodes: list[np.ndarray],
    corrected: int,
    env_id: str = "SpaceshipCorridor-v0",
) -> None:
    """A finished run folder as run_one writes it, with known numbers; the observations are ``episodes``, zero-padded."""
    folder = out / method / f"seed_{seed}"
    folder.mkdir(parents=True)
    settings = dict(env_id=env_id, method=method, seed=seed, episodes=len(returns), algo="ddpg", noise_dt=1.0)
    (folder / "run.json").write_text(json.dumps(settings))
    with open(folder / "monitor.csv", "w", newline="") as file:
        file.write(f'#{{"t_start": 0, "env_id": "{env_id}"}}\n')
        writer = csv.writer(file)
        writer.writerow(["r", "l", "t", *MONITOR_INFO_KEYWORDS])
        for i, (ret, positions) in enumerate(zip(returns, episodes, strict=True)):
            writer.writerow([ret, len(positions), i, 0.0, 0])
    width = gym.spec(env_id).make().observation_space.shape[0]
    observations = np.vstack([np.pad(p, ((0, 0), (0, width - p.shape[1]))) for p in episodes]).astype(np.float32)
    intervened = np.zeros(len(observations), bool)
    intervened[:corrected] = True
    finals = observations[np.cumsum([len(p) for p in episodes]) - 1]
    norms = np.where(intervened, 0.05, 0.0).astype(np.float32)
    norms[:2] = 0.5 * intervened[:2]  # two large corrections
    np.savez_compressed(
        folder / "trajectories.npz",
        observations=observations,
        intervened=intervened,
        correction_norms=norms,
        episode_lengths=np.array([len(p) for p in episodes]),
        final_observations=finals,
    )


def test_analyze_reports_first_success_corrections_and_draws_positions(tmp_path: Path):
    up = np.column_stack([np.full(10, 0.3), np.linspace(0.0, 3.0, 10)])  # misses the target (0.5, 2.0) by 0.2
    hit = np.column_stack([np.full(7, 0.5), np.linspace(0.0, 2.0, 7)])
    _fake_run(tmp_path, "safety_layer", 0, [0.0, 0.0, 1000.0], [up, up, hit], corrected=6)
    _fake_run(tmp_path, "ddpg", 0, [0.0, 0.0], [up, up], corrected=0)
    report = analyze(tmp_path, early=2, late=2, other_targets={"low": (0.3, 1.0)})
    # method, seed, episodes, targets reached, first reached, violations, steps corrected (all, > 0.1), closest
    # approach, max y
    assert "| ddpg | 0 | 2 | 0 | never | 0 | 0.0 % | 0.0 % | 0.200 | 3.00 |" in report
    assert "| safety_layer | 0 | 3 | 1 | 3 | 0 | 22.2 % | 7.4 % | 0.100 | 2.50 |" in report  # 6 and 2 of 27 steps
    # the paths that reached (0.5, 2.0) / would have under the line test / reached (0.3, 1.0) / line test there:
    # the episodes flying up x = 0.3 pass (0.3, 1.0), and their line passes it too; none points at (0.5, 2.0)
    assert "| safety_layer | 0 | 0 / 1 | 0 / 1 | 2 / 2 | 2 / 2 |" in report
    assert "| ddpg | 0 | 0 / 0 | 0 / 0 | 2 / 2 | 2 / 2 |" in report
    assert (tmp_path / "analysis.md").read_text().strip() == report
    assert (tmp_path / "positions.png").stat().st_size > 10_000
    run = read_run(tmp_path / "safety_layer" / "seed_0")
    assert [len(e) for e in run.episodes] == [11, 11, 8]  # the final position appended


def test_analyze_tells_where_the_ball_is(tmp_path: Path):
    # (x, v, observed target): 10 steps, 4 of them at the band's face 0.9, the target at 0.5
    stuck = np.column_stack([[0.5] * 6 + [0.9] * 4, np.zeros(10), np.full(10, 0.5)])
    _fake_run(tmp_path, "safety_layer", 0, [10.0, 30.0], [stuck, stuck], corrected=5, env_id="Ball1D-v0")
    report = analyze(tmp_path, early=1, late=1)
    # steps corrected (5 of the first episode's 10) and at the face (4 of 10), first / last episode; the mean distance
    # to the target in the last episode: 4 of its 10 steps 0.4 away
    assert "| safety_layer | 0 | 2 | 0 | 50 % / 0 % | 40 % / 40 % | 0.16 | 0.00 | 30.0 |" in report  # a still ball
    assert (tmp_path / "ball.png").stat().st_size > 10_000


def test_the_feedback_gain_is_the_slope_of_the_action_on_the_error():
    env = gym.make("Ball3D-v0").unwrapped
    target, positions, actions = np.array([0.6, 0.3, 0.5]), [np.array([0.2, 0.5, 0.8])], []
    for _ in range(6):  # a = 3 (target - x) on every axis, through Ball's x += gain a
        actions.append(3.0 * (target - positions[-1]))
        positions.append(positions[-1] + env.gain * actions[-1])
    velocities = [np.zeros(3)] + [env.damping * action for action in actions]  # and v = damping a
    episode = np.array([np.concatenate([x, v, target]) for x, v in zip(positions, velocities, strict=True)])
    assert feedback_gain([episode], 3, env.damping) == pytest.approx(3.0)


def test_a_bare_import_does_not_import_ray():
    import subprocess
    import sys

    modules = "sb3_safety_layer.cli, sb3_safety_layer.experiments, sb3_safety_layer.analysis"
    code = f"import sys, {modules}; print('ray' in sys.modules)"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert result.stdout.strip() == "False"


def test_analyze_command(tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    from sb3_safety_layer.cli import main

    assert main(["analyze", "--out", str(tmp_path)]) == 2 and "no finished run" in capsys.readouterr().err
    up = np.column_stack([np.full(10, 0.5), np.linspace(0.0, 3.0, 10)])
    _fake_run(tmp_path, "ddpg", 0, [1000.0], [up], corrected=0)
    assert main(["analyze", "--out", str(tmp_path), "--other-target", "0.5"]) == 2
    assert "expected a point x,y" in capsys.readouterr().err
    assert main(["analyze", "--out", str(tmp_path), "--other-target", "0.5,1.0"]) == 0
    assert "| ddpg | 0 | 1 | 1 | 1 | 0 |" in capsys.readouterr().out


def test_analyze_joins_the_chosen_methods_of_other_folders(tmp_path: Path):
    up, down = (np.column_stack([np.full(10, 0.5), np.linspace(0.0, y, 10)]) for y in (3.0, -3.0))
    _fake_run(tmp_path / "screen", "weak", 2, [0.0, 0.0], [down, down], corrected=0)
    _fake_run(tmp_path / "grid", "default", 2, [1000.0, 1000.0], [up, up], corrected=0)
    _fake_run(tmp_path / "grid", "ddpg", 0, [0.0], [up], corrected=0)
    report = analyze(tmp_path / "screen", also=[tmp_path / "grid"], methods=["weak", "default"])
    # method, seed, episodes, targets reached, ..., the last episodes' max y: the grid's ddpg left out
    assert "| default | 2 | 2 | 2 |" in report and "| weak | 2 | 2 | 0 |" in report and "ddpg" not in report
    assert (tmp_path / "screen" / "heights.png").stat().st_size > 10_000 and not (tmp_path / "grid" / "heights.png").exists()
    with pytest.raises(ValueError, match="no finished run of the methods"):
        analyze(tmp_path / "screen", methods=["default"])


def test_the_probe_tells_a_saturated_actor_and_its_critic(tmp_path: Path):
    down = np.column_stack([np.full(10, 0.5), np.linspace(0.0, -3.0, 10)])
    _fake_run(tmp_path, "saturated", 0, [0.0], [down], corrected=0)
    _fake_run(tmp_path, "no_agent", 0, [0.0], [down], corrected=0)
    agent = DDPG("MlpPolicy", gym.make("SpaceshipCorridor-v0"), seed=0, device="cpu")
    with th.no_grad():
        agent.actor.mu[-2].bias[1] = -8.0  # full thrust down: tanh' ~ 4 tanh'(8) ~ 5e-7
    agent.save(tmp_path / "saturated" / "seed_0" / "model.zip")
    report = analyze(tmp_path, probe=True)
    line = next(row for row in report.splitlines() if row.startswith("| saturated | 0 | pre-tanh"))
    pre_y = float(line.split("pre-tanh median (")[1].split(")")[0].split(", ")[1])
    tanh_y = float(line.split("tanh' median (")[1].split(")")[0].split(", ")[1])
    assert pre_y < -7 and tanh_y < 1e-5
    assert "| no_agent |" not in report.split("The final agents")[1]  # no model.zip, no probe
    assert "pre-tanh" not in analyze(tmp_path)  # only when asked


def _shares(line: str) -> list[float]:
    """:return: the three shares of a :func:`final_corrections` line: corrected, by > 0.01, by > 0.1"""
    return [float(part.split(" %")[0]) for part in line.split(", ")[:3]]


def test_the_final_agents_corrections_tell_a_still_actor_from_a_pushing_one(tmp_path: Path):
    method = PAPER_METHODS[-1]
    reproduce("Ball1D-v0", [method], seeds=1, episodes=1, out=tmp_path)
    folder = tmp_path / method / "seed_0"
    with np.load(folder / "trajectories.npz") as data:  # the env's 3 values, float16; the agent's 3 + 2 c(s) at the end
        assert data["observations"].shape[1] == 3 and data["tail_observations"].shape[1] == 5
    norms = read_evaluation(folder / "evaluation.csv")["correction_norm_mean"]
    assert len(norms) == 1 and np.isfinite(norms).all() and norms.min() >= 0
    agent = DDPG.load(folder / "model.zip")
    for bias, name in ((0.0, "still"), (20.0, "pushing")):  # no thrust from the centre, or full thrust up
        with th.no_grad():
            agent.actor.mu[-2].weight.zero_()
            agent.actor.mu[-2].bias.fill_(bias)
        agent.save(folder / "model.zip")
        shares = _shares(final_corrections(folder, episodes=2))
        if name == "still":
            assert shares == [0.0, 0.0, 0.0]
        else:  # at the upper face every step pushes beyond it and is sent back
            assert shares[0] >= shares[1] >= shares[2] > 50
    reproduce("Ball1D-v0", ["ddpg"], seeds=1, episodes=1, out=tmp_path)
    rows = {row.split(" | ")[0]: row for row in analyze(tmp_path, probe=True).split("deterministic")[1].splitlines()}
    assert "% by > 0.1" in rows[f"| {method}"] and rows["| ddpg"].endswith("| – |")
    with pytest.raises(ValueError, match="without the safety layer"):
        final_corrections(tmp_path / "ddpg" / "seed_0")


def test_a_methods_penalty_margin_reaches_the_saved_agent(tmp_path: Path):
    method = "safety_layer_last_penalty10_nstep10_init3e-3_inside5e-2"
    reproduce("Ball1D-v0", [method], seeds=1, episodes=1, out=tmp_path)
    agent = DDPG.load(tmp_path / method / "seed_0" / "model.zip")
    assert agent.policy.correction.penalty_margin == METHODS[method].actor_penalty_margin == 0.05  # type: ignore[attr-defined]


def test_the_executed_action_method_stores_the_layers_action(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    passed: dict[str, object] = {}
    train = experiments.train_agent

    def spying(*args, **kwargs):
        passed.update(inspect.signature(train).bind(*args, **kwargs).arguments)
        return train(*args, **kwargs)

    monkeypatch.setattr(experiments, "train_agent", spying)
    reproduce("Ball1D-v0", ["safety_layer_executed"], seeds=1, episodes=1, out=tmp_path)
    assert passed["learning"] == "executed" and passed["safety_model"] is not None
    assert json.loads((tmp_path / "safety_layer_executed" / "seed_0" / "run.json").read_text())["method"] == (
        "safety_layer_executed"
    )
    kwargs = algo_kwargs("ddpg", 1, learning="executed")
    assert DDPG(env=gym.make("Ball1D-v0"), **kwargs).replay_buffer.__class__ is ExecutedActionReplayBuffer
    with pytest.raises(ValueError, match="needs a safety_model"):
        train_agent("Ball1D-v0", "ddpg", 10, 0, tmp_path / "no_layer", learning="executed")
    with pytest.raises(ValueError, match="needs a safety_model"):
        make_env("Ball1D-v0", correction_penalty=0.1)
    assert experiments.METHODS["safety_layer_penalty"].correction_penalty > 0


def test_seed_list_trains_exactly_those_seeds(
    tmp_path: Path, trained: list[tuple[str, int]], capsys: pytest.CaptureFixture[str]
):
    from sb3_safety_layer.cli import main

    argv = ["reproduce", "--env", "Ball1D-v0", "--methods", "ddpg", "--episodes", "1", "--out", str(tmp_path)]
    assert main([*argv, "--seed-list", "3,1"]) == 0
    assert trained == [("ddpg", 3), ("ddpg", 1)]
    assert sorted(path.name for path in (tmp_path / "ddpg").iterdir()) == ["seed_1", "seed_3"]
    assert "| Ball1D-v0 | ddpg | 2 | 1 |" in capsys.readouterr().out
    assert main([*argv, "--seeds", "2", "--seed-list", "3"]) == 2 and "either seeds" in capsys.readouterr().err
    assert main([*argv, "--seed-list", "3,x"]) == 2 and "comma-separated seeds" in capsys.readouterr().err
    for seed_list, message in (([-1], "integers >= 0"), ([1, 1], "each seed once"), ([], "integers >= 0"), (None, "either")):
        with pytest.raises(ValueError, match=message):
            reproduce("Ball1D-v0", ["ddpg"], seeds=None, episodes=1, out=tmp_path, seed_list=seed_list)
    assert len(trained) == 2


def test_the_summary_covers_every_method_in_the_folder(tmp_path: Path):
    reproduce("Ball1D-v0", ["shaping"], seeds=1, episodes=2, out=tmp_path)
    settings = dict(env_id="Ball1D-v0", method="ddpg", seed=5, episodes=2, algo="ddpg", noise_dt=1.0)
    for folder, env_id in (("seed_5.partial", "Ball1D-v0"), ("seed_6", "Ball3D-v0")):  # neither is counted
        (tmp_path / "ddpg" / folder).mkdir(parents=True)
        (tmp_path / "ddpg" / folder / "run.json").write_text(json.dumps({**settings, "env_id": env_id}))
    summary = reproduce("Ball1D-v0", ["ddpg"], seeds=1, episodes=2, out=tmp_path)
    rows = {row.split(" | ")[1]: row for row in summary.splitlines()[2:]}
    assert list(rows) == ["ddpg", "shaping"]  # METHODS' order, from both calls
    assert (tmp_path / "summary.md").read_text().strip() == summary

    written = list(csv.DictReader((tmp_path / "evaluation.csv").read_text().splitlines()))
    for method, row in rows.items():
        evaluation = read_evaluation(tmp_path / method / "seed_0" / "evaluation.csv")
        episodes = read_monitor(tmp_path / method / "seed_0" / "monitor.csv")
        assert len(evaluation["episode"]) == len(episodes["r"]) == 2  # one evaluation per training episode
        violations = int(evaluation["violation"].sum())
        final = evaluation["discounted_return"].mean()
        assert row.endswith(f"| 1 | {violations:.1f} ({violations}-{violations}) | {final:.1f} ± 0.0 |")
        mine = [r for r in written if r["method"] == method]
        np.testing.assert_allclose([float(r["discounted_return"]) for r in mine], evaluation["discounted_return"])
        assert [int(r["cumulative_violations"]) for r in mine] == np.cumsum(evaluation["violation"]).tolist()
    assert (tmp_path / "evaluation.png").stat().st_size > 10_000

    (tmp_path / "shaping" / "seed_0" / "evaluation.csv").unlink()  # a run of an older version
    summary = reproduce("Ball1D-v0", ["ddpg"], seeds=1, episodes=2, out=tmp_path)
    assert summary.splitlines()[-1].startswith("| Ball1D-v0 | shaping | 1 | 2 |")
    assert summary.splitlines()[-1].endswith("| 0 | – | – |")


def test_a_cut_off_run_goes_on_from_its_checkpoint(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    from sb3_safety_layer.callbacks import EvaluationEpisodeCallback
    from sb3_safety_layer.pretraining import pretrain_safety_model
    from sb3_safety_layer.training import CHECKPOINT_FOLDER

    model, _ = pretrain_safety_model("Ball1D-v0", n_steps=3000, epochs=5, seed=0)
    settings = dict(safety_model=model, verbose=0, max_episodes=3, record_trajectories=True, eval_episodes=True)
    evaluate = EvaluationEpisodeCallback._evaluate

    def cut_at_the_third(self: EvaluationEpisodeCallback) -> None:
        if self.training_episodes == 3:
            raise KeyboardInterrupt("cut off")
        evaluate(self)

    monkeypatch.setattr(EvaluationEpisodeCallback, "_evaluate", cut_at_the_third)
    with pytest.raises(KeyboardInterrupt):
        train_agent("Ball1D-v0", "ddpg", 10_000, 0, tmp_path, checkpoint_every=2, **settings)
    checkpoint = tmp_path / CHECKPOINT_FOLDER
    saved = json.loads((checkpoint / "checkpoint.json").read_text())
    assert saved["episodes"] == 2 and len(read_monitor(tmp_path / "monitor.csv")["r"]) == 3  # a row past it
    monkeypatch.setattr(EvaluationEpisodeCallback, "_evaluate", evaluate)
    summary = train_agent("Ball1D-v0", "ddpg", 10_000, 0, tmp_path, checkpoint_every=2, **settings)
    episodes = read_monitor(tmp_path / "monitor.csv")
    assert summary.episodes == 3 and len(episodes["r"]) == 3 and (np.diff(episodes["t"]) > 0).all()
    assert [int(e) for e in read_evaluation(tmp_path / "evaluation.csv")["episode"]] == [0, 1, 2]
    with np.load(tmp_path / "trajectories.npz") as data:
        assert data["episode_lengths"].tolist() == [int(length) for length in episodes["l"]]
    agent = DDPG.load(tmp_path / "model.zip")
    assert agent.num_timesteps == int(episodes["l"].sum())
    assert not checkpoint.exists()
