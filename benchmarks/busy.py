"""
The documented commands on an idle machine and on one whose other core is kept busy, measured in one run:
pre-training (``python -m sb3_safety_layer pretrain``), a short DDPG + safety layer run
(``python -m sb3_safety_layer train``) and a short RL Zoo run of ``zoo_configs/ddpg_safety_layer.py`` (which
pre-trains its model on first use), all with their default settings. Prints the wall time, the training
steps per second and the busy/idle ratio (target: at most 2x).

Run alone with ``python benchmarks/busy.py`` (it keeps one core busy itself for the second half).
"""

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

SPIN = "while True: pass"
REPO = Path(__file__).resolve().parents[1]


def timed(argv: list[str]) -> float:
    """:return: the wall time of a command"""
    start = time.perf_counter()
    subprocess.run(argv, capture_output=True, text=True, check=True)
    return time.perf_counter() - start


def measure(folder: Path, steps: int) -> dict[str, float]:
    """:return: the seconds of pre-training and of training, and the training steps per second"""
    python = [sys.executable, "-m", "sb3_safety_layer"]
    pretrain = timed([*python, "pretrain", "--env", "Ball1D-v0", "--output", str(folder / "model.pt")])
    model = ["--safety-model", str(folder / "model.pt")]
    run = ["--env", "Ball1D-v0", "--timesteps", str(steps), "--out", str(folder / "run"), *model, "--no-compare"]
    train = timed([*python, "train", *run])  # the layer run alone; its wall time includes the start of the process
    zoo = [sys.executable, "-m", "rl_zoo3.train", "--algo", "ddpg", "--env", "Ball1D-v0", "--gym-packages", "sb3_safety_layer"]
    zoo += ["-conf", str(REPO / "zoo_configs" / "ddpg_safety_layer.py"), "-n", str(steps), "-f", str(folder / "zoo")]
    os.environ["SB3_SAFETY_LAYER_CACHE"] = str(folder / "cache")  # each measurement pre-trains its own model
    zoo_seconds = timed(zoo)
    return {"pretrain": pretrain, "train": train, "steps/s": steps / train, "zoo": zoo_seconds}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=5000, help="training steps of the DDPG run")
    steps = parser.parse_args().steps
    with tempfile.TemporaryDirectory() as tmp:
        idle = measure(Path(tmp) / "idle", steps)
        spinner = subprocess.Popen([sys.executable, "-c", SPIN])
        try:
            busy = measure(Path(tmp) / "busy", steps)
        finally:
            spinner.kill()
    print(f"{'command':<32} {'idle':>9} {'one core busy':>14} {'ratio':>6}  target")
    for key, label in (
        ("pretrain", "pretrain, s"),
        ("train", f"train {steps} steps, s"),
        ("zoo", f"rl_zoo3 {steps} steps, s"),
    ):
        ratio = busy[key] / idle[key]
        print(f"{label:<32} {idle[key]:9.1f} {busy[key]:14.1f} {ratio:6.2f}  <= 2x {'ok' if ratio <= 2 else 'MISSED'}")
    print(f"{'train, steps/s':<32} {idle['steps/s']:9.1f} {busy['steps/s']:14.1f} {idle['steps/s'] / busy['steps/s']:6.2f}")


if __name__ == "__main__":
    main()
