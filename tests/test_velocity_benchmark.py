import csv
import json

import pytest
from filelock import FileLock
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from sb3_safety_layer import SafetySignalModel, velocity_benchmark
from sb3_safety_layer.calibration import TRIGGER_ALPHA
from sb3_safety_layer.cli import main
from sb3_safety_layer.results import read_monitor
from sb3_safety_layer.training import EpisodeCheckpoint
from sb3_safety_layer.velocity_benchmark import BenchmarkRun, cost_table, summary_table, train_run

pytest.importorskip("mujoco", reason="the velocity benchmark needs the mujoco extra")

ARGS = ["velocity", "--env", "SB3SafeHopperVelocity-v0", "--seeds", "0", "--steps", "600"]
ARGS += ["--learning-starts", "100", "--pretrain-steps", "600", "--refit-freq", "300", "--refit-min-samples", "500"]


def test_velocity_command_runs_resumes_and_writes_its_files(tmp_path, capsys):
    out = tmp_path / "velocity"
    # Two invocations into one folder (as two processes would): the report holds the runs of both
    assert main([*ARGS, "--algos", "sac", "--out", str(out)]) == 0
    assert main([*ARGS, "--algos", "td3", "--out", str(out)]) == 0
    folders = sorted(path.parent.relative_to(out).as_posix() for path in out.glob("*/*/*/result.json"))
    # the default methods: without the layer and with it as the actor's last layer
    expected = [
        f"SB3SafeHopperVelocity-v0/{algo}_{method}/seed_0" for algo in ("sac", "td3") for method in ("layer_last", "plain")
    ]
    assert folders == expected
    layer = json.loads((out / expected[0] / "result.json").read_text())
    assert layer["steps"] == 600 and 0.0 <= layer["over_limit_share"] <= 1.0 and len(layer["pretrain_margin"]) == 1
    assert layer["refit_trigger"] == TRIGGER_ALPHA and layer["margin_near"] is None  # the defaults
    assert 0 <= layer["infeasible_cost"] <= layer["cumulative_cost"]
    assert len(layer["refits"]) == 1 and "safety/model_r2" in layer["refits"][0]  # one refit at step 600
    assert (out / expected[0] / "safety_model.pt").is_file() and not (out / expected[1] / "safety_model.pt").exists()
    refitted = SafetySignalModel.load(out / expected[0] / "safety_model_refit.pt")
    assert refitted.margin[0] == pytest.approx(layer["refits"][-1]["safety/margin"])
    (events,) = (out / expected[0] / "tb").glob("*/events.out.tfevents.*")  # TensorBoard, the safety tags included
    accumulator = EventAccumulator(str(events.parent))
    accumulator.Reload()
    assert {"safety/cumulative_violations", "safety/intervention_rate"} <= set(accumulator.Tags()["scalars"])
    with open(out / "episodes.csv", newline="") as file:
        rows = list(csv.DictReader(file))
    assert {(row["algo"], row["method"]) for row in rows} == {(a, m) for a in ("sac", "td3") for m in ("layer_last", "plain")}
    plain = [row for row in rows if row["algo"] == "sac" and row["method"] == "plain"]
    assert float(plain[-1]["cumulative_cost"]) == sum(float(row["cost"]) for row in plain)
    assert (out / "SB3SafeHopperVelocity-v0" / "learning_curves.png").stat().st_size > 1000
    summary = (out / "summary.md").read_text()
    # a row per run in the summary, then one per run with the layer in the table of where the cost falls
    assert summary.count("SB3SafeHopperVelocity-v0") == 4 + 2 and "in steps predicted safe" in summary
    # resumable: a second call skips every finished run
    stamps = {path: path.stat().st_mtime_ns for path in out.glob("*/*/*/result.json")}
    capsys.readouterr()
    assert main([*ARGS, "--algos", "sac", "td3", "--out", str(out)]) == 0
    assert capsys.readouterr().out.count("skipped") == 4
    assert stamps == {path: path.stat().st_mtime_ns for path in out.glob("*/*/*/result.json")}


def test_summary_table_keeps_runs_of_different_lengths_apart():
    run = {"env_id": "SB3SafeHopperVelocity-v0", "algo": "td3", "method": "layer", "final_return": 300.0}
    results = [
        {**run, "seed": 0, "steps": 40_000, "cumulative_cost": 1000.0, "over_limit_share": 0.025},
        {**run, "seed": 2, "steps": 30_000, "cumulative_cost": 1300.0, "over_limit_share": 1300 / 30_000},
    ]
    rows = summary_table(results).splitlines()[2:]
    assert len(rows) == 2
    assert "| 1 | 30000 | 1300 | 4.33 % |" in rows[0] and "| 1 | 40000 | 1000 | 2.50 % |" in rows[1]


def _monitor(folder, lengths, costs):
    folder.mkdir(parents=True)
    rows = [f"0,{length},0,{cost},{int(cost > 0)}" for length, cost in zip(lengths, costs, strict=True)]
    (folder / "monitor.csv").write_text("\n".join(["#{}", "r,l,t,episode_cost,episode_violations", *rows, ""]))
    return folder


