# TD3 on FunnelArm-v0, in rl-baselines3-zoo's format: the hand-picked setting that train/hyperparams/td3.yml
# held before tuning (docs/tuning.md). funnel-arm train --algo td3 --hyperparams train/hyperparams/td3-default.yml
#   python -m rl_zoo3.train --algo td3 --env FunnelArm-v0 --gym-packages funnel_env \
#       --conf-file train/hyperparams/td3-default.yml --env-kwargs scenario:"'random'"
# Tried first: noise_std 0.1, learning_rate 1e-3 (60k steps): no evaluation episode succeeded.
FunnelArm-v0:
  n_timesteps: !!float 2e5
  policy: 'MlpPolicy'
  n_envs: 1
  normalize: "{'norm_obs': True, 'norm_reward': False}"
  env_wrapper:
    - train.wrappers.FunnelArmTraining:
        terminate_on_violation: True
  noise_type: 'normal'
  noise_std: 0.2
  learning_rate: !!float 3e-4
  buffer_size: 300000
  batch_size: 256
  gamma: 0.99
  tau: 0.005
  train_freq: 1
  gradient_steps: 1
  learning_starts: 1000
  policy_kwargs: "dict(net_arch=[64, 64])"
