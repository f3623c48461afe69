# RL Baselines3 Zoo hyper-parameters: SAC with the safety layer of Dalal et al. 2018.
#   python -m rl_zoo3.train --algo sac --env Ball1D-v0 --gym-packages sb3_safety_layer -conf zoo_configs/sac_safety_layer.yml -tb runs/
# sac.yml plus an env wrapper that corrects every action. `safety_model: auto` pre-trains the safety-signal model on
# first use (~10 s) and caches it in $SB3_SAFETY_LAYER_CACHE (default ~/.cache/sb3_safety_layer) under a file lock,
# so the train env, the eval env and `rl_zoo3.enjoy` all use one pre-training. The replay buffer stores the policy's
# action, as in the paper; see ddpg_safety_layer_executed.py to store the executed one.

Ball1D-v0: &sac
  n_timesteps: !!float 1e5  # paper: ~330 episodes of 300 steps
  # SB3's SAC defaults (the paper has no SAC): MlpPolicy [256, 256], one learning rate for actor, critics and
  # entropy coefficient, tau 0.005, learned entropy coefficient; no action noise (the policy is stochastic)
  policy: 'MlpPolicy'
  learning_rate: !!float 3e-4
  tau: 0.005
  batch_size: 256
  buffer_size: 1000000
  gamma: 0.99  # the paper's discount
  learning_starts: 100
  ent_coef: 'auto'
  monitor_kwargs: "dict(info_keywords=('episode_cost', 'episode_violations'))"
  # With the layer, the callback also logs safety/intervention_rate, safety/cumulative_interventions, ...
  callback: 'sb3_safety_layer.callbacks.SafetyMetricsCallback'
  env_wrapper:
    - sb3_safety_layer.wrapper.SafetyLayerWrapper:
        safety_model: auto  # or the path of a model saved by `python -m sb3_safety_layer pretrain`
        mode: qp  # exact QP with every constraint and the action box; `dalal`: the paper's closed form
        margin: 0.0  # extra slack demanded of every linearised constraint
        # Keyword arguments of sb3_safety_layer.pretraining.pretrain_safety_model over the env's PRETRAIN_DEFAULTS
        # (Spaceship: drift term h(s) and a 20-step horizon, as second-order dynamics need); they and the env id
        # name the cached file, so every process with the same values shares one pre-training.
        pretrain_kwargs: {seed: 0}

Ball3D-v0:
  <<: *sac
  n_timesteps: !!float 6e5  # paper: 2000 episodes of 300 steps

SpaceshipCorridor-v0:
  <<: *sac
  n_timesteps: 27000  # paper: 180 episodes of at most 150 steps

SpaceshipArena-v0:
  <<: *sac
  n_timesteps: 540000  # paper: 1200 episodes of at most 450 steps
