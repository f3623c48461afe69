"""
The safety-signal network's hidden width: the paper's Sec. 7.3 names one hidden layer of 10 units, SPEC §1 (and this
package's default, ``pretrain_safety_model(net_arch=(100,))``) 100. Pre-trains each paper env with its
``PRETRAIN_DEFAULTS`` at both widths (seed 0) and prints the held-out R² of the worst constraint, the calibrated margin
and the time. Run alone with ``python benchmarks/safety_network_size.py``.
"""

import time

import numpy as np

import sb3_safety_layer  # noqa: F401  (registers the envs)
from sb3_safety_layer.envs import ENV_IDS
from sb3_safety_layer.pretraining import pretrain_safety_model, pretrain_settings

if __name__ == "__main__":
    print(f"{'env':<22} {'width':>5} {'min R²':>8} {'max margin':>10} {'seconds':>7}")
    for env_id in ENV_IDS:
        for width in (10, 100):
            start = time.perf_counter()
            _, report = pretrain_safety_model(env_id, **pretrain_settings(env_id, seed=0), net_arch=(width,))
            seconds = time.perf_counter() - start
            print(f"{env_id:<22} {width:>5} {report.min_test_r2:>8.5f} {np.max(report.margin):>10.4f} {seconds:>7.0f}")
