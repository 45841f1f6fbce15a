FunnelArm-v0:
  n_timesteps: 100000
  policy: MlpPolicy
  n_envs: 4
  normalize: '{''norm_obs'': True, ''norm_reward'': True}'
  env_wrapper:
  - train.wrappers.FunnelArmTraining:
      terminate_on_violation: true
  n_steps: 256
  batch_size: 64
  n_epochs: 20
  gamma: 0.9975283511865249
  gae_lambda: 0.9954991356118447
  clip_range: 0.3
  ent_coef: 0.06066997460922159
  learning_rate: 4.7683044978719145e-05
  policy_kwargs: dict(log_std_init=-1.265694439277562, ortho_init=False, net_arch=dict(pi=[256,
    256], vf=[256, 256]))
  max_grad_norm: 0.8403288313806458
