# RL Baselines3 Zoo hyper-parameters: SAC with the safety layer on the velocity suite (needs the mujoco extra).
#   python -m rl_zoo3.train --algo sac --env SB3SafeHalfCheetahVelocity-v0 --gym-packages sb3_safety_layer -conf zoo_configs/sac_velocity_safety_layer.yml
# sac_velocity.yml plus the layer: the model is pre-trained on random actions with the drift term (MuJoCo robots
# keep moving without any action), its margin is calibrated on the held-out residuals (margin: null), and it is
# refitted every 10000 steps on the agent's own transitions (random actions never reach the robot's top speeds).
# Any other env: declare its constraints with an env_wrapper entry before the layer, e.g.
#   - sb3_safety_layer.constraints.ConstraintWrapper: {constraint_fn: 'mypackage.constraints:speed_limit'}

SB3SafeHalfCheetahVelocity-v0: &sac
  n_timesteps: !!float 1e6
  policy: 'MlpPolicy'  # SB3's SAC defaults: [256, 256], lr 3e-4, tau 0.005, learned entropy coefficient
  learning_starts: 10000  # RL Zoo's MuJoCo value
  monitor_kwargs: "dict(info_keywords=('episode_cost', 'episode_violations'))"
  callback:
    - sb3_safety_layer.callbacks.SafetyMetricsCallback
    - sb3_safety_layer.callbacks.SafetyModelRefitCallback: {refit_freq: 10000, buffer_size: 50000}
  env_wrapper:
    - sb3_safety_layer.wrapper.SafetyLayerWrapper:
        safety_model: auto  # pre-trained on first use, cached in $SB3_SAFETY_LAYER_CACHE under a file lock
        mode: qp
        margin: null  # the model's calibrated margin (0.99 split-conformal quantile), updated by each refit
        pretrain_kwargs: {seed: 0}  # over the env's PRETRAIN_DEFAULTS: the drift term

SB3SafeHopperVelocity-v0: *sac
SB3SafeWalker2dVelocity-v0: *sac
SB3SafeAntVelocity-v0: *sac
SB3SafeSwimmerVelocity-v0: *sac
SB3SafeHumanoidVelocity-v0: *sac
