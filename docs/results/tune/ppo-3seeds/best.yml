# The best trial of the Optuna study funnel-arm-ppo (runs/tune/ppo3/study.db): trial 3, of 14 complete and 2 pruned trials.
# Objective 0.9538 = held-out success rate 1.0 - RMS error 0.046241651115415214 rad
#   (20 held-out seeds of random after 100000 steps; trained on seeds 1009 1010 1011, 1129.5 s in all; the worst seed's values).
# Study: funnel-arm tune --algo ppo --trials 30 --timesteps 100000 --seeds-per-trial 3 --seed 1000 --study-dir runs/tune/ppo3 --workers 1
# Summarised by: funnel-arm tune --algo ppo --trials 16 --timesteps 100000 --seeds-per-trial 3 --seed 1000 --study-dir runs/tune/ppo3
# Train with it: funnel-arm train --algo ppo --hyperparams runs/tune/ppo3/best.yml --out RUN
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
