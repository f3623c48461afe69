"""The command line: every user error ends in one line on stderr and exit status 2, never in a traceback."""

import inspect
import json
import subprocess
import sys
from pathlib import Path

import pytest

from sb3_safety_layer.cli import main
from sb3_safety_layer.model import SafetySignalModel
from sb3_safety_layer.pretraining import pretrain_safety_model
from sb3_safety_layer.results import read_monitor
from sb3_safety_layer.save_util import read_model_file
from sb3_safety_layer.training import ALGOS


def one_line_error(capsys: pytest.CaptureFixture[str], argv: list[str]) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err and "Traceback" not in err
    assert not err.lower().startswith("error: error")  # SB3's loader starts its messages with "Error: "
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
    assert "constraint_values" in err and "ConstraintWrapper" in err and "--constraint-fn module:function" in err
    assert not Path(out).exists()


def test_train_errors(capsys: pytest.CaptureFixture[str], tmp_path: Path, foreign_file: Path):
    out = ["--out", str(tmp_path / "run"), "--timesteps", "10"]
    assert "NoSuchEnv" in one_line_error(capsys, ["train", "--env", "NoSuchEnv-v0", *out])
    missing = str(tmp_path / "missing.pt")
    assert "missing.pt" in one_line_error(capsys, ["train", "--safety-model", missing, *out])
    assert "not_a_model.pt" in one_line_error(capsys, ["train", "--safety-model", str(foreign_file), *out])


def test_train_passes_on_the_critic_flags_it_is_given(monkeypatch: pytest.MonkeyPatch, tmp_path: Path):
    """Flags not given leave the defaults to ``algo_kwargs`` (10 steps and the DDPG paper's init under the last layer)."""
    seen: list[dict | None] = []

    def train_agent(*args, **kwargs):
        seen.append(kwargs.get("critic_kwargs"))
        raise ValueError("stop after the first run's arguments")

    monkeypatch.setattr("sb3_safety_layer.training.train_agent", train_agent)
    argv = ["train", "--layer", "none", "--out", str(tmp_path)]
    for flags in ([], ["--final-layer-init", "none"], ["--final-layer-init", "0.01", "--n-steps", "3"]):
        assert main([*argv, *flags]) == 2
    assert seen == [None, {"final_layer_init": None}, {"n_steps": 3, "final_layer_init": 0.01}]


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
        (["pretrain", "--env", "Pendulum-v1", "--output", "{tmp}/m.pt", "--constraint-fn", "no_such_module:f"], "no_such"),
        # below learning_starts every step is a random action: two random runs compared without a word
        (["velocity", "--steps", "3000", "--out", "{tmp}/v"], "learning_starts 10000"),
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


def test_help_is_plain_text_and_imports_neither_torch_nor_sb3():
    script = (
        "import sys\n"
        "from sb3_safety_layer.cli import main\n"
        "try:\n    main(['--help'])\nexcept SystemExit:\n    pass\n"
        "print(sorted(name for name in ('torch', 'stable_baselines3') if name in sys.modules))\n"
    )
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip().endswith("[]")  # lazy imports: the help answers without them
    assert "``" not in result.stdout and "velocity" in result.stdout and "pretrain" in result.stdout


CONSTRAINTS_MODULE = '''
def speed_limit(obs, info):
    """Pendulum-v1's angular speed obs[2] at most 4 rad/s."""
    return obs[2] - 4.0
'''


def test_a_users_constraint_from_the_command_line(capsys: pytest.CaptureFixture[str], tmp_path: Path, monkeypatch):
    (tmp_path / "my_constraints.py").write_text(CONSTRAINTS_MODULE)
    flag = ["--env", "Pendulum-v1", "--constraint-fn", "my_constraints:speed_limit"]
    # pretrain, as a user runs it: the module is found in the current folder
    argv = [sys.executable, "-m", "sb3_safety_layer", "pretrain", *flag, "--output", "m.pt", "--steps", "3000"]
    result = subprocess.run([*argv, "--epochs", "5"], capture_output=True, text=True, cwd=tmp_path, timeout=300)
    assert result.returncode == 0, result.stderr
    assert "drift=True, chosen by the data" in result.stdout  # gravity: the model's form chosen by the data
    warning = [line for line in result.stderr.splitlines() if "cannot always keep" in line]
    assert len(warning) == 1 and warning[0].startswith("warning: ")  # in one line
    model = SafetySignalModel.load(tmp_path / "m.pt")
    assert model.drift and read_model_file(tmp_path / "m.pt")["extra"]["constraint_fn"] == "my_constraints:speed_limit"
    # train, evaluate and velocity in this process
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.chdir(tmp_path)
    train = ["train", *flag, "--algo", "sac", "--safety-model", "m.pt", "--timesteps", "200", "--no-compare", "--out", "run"]
    assert main(train) == 0
    episodes = read_monitor(tmp_path / "run" / "monitor.csv")
    assert len(episodes["r"]) == 1 and episodes["episode_cost"].sum() >= 0  # the cost column of ConstraintWrapper
    evaluate = ["evaluate", *flag, "--algo", "sac", "--model", "run/model.zip", "--safety-model", "m.pt", "-n", "1"]
    assert main(evaluate) == 0
    assert "safety-layer interventions" in capsys.readouterr().out
    velocity = ["velocity", *flag, "--algos", "sac", "--seeds", "0", "--steps", "200", "--learning-starts", "150"]
    assert main([*velocity, "--pretrain-steps", "1000", "--refit-freq", "0", "--out", "v"]) == 0
    results = [json.loads(path.read_text()) for path in sorted((tmp_path / "v").glob("*/*/*/result.json"))]
    assert {r["method"] for r in results} == {"plain", "layer_last"} and results[0]["env_id"] == "Pendulum-v1"
    assert all(r["constraint_fn"] == "my_constraints:speed_limit" and r["steps"] == 200 for r in results)
    # without the flag the env has no constraint values: the error says how to declare them
    assert "--constraint-fn" in one_line_error(capsys, ["evaluate", *flag[:2], "--algo", "sac", "--model", "run/model.zip"])
