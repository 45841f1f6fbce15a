# PPO on FunnelArm-v0, in rl-baselines3-zoo's format: the hand-picked setting that train/hyperparams/ppo.yml
# held before tuning (docs/tuning.md). funnel-arm train --algo ppo --hyperparams train/hyperparams/ppo-default.yml
#   python -m rl_zoo3.train --algo ppo --env FunnelArm-v0 --gym-packages funnel_env \
#       --conf-file train/hyperparams/ppo-default.yml --env-kwargs scenario:"'random'"
FunnelArm-v0:
  n_timesteps: !!float 5e5
  policy: 'MlpPolicy'
  n_envs: 8
  normalize: "{'norm_obs': True, 'norm_reward': True}"
  env_wrapper:
    - train.wrappers.FunnelArmTraining:
        terminate_on_violation: True
  n_steps: 512
  batch_size: 128
  n_epochs: 10
  gamma: 0.99
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.0
  learning_rate: !!float 3e-4
  policy_kwargs: "dict(log_std_init=-1, ortho_init=False, net_arch=dict(pi=[64, 64], vf=[64, 64]))"
