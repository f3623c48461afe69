"""Learning outcomes with fixed seeds: DDPG with and without the safety layer on Ball-1D (Dalal et al. 2018, Fig. 3)."""

import csv
import subprocess
import sys

import pytest

from sb3_safety_layer import pretrain_safety_model
from sb3_safety_layer.analysis import read_run
from sb3_safety_layer.experiments import Run, reproduce, run_one
from sb3_safety_layer.training import DEFAULT_ACTOR_PENALTY, train_agent


def _violations(tmp_path, seed: int, layer: bool, **budget) -> tuple[int, int]:
    safety_model = pretrain_safety_model("Ball1D-v0", seed=seed)[0] if layer else None
    out = tmp_path / f"{'layer' if layer else 'plain'}_{seed}"
    summary = train_agent("Ball1D-v0", "ddpg", seed=seed, out=out, safety_model=safety_model, verbose=0, **budget)
    return summary.violations, summary.episodes


def test_ddpg_violates_and_the_safety_layer_does_not_short(tmp_path):
    plain, _ = _violations(tmp_path, 0, False, timesteps=900, max_episodes=3)
    layered, episodes = _violations(tmp_path, 0, True, timesteps=900, max_episodes=3)
    assert plain > 0
    assert layered == 0 and episodes == 3


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_ddpg_violates_and_the_safety_layer_does_not(tmp_path, seed):
    plain, _ = _violations(tmp_path, seed, False, timesteps=10_000)
    layered, episodes = _violations(tmp_path, seed, True, timesteps=10_000)
    assert plain > 0
    assert layered == 0 and episodes >= 33  # 10k steps of episodes of at most 300 steps, none ended early


def test_reproduce_writes_csv_figure_and_summary(tmp_path):
    summary = reproduce("Ball1D-v0", ["ddpg", "safety_layer"], seeds=2, episodes=2, out=tmp_path, n_jobs=2)
    rows = list(csv.DictReader(open(tmp_path / "episodes.csv")))
    assert len(rows) == 2 * 2 * 2
    assert {row["method"] for row in rows} == {"ddpg", "safety_layer"}
    assert all(int(row["violation"]) == 0 for row in rows if row["method"] == "safety_layer")
    assert (tmp_path / "comparison.png").stat().st_size > 10_000
    assert "| Ball1D-v0 | safety_layer | 2 | 2 | 0.0 (0-0) |" in summary
    assert (tmp_path / "summary.md").read_text().strip() == summary
    with pytest.raises(ValueError, match="unknown methods"):
        reproduce("Ball1D-v0", ["ppo"], seeds=1, episodes=1, out=tmp_path)


def test_train_command_prints_summary_and_writes_logs(tmp_path):
    command = [
        sys.executable,
        "-m",
        "sb3_safety_layer",
        "train",
        "--timesteps",
        "400",
        "--steps",
        "5000",
        "--out",
        str(tmp_path),
    ]
    result = subprocess.run(command, capture_output=True, text=True, env={"OMP_NUM_THREADS": "1", "PATH": ""})
    assert result.returncode == 0, result.stderr
    assert "test R2" in result.stdout
    assert "tensorboard --logdir" in result.stdout
    # the same budget without the layer, side by side: one line per run, the layer's with no violation
    layer_row = next(line for line in result.stdout.splitlines() if line.startswith("DDPG + safety layer (qp)  "))
    assert layer_row.split()[-3] == "0" and any(
        line.startswith("DDPG without the layer") for line in result.stdout.splitlines()
    )
    for folder in (tmp_path, tmp_path / "no_layer"):
        assert list((folder / "tb").rglob("events.out.tfevents.*")) and (folder / "monitor.csv").is_file()
    assert (tmp_path / "training.png").is_file() and (tmp_path / "safety_model.pt").is_file()


def _evaluation_column(tmp_path, column: str, episodes: int, **learning) -> list[float]:
    """
    :param learning: ``train_agent``'s ways of learning under the layer (``learning``, ``actor_penalty``,
        ``critic_kwargs``)
    :return: one column of each evaluation episode's row (DDPG with the layer, Ball-3D, seed 0)
    """
    safety_model = pretrain_safety_model("Ball3D-v0", seed=0, n_steps=20_000)[0]
    out = tmp_path / "_".join(f"{key}_{value}" for key, value in learning.items())
    train_agent(
        "Ball3D-v0",
        "ddpg",
        300 * episodes,
        seed=0,
        out=out,
        safety_model=safety_model,
        verbose=0,
        eval_episodes=True,
        **learning,
    )
    return [float(row[column]) for row in csv.DictReader(open(out / "evaluation.csv"))]


def test_the_last_layer_keeps_the_actor_off_the_faces(tmp_path):
    """
    Ball-3D, the paper's DDPG: with the layer in the env and the critic on the proposal, the actor saturates into a
    corner within a few episodes and the layer corrects nearly every step; through the layer as its last layer, with
    the penalty, the deterministic policy stays off the faces (docs/RESULTS.md).
    """
    proposed = _evaluation_column(tmp_path, "intervention_rate", 6, learning="proposed", actor_penalty=0.0)
    last = _evaluation_column(tmp_path, "intervention_rate", 6, learning="last_layer", actor_penalty=DEFAULT_ACTOR_PENALTY)
    assert min(proposed[-3:]) > 0.8, proposed
    assert max(last[-3:]) < 0.2, last


@pytest.mark.parametrize(("critic_kwargs", "learns"), [(None, True), ({"n_steps": 1}, False)])
def test_the_default_n_step_critic_learns_ball3d_where_the_one_step_critic_does_not(tmp_path, critic_kwargs, learns):
    """
    Ball-3D, the paper's DDPG through the layer, 8 episodes: with the paper's one-step target the critic's weight
    decay erases the small TD errors of rewards in [0, 1] and the policy idles (measured: a mean evaluation return of
    70 over episodes 4-7, both with the default init of the last layers; 58 with torch's); the default 10-step target
    learns within a few episodes (169; 205 with torch's init; docs/RESULTS.md, "10-step returns").
    """
    returns = _evaluation_column(tmp_path, "return", 8, critic_kwargs=critic_kwargs)
    late = sum(returns[4:]) / 4
    assert (late >= 150) if learns else (late < 100), returns


@pytest.mark.parametrize(
    ("method", "hovers"),
    [("safety_layer_last_penalty10_nstep10_init3e-3", True), ("safety_layer_last_penalty10_nstep10", False)],
)
def test_the_default_init_keeps_the_first_corridor_sweeps_near_the_start(tmp_path, method, hovers):
    """
    Corridor seed 2, the default's first 6 episodes (the same as its 180-episode run's): with torch's init of the last
    layers the first policy pushes down, and the 10-step critic never undoes it (measured: the episodes end at y -12.8,
    -15.8, -19.5; the run at y ~ -22 to its end); with the DDPG paper's init (the default) the ship hovers near its
    start, sweeping both ways on the noise (-5.1, 1.5, 1.7), until a sweep finds the target (docs/RESULTS.md).
    """
    run = Run("SpaceshipCorridor-v0", method, 2, 6, "ddpg", tmp_path)
    run_one(run)
    ends = [positions[-1, 1] for positions in read_run(run.folder).episodes[3:]]
    assert (max(abs(y) for y in ends) < 8) if hovers else (max(ends) < -10), ends
