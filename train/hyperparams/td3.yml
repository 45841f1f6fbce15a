# TD3 on FunnelArm-v0, in rl-baselines3-zoo's format (keys as in its hyperparams/td3.yml).
#   python -m rl_zoo3.train --algo td3 --env FunnelArm-v0 --gym-packages funnel_env \
#       --conf-file train/hyperparams/td3.yml --env-kwargs scenario:"'random'"
# Trial 3 of the Optuna study docs/results/tune/td3 (the setting before tuning with learning rate 1e-3 and
# tau 0.01) with 5000 random steps before learning (learning_starts), trained for 120 000 steps: at
# 60 000 its five training seeds 0-4 reach 95 % held-out success in training's evaluation, at 120 000
# they also pass every held-out seed of the benchmark (docs/tuning.md); the setting before tuning:
# td3-default.yml.
FunnelArm-v0:
  n_timesteps: !!float 1.2e5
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
