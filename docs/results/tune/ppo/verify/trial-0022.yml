FunnelArm-v0:
  n_timesteps: 100000
  policy: MlpPolicy
  n_envs: 16
  normalize: '{''norm_obs'': True, ''norm_reward'': True}'
  env_wrapper:
  - train.wrappers.FunnelArmTraining:
      terminate_on_violation: true
  n_steps: 128
  batch_size: 512
  n_epochs: 5
  gamma: 0.9737300333963659
  gae_lambda: 0.9989667241990218
  clip_range: 0.1
  ent_coef: 0.0038558859767825557
  learning_rate: 0.000803465587140855
  policy_kwargs: dict(log_std_init=-0.1879068679432856, ortho_init=False, net_arch=dict(pi=[256,
    256], vf=[256, 256]))
  max_grad_norm: 0.8416246884462562
