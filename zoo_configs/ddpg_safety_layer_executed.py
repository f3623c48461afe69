"""
RL Baselines3 Zoo hyper-parameters in Python form: DDPG with the safety layer, and a replay buffer that stores the
action the layer executed instead of the policy's (:class:`sb3_safety_layer.buffers.ExecutedActionReplayBuffer`).

    python -m rl_zoo3.train --algo ddpg --env Ball1D-v0 --gym-packages sb3_safety_layer \
        -conf zoo_configs/ddpg_safety_layer_executed.py -tb runs/

``-conf`` also takes the dotted module ``zoo_configs.ddpg_safety_layer_executed`` when run from the repository root.
The zoo runs this file and reads its ``hyperparams``: env id -> hyper-parameters, the same keys as a YAML file. It
saves them to ``config.yml`` for ``rl_zoo3.enjoy``, which needs ``replay_buffer_class`` to be a string (it tests
``"HerReplayBuffer" in replay_buffer_class``): the zoo evaluates that string in its own module, where
``get_class_by_name`` imports a dotted class name. The settings are those of ``ddpg_safety_layer.py``.
"""

from sb3_safety_layer.zoo import PAPER_ZOO_ENVS, paper_ddpg_hyperparams, safety_layer_env_wrapper

hyperparams = {
    env_id: {**paper_ddpg_hyperparams(env_id, "ddpg", learning="executed"), "env_wrapper": safety_layer_env_wrapper(env_id)}
    for env_id in PAPER_ZOO_ENVS
}
