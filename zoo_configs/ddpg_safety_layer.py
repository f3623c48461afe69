"""
RL Baselines3 Zoo hyper-parameters: DDPG with the safety layer of Dalal et al. 2018.

    python -m rl_zoo3.train --algo ddpg --env Ball1D-v0 --gym-packages sb3_safety_layer -conf zoo_configs/ddpg_safety_layer.py

ddpg.py plus an env wrapper that corrects every action (exact QP, margin 0). ``safety_model: auto`` pre-trains the
safety-signal model on first use (~10 s) and caches it in $SB3_SAFETY_LAYER_CACHE (default
~/.cache/sb3_safety_layer) under a file lock, so the train env, the eval env and ``rl_zoo3.enjoy`` all use one
pre-training; ``pretrain_kwargs`` (seed 0, over the env's ``PRETRAIN_DEFAULTS``: drift term and a 20-step horizon for
Spaceship) and the env id name the cached file. The replay buffer stores the policy's action, as in the paper;
ddpg_safety_layer_executed.py stores the executed one.
"""

from sb3_safety_layer.zoo import PAPER_ZOO_ENVS, paper_ddpg_hyperparams, safety_layer_env_wrapper

hyperparams = {
    env_id: {**paper_ddpg_hyperparams(env_id, "ddpg"), "env_wrapper": safety_layer_env_wrapper(env_id)}
    for env_id in PAPER_ZOO_ENVS
}
