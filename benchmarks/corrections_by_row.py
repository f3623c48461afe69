"""
Which rows make the layer correct a trained agent: the next step's (the paper's layer) or only those further ahead (a
model with a horizon H > 1 asks that the action, held for H steps, stay safe).

For each ``reproduce`` run folder given (``model.zip``, ``safety_model.pt``, ``run.json``), the saved final agent is
rolled out deterministically through its layer, as in the evaluation episodes, and the table gives the share of steps
the layer corrected and the share whose proposal crossed a next-step row (the steps the paper's layer would have
corrected). ``python benchmarks/corrections_by_row.py docs/results/paper/SpaceshipArena-v0/<method>/seed_0 ...``;
without folders, every Spaceship run under ``docs/results/paper`` whose agent is on disk (``reproduce`` writes
``model.zip``; git keeps it out of the repository, at a few MB each).
"""

import argparse
import json
from pathlib import Path

import numpy as np
import torch as th

from sb3_safety_layer import SafetySignalModel
from sb3_safety_layer.info_keys import ACTION_PROPOSED, CONSTRAINT_VALUES, SAFETY_INTERVENED
from sb3_safety_layer.training import ALGOS, make_env

PAPER_RUNS = Path(__file__).resolve().parents[1] / "docs" / "results" / "paper"


def row_shares(folder: Path, episodes: int) -> tuple[int, float, float]:
    """:return: the steps rolled out, the share the layer corrected, the share whose proposal crossed a next-step row"""
    settings = json.loads((folder / "run.json").read_text())
    model = SafetySignalModel.load(folder / "safety_model.pt")
    env = make_env(settings["env_id"], None, model, constraint_observation=True)
    agent = ALGOS[settings["algo"]].load(folder / "model.zip", device="cpu", buffer_size=1)
    layer, k = env.get_wrapper_attr("safety_layer"), model.num_constraints
    steps = corrected = next_step = 0
    for episode in range(episodes):
        obs, info = env.reset(seed=1000 + episode)
        done = False
        while not done:
            offset, g = layer.linearised(obs[None, : model.obs_dim].astype(np.float64), info[CONSTRAINT_VALUES][None])
            action, _ = agent.predict(obs, deterministic=True)
            obs, _, terminated, truncated, info = env.step(action)
            done, steps = terminated or truncated, steps + 1
            if info[SAFETY_INTERVENED]:
                corrected += 1
                next_step += bool((offset[0, :k] + g[0, :k] @ info[ACTION_PROPOSED] > 1e-9).any())
    return steps, corrected / steps, next_step / steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("folders", nargs="*", type=Path, help="run folders of reproduce")
    parser.add_argument("--episodes", type=int, default=10, help="deterministic episodes per run")
    args = parser.parse_args()
    th.set_num_threads(1)
    folders = args.folders or sorted(path.parent for path in PAPER_RUNS.glob("Spaceship*/*/seed_*/model.zip"))
    if not folders:
        print(f"no saved agents under {PAPER_RUNS}: train some with reproduce first")
        return
    print("| run | H | steps | corrected | a next-step row crossed |\n|---|---|---|---|---|")
    for folder in folders:
        steps, corrected, next_step = row_shares(folder, args.episodes)
        horizon = SafetySignalModel.load(folder / "safety_model.pt").horizon
        name = "/".join(folder.parts[-3:])
        print(f"| {name} | {horizon} | {steps} | {100 * corrected:.1f} % | {100 * next_step:.1f} % |")


if __name__ == "__main__":
    main()
