# The best trial of the Optuna study funnel-arm-sac (/work/wt/tune-sac/study.db): trial 0, of 3 complete and 0 pruned trials.
# Objective 0.9174 = held-out success rate 1.0 - RMS error 0.08255784137293862 rad
#   (20 held-out seeds of random after 30000 steps; trained on seed 0 in 683.5 s).
# Study: funnel-arm tune --algo sac --trials 30 --timesteps 30000 --study-dir /work/wt/tune-sac --workers 1
# Train with it: funnel-arm train --algo sac --hyperparams /work/wt/tune-sac/best.yml --out RUN
FunnelArm-v0:
  n_timesteps: 30000
  policy: MlpPolicy
  n_envs: 1
  normalize: '{''norm_obs'': True, ''norm_reward'': False}'
  env_wrapper:
  - train.wrappers.FunnelArmTraining:
      terminate_on_violation: true
  learning_rate: 0.001
  buffer_size: 300000
  batch_size: 256
  ent_coef: auto
  gamma: 0.99
  tau: 0.01
  train_freq: 1
  gradient_steps: 1
  learning_starts: 1000
  policy_kwargs: dict(net_arch=[64, 64])
