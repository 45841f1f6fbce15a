# The best trial of the Optuna study funnel-arm-ppo (runs/tune/ppo/study.db): trial 22, of 18 complete and 10 pruned trials.
# Objective 0.9734 = held-out success rate 1.0 - RMS error 0.02663073261250431 rad
#   (20 held-out seeds of random after 100000 steps; trained on seed 22 in 98.9 s).
# Study: funnel-arm tune --algo ppo --trials 40 --timesteps 100000 --study-dir runs/tune/ppo --workers 2 --seed 0
# Summarised by: funnel-arm tune --algo ppo --trials 28 --timesteps 100000 --study-dir runs/tune/ppo --seed 0
# Train with it: funnel-arm train --algo ppo --hyperparams runs/tune/ppo/best.yml --out RUN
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
