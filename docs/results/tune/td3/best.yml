# The best trial of the Optuna study funnel-arm-td3 (/tmp/study-td3/study.db): trial 3, of 4 complete and 0 pruned trials.
# Objective 0.9644 = held-out success rate 1.0 - RMS error 0.035588245187848595 rad
#   (20 held-out seeds of random after 60000 steps; trained on seed 3 in 263.7 s).
# Study: funnel-arm tune --algo td3 --trials 30 --timesteps 60000 --study-dir runs/tune/td3 --workers 1
# Train with it: funnel-arm train --algo td3 --hyperparams /tmp/study-td3/best.yml --out RUN
FunnelArm-v0:
  n_timesteps: 60000
  policy: MlpPolicy
  n_envs: 1
  normalize: '{''norm_obs'': True, ''norm_reward'': False}'
  env_wrapper:
  - train.wrappers.FunnelArmTraining:
      terminate_on_violation: true
  noise_type: normal
  noise_std: 0.2
  learning_rate: 0.001
  buffer_size: 300000
  batch_size: 256
  gamma: 0.99
  tau: 0.01
  train_freq: 1
  gradient_steps: 1
  learning_starts: 1000
  policy_kwargs: dict(net_arch=[64, 64])
