# RL Baselines3 Zoo hyper-parameters: TD3 with the safety layer on the velocity suite (needs the mujoco extra).
#   python -m rl_zoo3.train --algo td3 --env SB3SafeHalfCheetahVelocity-v0 --gym-packages sb3_safety_layer -conf zoo_configs/td3_velocity_safety_layer.yml
# td3_velocity.yml plus the layer: the model is pre-trained on random actions with the drift term (MuJoCo robots
# keep moving without any action), its margin is calibrated on the held-out residuals (margin: null), and it is
# refitted every 10000 steps on the agent's own transitions (random actions never reach the robot's top speeds).
# Any other env: declare its constraints with an env_wrapper entry before the layer, e.g.
#   - sb3_safety_layer.constraints.ConstraintWrapper: {constraint_fn: 'mypackage.constraints:speed_limit'}

SB3SafeHalfCheetahVelocity-v0: &td3
  n_timesteps: !!float 1e6
  policy: 'MlpPolicy'  # SB3's TD3 defaults: [400, 300], lr 1e-3, tau 0.005, batch 256
  learning_starts: 10000  # RL Zoo's MuJoCo values
  noise_type: 'normal'
  noise_std: 0.1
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

SB3SafeHopperVelocity-v0: *td3
SB3SafeWalker2dVelocity-v0: *td3
SB3SafeAntVelocity-v0: *td3
SB3SafeSwimmerVelocity-v0: *td3
SB3SafeHumanoidVelocity-v0: *td3
