"""Pre-training per env: collection time, training time and held-out R² (target: R² >= 0.99 in under 60 s)."""

import argparse

import torch as th

from sb3_safety_layer import pretrain_safety_model
from sb3_safety_layer.envs import ENV_IDS
from sb3_safety_layer.pretraining import pretrain_settings


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.parse_args()
    print(f"torch {th.__version__}, {th.get_num_threads()} threads; the defaults of each env (PRETRAIN_DEFAULTS)")
    print(
        f"{'env':>22} | {'drift':>5} | {'H':>2} | {'samples':>7} | {'collect s':>9} | {'train s':>7} | {'min held-out R2':>15}"
    )
    for env_id in ENV_IDS:
        _, report = pretrain_safety_model(env_id, **pretrain_settings(env_id))
        print(
            f"{env_id:>22} | {report.drift!s:>5} | {report.horizon:>2} | {report.n_train + report.n_test:>7} | "
            f"{report.collect_seconds:>9.2f} | {report.train_seconds:>7.2f} | {report.min_test_r2:>15.5f}"
        )


if __name__ == "__main__":
    main()
