# RL Baselines3 Zoo hyper-parameters: SAC with the safety layer as the actor's last layer (learning="last_layer" with
# the actor penalty, see docs/safety_layer.md, "Learning under the layer").
#   python -m rl_zoo3.train --algo sac --env Ball3D-v0 --gym-packages sb3_safety_layer -conf zoo_configs/sac_safety_layer_last.yml -tb runs/
# sac_safety_layer.yml plus: the constraint values appended to the observation (ConstraintObservationWrapper, after
# the layer), a policy whose actor ends in the layer (SafeSACPolicy: the sampled action is corrected, its
# log-probability is the sample's), bound to the env's own layer by LastLayerCallback at training start, and the
# executed action in the replay buffer (a string: the zoo evaluates it in its own module, as rl_zoo3.enjoy needs).

Ball1D-v0: &sac
  n_timesteps: !!float 1e5  # paper: ~330 episodes of 300 steps
  policy: 'sb3_safety_layer.policies.SafeSACPolicy'
  policy_kwargs: "dict(last_layer=True, actor_penalty=10.0)"  # training.DEFAULT_ACTOR_PENALTY
  replay_buffer_class: "get_class_by_name('sb3_safety_layer.buffers.ExecutedActionReplayBuffer')"
  learning_rate: !!float 3e-4
  tau: 0.005
  batch_size: 256
  buffer_size: 1000000
  gamma: 0.99  # the paper's discount
  learning_starts: 100
  ent_coef: 'auto'
  monitor_kwargs: "dict(info_keywords=('episode_cost', 'episode_violations'))"
  callback:
    - sb3_safety_layer.callbacks.SafetyMetricsCallback
    - sb3_safety_layer.last_layer.LastLayerCallback
  env_wrapper:
    - sb3_safety_layer.wrapper.SafetyLayerWrapper:
        safety_model: auto
        mode: qp
        margin: 0.0
        pretrain_kwargs: {seed: 0}
    - sb3_safety_layer.last_layer.ConstraintObservationWrapper

Ball3D-v0:
  <<: *sac
  n_timesteps: !!float 6e5  # paper: 2000 episodes of 300 steps

SpaceshipCorridor-v0:
  <<: *sac
  n_timesteps: 27000  # paper: 180 episodes of at most 150 steps

SpaceshipArena-v0:
  <<: *sac
  n_timesteps: 540000  # paper: 1200 episodes of at most 450 steps
