# TD3 on FunnelArm-v0, in rl-baselines3-zoo's format (keys as in its hyperparams/td3.yml).
#   python -m rl_zoo3.train --algo td3 --env FunnelArm-v0 --gym-packages funnel_env \
#       --conf-file train/hyperparams/td3.yml --env-kwargs scenario:"'random'"
# Trial 3 of the Optuna study docs/results/tune/td3 (the setting before tuning with learning rate 1e-3 and
# tau 0.01) with 5000 random steps before learning (learning_starts), chosen because it succeeds on all
# five training seeds 0-4 at 60 000 steps (docs/tuning.md); the setting before tuning: td3-default.yml.
FunnelArm-v0:
  n_timesteps: !!float 6e4
  policy: 'MlpPolicy'
  n_envs: 1
  normalize: "{'norm_obs': True, 'norm_reward': False}"
  env_wrapper:
    - train.wrappers.FunnelArmTraining:
        terminate_on_violation: True
  noise_type: 'normal'
  noise_std: 0.2
  learning_rate: !!float 1e-3
  buffer_size: 300000
  batch_size: 256
  gamma: 0.99
  tau: 0.01
  train_freq: 1
  gradient_steps: 1
  learning_starts: 5000
  policy_kwargs: "dict(net_arch=[64, 64])"
