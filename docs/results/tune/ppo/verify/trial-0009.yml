FunnelArm-v0:
  n_timesteps: 100000
  policy: MlpPolicy
  n_envs: 16
  normalize: '{''norm_obs'': True, ''norm_reward'': True}'
  env_wrapper:
  - train.wrappers.FunnelArmTraining:
      terminate_on_violation: true
  n_steps: 64
  batch_size: 512
  n_epochs: 5
  gamma: 0.9910165995916239
  gae_lambda: 0.9941462957453947
  clip_range: 0.1
  ent_coef: 0.0023177956645309495
  learning_rate: 0.0003103021572781862
  policy_kwargs: dict(log_std_init=-0.23029489304993866, ortho_init=False, net_arch=dict(pi=[256,
    256], vf=[256, 256]))
  max_grad_norm: 1.0593595053680476
