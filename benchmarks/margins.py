"""Calibrated margins (0.99 split-conformal quantile of the held-out residuals) of the paper's envs, per output row."""

import argparse

import torch as th

from sb3_safety_layer import pretrain_safety_model
from sb3_safety_layer.envs import ENV_IDS
from sb3_safety_layer.pretraining import pretrain_settings


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    th.set_num_threads(1)
    print(f"{'env':>22} | {'H':>2} | {'min R2':>8} | {'max margin':>10} | margin of each constraint, next step")
    for env_id in ENV_IDS:
        model, report = pretrain_safety_model(env_id, **pretrain_settings(env_id, seed=args.seed))
        k = model.num_constraints
        first = ", ".join(f"{value:.1e}" for value in model.margin[:k])
        print(f"{env_id:>22} | {model.horizon:>2} | {report.min_test_r2:>8.5f} | {model.margin.max():>10.2e} | {first}")


if __name__ == "__main__":
    main()
