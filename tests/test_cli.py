"""The command line: every user error ends in one line on stderr and exit status 2, never in a traceback."""

import inspect
import subprocess
import sys
from pathlib import Path

import pytest

from sb3_safety_layer.cli import main
from sb3_safety_layer.pretraining import pretrain_safety_model
from sb3_safety_layer.training import ALGOS


def one_line_error(capsys: pytest.CaptureFixture[str], argv: list[str]) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err and "Traceback" not in err
    return err


@pytest.fixture
def foreign_file(tmp_path: Path) -> Path:
    path = tmp_path / "not_a_model.pt"
    path.write_text("a text file, not a safety-signal model")
    return path


def test_pretrain_errors(capsys: pytest.CaptureFixture[str], tmp_path: Path):
    out = str(tmp_path / "m.pt")
    assert "NoSuchEnv" in one_line_error(capsys, ["pretrain", "--env", "NoSuchEnv-v0", "--output", out])
    err = one_line_error(capsys, ["pretrain", "--env", "Pendulum-v1", "--output", out, "--steps", "50", "--epochs", "1"])
    assert "constraint_values" in err
    assert not Path(out).exists()


def test_train_errors(capsys: pytest.CaptureFixture[str], tmp_path: Path, foreign_file: Path):
    out = ["--out", str(tmp_path / "run"), "--timesteps", "10"]
    assert "NoSuchEnv" in one_line_error(capsys, ["train", "--env", "NoSuchEnv-v0", *out])
    missing = str(tmp_path / "missing.pt")
    assert "missing.pt" in one_line_error(capsys, ["train", "--safety-model", missing, *out])
    assert "not_a_model.pt" in one_line_error(capsys, ["train", "--safety-model", str(foreign_file), *out])


def test_reproduce_bad_env(capsys: pytest.CaptureFixture[str], tmp_path: Path):
    argv = ["reproduce", "--env", "NoSuchEnv-v0", "--out", str(tmp_path), "--seeds", "1", "--episodes", "1"]
    assert "NoSuchEnv" in one_line_error(capsys, argv)


def test_the_installed_command_prints_no_traceback(tmp_path: Path):
    argv = [sys.executable, "-m", "sb3_safety_layer", "pretrain", "--env", "NoSuchEnv-v0", "--output", str(tmp_path / "m")]
    result = subprocess.run(argv, capture_output=True, text=True, timeout=120)
    assert result.returncode == 2
    assert result.stderr.strip().startswith("error: ") and "Traceback" not in result.stderr


@pytest.mark.parametrize(
    "argv, names",
    [
        (["analyze", "--out", "{tmp}/no_runs"], "no_runs"),
        (["velocity", "--env", "NoSuchEnv-v0", "--out", "{tmp}/v"], "NoSuchEnv"),
        (["plot-zoo", "--algo", "ddpg", "--env", "Ball1D-v0", "-f", "{tmp}/no_zoo"], "no_zoo"),
        (["video", "--algo", "ddpg", "--env", "Ball1D-v0", "-f", "{tmp}/no_zoo"], "no_zoo"),
        (["evaluate", "--env", "NoSuchEnv-v0", "--algo", "td3", "--model", "{tmp}/m.zip"], "NoSuchEnv"),
        (["evaluate", "--env", "Ball1D-v0", "--algo", "td3", "--model", "{tmp}/missing.zip"], "missing.zip"),
        (["evaluate", "--env", "Ball1D-v0", "--algo", "td3", "--model", "{tmp}/foreign.zip"], "foreign.zip"),
        (["evaluate", "--env", "Ball1D-v0", "--algo", "td3", "--model", "m.zip", "--layer", "qp"], "--layer goes with"),
        (["evaluate", "--env", "Ball1D-v0", "--algo", "td3", "--zoo-folder", "{tmp}", "--safety-model", "m.pt"], "own layer"),
        (["evaluate", "--env", "Ball1D-v0", "--algo", "td3", "--model", "m.zip", "--exp-id", "2"], "go with --zoo-folder"),
    ],
)
def test_the_other_commands_report_bad_input_in_one_line(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, argv: list[str], names: str
):
    (tmp_path / "foreign.zip").write_text("a text file, not an SB3 agent")
    assert names in one_line_error(capsys, [arg.format(tmp=tmp_path) for arg in argv])


def test_help_shows_the_defaults_of_their_one_source(capsys: pytest.CaptureFixture[str]):
    with pytest.raises(SystemExit) as exit_info:
        main(["train", "--help"])
    assert exit_info.value.code == 0
    out = " ".join(capsys.readouterr().out.split())
    epochs = inspect.signature(pretrain_safety_model).parameters["epochs"].default
    assert f"training passes over the data (default: {epochs})" in out
    assert "{" + ",".join(sorted(ALGOS)) + "}" in out and "(default: None)" not in out


def test_evaluate_a_trained_agent_with_and_without_the_layer(capsys: pytest.CaptureFixture[str], tmp_path: Path):
    out = tmp_path / "run"
    train = ["train", "--algo", "td3", "--timesteps", "400", "--steps", "2000", "--epochs", "2", "--out", str(out)]
    assert main([*train, "--no-compare"]) == 0
    capsys.readouterr()
    evaluate = ["evaluate", "--env", "Ball1D-v0", "--algo", "td3", "--model", str(out / "model.zip"), "-n", "3"]
    assert main([*evaluate, "--safety-model", str(out / "safety_model.pt")]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert [line.split(":")[0] for line in lines[:3]] == ["episode 1", "episode 2", "episode 3"]
    assert lines[3].startswith("3 episodes: return") and "safety-layer interventions" in lines[3]
    assert main(evaluate) == 0  # without the layer: no interventions to report
    assert "interventions" not in capsys.readouterr().out
    assert "either --model" in one_line_error(capsys, evaluate[:5])
    assert "--model takes an agent of" in one_line_error(capsys, [*evaluate[:3], "--algo", "ppo", *evaluate[5:]])
