FunnelArm-v0:
  n_timesteps: 300000
  policy: MlpPolicy
  n_envs: 16
  normalize: '{''norm_obs'': True, ''norm_reward'': True}'
  env_wrapper:
  - train.wrappers.FunnelArmTraining:
      terminate_on_violation: true
  n_steps: 64
  batch_size: 64
  n_epochs: 10
  gamma: 0.9963028970350375
  gae_lambda: 0.9837824225098433
  clip_range: 0.1
  ent_coef: 0.012147847253542041
  learning_rate: lin_0.00045959809706373154
  max_grad_norm: 1.6692076306351464
  policy_kwargs: dict(log_std_init=-0.40773857693449256, ortho_init=False, net_arch=dict(pi=[256,
    256], vf=[256, 256]))
