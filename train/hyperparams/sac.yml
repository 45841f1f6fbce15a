# SAC on FunnelArm-v0, in rl-baselines3-zoo's format (keys as in its hyperparams/sac.yml).
# funnel-arm train reads it; so can the zoo:
#   python -m rl_zoo3.train --algo sac --env FunnelArm-v0 --gym-packages funnel_env \
#       --conf-file train/hyperparams/sac.yml --env-kwargs scenario:"'random'"
# env_wrapper: action in [-1, 1], episode ends at the first output-funnel violation (training only),
# training episodes drawn from seeds in [0, 10**6) (evaluation uses seeds >= 10**6).
# The setting before tuning (sac-default.yml) with 5000 random steps before learning (learning_starts),
# chosen because it succeeds on all five training seeds 0-4 at 60 000 steps (docs/tuning.md).
# The sweep variants sac+res, sac+filter, sac+robust, ... train with this file too.
FunnelArm-v0:
  n_timesteps: !!float 6e4
  policy: 'MlpPolicy'
  n_envs: 1
  normalize: "{'norm_obs': True, 'norm_reward': False}"
  env_wrapper:
    - train.wrappers.FunnelArmTraining:
        terminate_on_violation: True
  learning_rate: !!float 1e-3
  buffer_size: 300000
  batch_size: 256
  ent_coef: 'auto'
  gamma: 0.99
  tau: 0.01
  train_freq: 1
  gradient_steps: 1
  learning_starts: 5000
  policy_kwargs: "dict(net_arch=[64, 64])"
