# SAC on FunnelArm-v0, in rl-baselines3-zoo's format: the hand-picked setting that train/hyperparams/sac.yml
# held before tuning (docs/tuning.md). funnel-arm train --algo sac --hyperparams train/hyperparams/sac-default.yml
# funnel-arm train reads it; so can the zoo:
#   python -m rl_zoo3.train --algo sac --env FunnelArm-v0 --gym-packages funnel_env \
#       --conf-file train/hyperparams/sac-default.yml --env-kwargs scenario:"'random'"
# env_wrapper: action in [-1, 1], episode ends at the first output-funnel violation (training only),
# training episodes drawn from seeds in [0, 10**6) (evaluation uses seeds >= 10**6).
FunnelArm-v0:
  n_timesteps: !!float 2e5
  policy: 'MlpPolicy'
  n_envs: 1
  normalize: "{'norm_obs': True, 'norm_reward': False}"
  env_wrapper:
    - train.wrappers.FunnelArmTraining:
        terminate_on_violation: True
  learning_rate: !!float 1e-3
  buffer_size: 300000
  batch_size: 256
  ent_coef: 'auto'
  gamma: 0.99
  tau: 0.01
  train_freq: 1
  gradient_steps: 1
  learning_starts: 1000
  policy_kwargs: "dict(net_arch=[64, 64])"
