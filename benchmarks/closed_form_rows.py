"""
Which row the closed form of one active row (``active_set.one_row``) should take: the share of a batch's corrections
it settles exactly (no search, no daqp) when it takes the row crossed by the largest distance ``v_i / ‖g_i‖`` (the
package's choice) and when it takes the largest ``λ_i = v_i / g_iᵀg_i`` (Eq. (8)-(9) of Dalal et al. 2018), beside the
share whose exact answer has one active row (the most any choice of one row can settle).

Observations: 2 560 from a buffer of random-action transitions (``benchmarks/last_layer.py``'s), with the pre-trained
model of seed 0. Proposals: uniform in the box, near 0 (an actor as initialised) and at random corners (a saturated
actor). ``python benchmarks/closed_form_rows.py`` (a few minutes; counts, not times: any machine load will do).
"""

from typing import cast

import gymnasium as gym
import numpy as np
import torch as th
from last_layer import agent

from sb3_safety_layer.active_set import _held_at_bounds, _tolerance, inverse_norms, one_row, solve_batch
from sb3_safety_layer.last_layer import SafetyCorrection
from sb3_safety_layer.pretraining import pretrain_safety_model, pretrain_settings

ENVS = ("Ball3D-v0", "SpaceshipCorridor-v0", "SpaceshipArena-v0")


def largest_lambda_settles(mu: np.ndarray, offset: np.ndarray, g: np.ndarray, values: np.ndarray) -> np.ndarray:
    """:return: which samples ``one_row`` would settle with the row of the largest λ instead (box [-1, 1])"""
    inv_norm = inverse_norms(g)
    lam_rows = np.maximum(values, 0.0) * inv_norm * inv_norm
    picked = np.arange(len(mu)), lam_rows.argmax(axis=1)
    low, high, tol = -np.ones(mu.shape[1]), np.ones(mu.shape[1]), _tolerance(mu, offset, inv_norm)
    action = mu - lam_rows[picked][:, None] * g[picked]
    held = (action < low) | (action > high)
    box_ok: np.ndarray | bool = True
    if held.any():
        action, _, _, box_ok = _held_at_bounds(mu, values[picked], g[picked], action, held, low, high, tol)
    return ((offset + (g @ action[:, :, None])[:, :, 0]) * inv_norm <= tol).all(axis=1) & box_ok


def main() -> None:
    th.set_num_threads(1)
    rng = np.random.default_rng(0)
    print(f"{'env':<22} {'proposals':<9} {'corrected':>9} {'farthest':>8} {'largest λ':>9} {'one row':>7}")
    for env_id in ENVS:
        model, _ = pretrain_safety_model(env_id, **pretrain_settings(env_id, seed=0))
        algo = agent(env_id, model, "last_layer", 3000)
        assert algo.replay_buffer is not None
        obs = algo.replay_buffer.sample(2560).observations.double().numpy()
        correction = cast(SafetyCorrection, algo.policy.correction)
        offset, g = correction.rows(obs)
        n, d = len(obs), g.shape[2]
        low, high = -np.ones(d), np.ones(d)
        proposals = {
            "uniform": rng.uniform(-1.0, 1.0, (n, d)),
            "near 0": rng.normal(0.0, 0.1, (n, d)).clip(-1.0, 1.0),
            "corners": rng.choice([-1.0, 1.0], (n, d)),
        }
        for name, mu in proposals.items():
            values = offset + (g @ mu[:, :, None])[:, :, 0]
            need = (values > 0).any(axis=1)
            m, o, rows, v = mu[need], offset[need], g[need], values[need]
            farthest = one_row(m, o, rows, v, low, high)[3].mean()
            one_active = (solve_batch(m, o, rows, low, high).rows.sum(axis=1) == 1).mean()
            print(
                f"{env_id:<22} {name:<9} {need.sum():>9} {100 * farthest:>7.1f}% "
                f"{100 * largest_lambda_settles(m, o, rows, v).mean():>8.1f}% {100 * one_active:>6.1f}%"
            )


if __name__ == "__main__":
    gym.logger.min_level = 40
    main()
