# The best trial of the Optuna study funnel-arm-sac (/tmp/study-sac/study.db): trial 13, of 13 complete and 0 pruned trials.
# Objective 0.9729 = held-out success rate 1.0 - RMS error 0.027085461124973103 rad
#   (20 held-out seeds of random after 30000 steps; trained on seed 13 in 195.0 s).
# Study: funnel-arm tune --algo sac --trials 30 --timesteps 30000 --study-dir /work/wt/tune-sac --workers 1
# Train with it: funnel-arm train --algo sac --hyperparams /tmp/study-sac/best.yml --out RUN
FunnelArm-v0:
  n_timesteps: 30000
  policy: MlpPolicy
  n_envs: 1
  normalize: '{''norm_obs'': True, ''norm_reward'': False}'
  env_wrapper:
  - train.wrappers.FunnelArmTraining:
      terminate_on_violation: true
  learning_rate: 0.000627831152776685
  buffer_size: 300000
  batch_size: 64
  ent_coef: auto
  gamma: 0.98
  tau: 0.05
  train_freq: 1
  gradient_steps: 1
  learning_starts: 1000
  policy_kwargs: dict(net_arch=[64, 64])
