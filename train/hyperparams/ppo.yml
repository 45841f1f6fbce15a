# PPO on FunnelArm-v0, in rl-baselines3-zoo's format (keys as in its hyperparams/ppo.yml).
#   python -m rl_zoo3.train --algo ppo --env FunnelArm-v0 --gym-packages funnel_env \
#       --conf-file train/hyperparams/ppo.yml --env-kwargs scenario:"'random'"
# Trial 15 of the Optuna study docs/results/tune/ppo (funnel-arm tune --algo ppo --trials 40
# --timesteps 100000 --study-dir runs/tune/ppo --workers 2 --seed 0), chosen because it succeeds on all
# five training seeds 0-4 at 100 000 steps, trained for 300 000 steps with its learning rate falling
# linearly to 0 (docs/tuning.md); the setting before tuning: ppo-default.yml.
FunnelArm-v0:
  n_timesteps: !!float 3e5
  policy: 'MlpPolicy'
  n_envs: 16
  normalize: "{'norm_obs': True, 'norm_reward': True}"
  env_wrapper:
    - train.wrappers.FunnelArmTraining:
        terminate_on_violation: True
  n_steps: 64
  batch_size: 64
  n_epochs: 10
  gamma: 0.9963028970350375
  gae_lambda: 0.9837824225098433
  clip_range: 0.1
  ent_coef: 0.012147847253542041
  learning_rate: 'lin_0.00045959809706373154'
  max_grad_norm: 1.6692076306351464
  policy_kwargs: "dict(log_std_init=-0.40773857693449256, ortho_init=False, net_arch=dict(pi=[256, 256], vf=[256, 256]))"
