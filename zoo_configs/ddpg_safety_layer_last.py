"""
RL Baselines3 Zoo hyper-parameters in Python form: DDPG with the safety layer as the actor's last layer
(``learning="last_layer"`` with the actor penalty, see docs/safety_layer.md, "Learning under the layer").

    python -m rl_zoo3.train --algo ddpg --env Ball3D-v0 --gym-packages sb3_safety_layer \
        -conf zoo_configs/ddpg_safety_layer_last.py -tb runs/

ddpg_safety_layer.py plus: the constraint values appended to the observation (``ConstraintObservationWrapper``, after
the layer), a policy whose actor ends in the layer (``sb3_safety_layer.policies.SafePaperDDPGPolicy``, bound to the
env's own layer by ``LastLayerCallback`` at training start), the executed action in the replay buffer with
10-step returns (``training.DEFAULT_N_STEPS``) and the DDPG paper's
initialisation of the last layers (``training.DEFAULT_FINAL_LAYER_INIT``).
"""

from sb3_safety_layer.zoo import last_layer_hyperparams

hyperparams = last_layer_hyperparams("ddpg")