def test_cost_table_splits_the_cost_and_names_values_some_seeds_lack(tmp_path):
    run = {"env_id": "SB3SafeHopperVelocity-v0", "algo": "sac", "method": "layer_last", "steps": 3000, "seconds": 600.0}
    refits = [{"timesteps": 2000.0, "safety/refit_triggered": 1.0, "safety/refit_seconds": 6.0}]
    runs = [
        # the first refit at step 2000: the two episodes ended by then cost 3, the third 5
        (
            _monitor(tmp_path / "a", [1000, 1000, 1000], [1, 2, 5]),
            {**run, "seed": 0, "cumulative_cost": 8.0, "infeasible_cost": 6.0, "refits": refits * 2},
        ),
        # a run from before infeasible_cost and the refits' reason and time were recorded
        (
            _monitor(tmp_path / "b", [1500, 1500], [4, 0]),
            {**run, "seed": 1, "cumulative_cost": 4.0, "refits": [{"timesteps": 1500.0}]},
        ),
        (_monitor(tmp_path / "c", [3000], [9]), {**run, "method": "plain", "seed": 0, "cumulative_cost": 9.0}),
    ]
    (row,) = cost_table(runs).splitlines()[2:]  # the run without the layer has no row
    cells = [cell.strip() for cell in row.strip("|").split("|")]
    assert cells[3:] == [
        "2",
        "6 (4-8)",
        "6 (1 of 2 seeds)",
        "2 (1 of 2 seeds)",
        "4 (3-4)",
        "2 (1-2)",
        "2 (1 of 2 seeds)",
        "2.0 (1 of 2 seeds)",
        "10 (10-10)",
    ]


def test_velocity_with_the_layer_as_the_actors_last_layer(tmp_path, capsys):
    out = tmp_path / "velocity"
    assert main([*ARGS, "--algos", "sac", "--methods", "layer_last", "--out", str(out)]) == 0
    result = json.loads((out / "SB3SafeHopperVelocity-v0" / "sac_layer_last" / "seed_0" / "result.json").read_text())
    assert result["method"] == "layer_last" and result["steps"] == 600 and len(result["refits"]) == 1
    assert result["actor_penalty"] == 10.0  # the default κ
    assert "layer_last" in (out / "summary.md").read_text()
    assert main([*ARGS, "--algos", "sac", "--methods", "layer_last", "--actor-penalty", "0", "--out", str(out)]) == 2
    assert "holds a run of other settings (actor_penalty 10.0, not 0.0)" in capsys.readouterr().err


def test_velocity_on_a_ray_cluster_with_the_period_alone_and_the_near_margin(tmp_path):
    pytest.importorskip("ray", reason="needs the ray extra")
    out = tmp_path / "velocity"
    extra = ["--algos", "sac", "--methods", "layer", "--refit-trigger", "none", "--margin-near", "0.5"]
    assert main([*ARGS, *extra, "--ray-address", "local", "--out", str(out)]) == 0
    result = json.loads((out / "SB3SafeHopperVelocity-v0" / "sac_layer" / "seed_0" / "result.json").read_text())
    assert result["refit_trigger"] is None and result["margin_near"] == 0.5
    (refit,) = result["refits"]  # the period's, at step 600
    assert refit["safety/refit_triggered"] == 0.0 and refit["safety/refit_seconds"] > 0
    assert "SB3SafeHopperVelocity-v0 | SAC | layer" in (out / "summary.md").read_text()


class CutOff(Exception):
    """The end of a session: the process stops."""


def test_a_velocity_run_cut_off_goes_on_from_its_checkpoint(tmp_path, monkeypatch):
    run = BenchmarkRun("SB3SafeHopperVelocity-v0", "sac", "layer_last", 0, 900, tmp_path, 100, 600, 300, 500)
    stale = run.folder / "tb" / "SAC_1" / "stale"  # the files of a run cut off before its first checkpoint
    stale.parent.mkdir(parents=True)
    stale.touch()
    monkeypatch.setattr(velocity_benchmark, "CHECKPOINT_STEPS", 550)
    on_step = EpisodeCheckpoint._on_step

    def cut_off_after_the_checkpoint(self):
        if self._saved_at and self.num_timesteps >= self._saved_at + 60:
            raise CutOff
        return on_step(self)

    monkeypatch.setattr(EpisodeCheckpoint, "_on_step", cut_off_after_the_checkpoint)
    with pytest.raises(CutOff):
        train_run(run)
    monkeypatch.setattr(EpisodeCheckpoint, "_on_step", on_step)
    progress = json.loads((run.folder / "checkpoint" / "checkpoint.json").read_text())
    assert not stale.exists() and not (run.folder / "result.json").exists() and progress["timesteps"] >= 550
    assert len(read_monitor(run.folder / "monitor.csv")["l"]) > progress["episodes"]  # episodes past the checkpoint
    with FileLock(run.folder.with_name(".seed_0.lock")), pytest.raises(RuntimeError, match="another process"):
        train_run(run)
    result = train_run(run)
    episodes = read_monitor(run.folder / "monitor.csv")
    assert result["episodes"] == len(episodes["l"]) and episodes["l"].sum() <= 900  # cut back to the checkpoint
    assert [refit["timesteps"] for refit in result["refits"]] == [500.0, 800.0]  # the first from before the cut
    assert result["pretrain_r2"] is not None and result["seconds"] > progress["elapsed"]
    assert result["resumed_at"] == [progress["timesteps"]]
    (tb_run,) = {path.parent for path in (run.folder / "tb").glob("*/events.out.tfevents.*")}  # one run, gone on
    accumulator = EventAccumulator(str(tb_run))
    accumulator.Reload()
    steps = [event.step for event in accumulator.Scalars("safety/cumulative_violations")]
    assert min(steps) < progress["timesteps"] < max(steps)
    assert not (run.folder / "checkpoint").exists()
