"""What every study shares: the episode loop, the policy resolver, saved agents and their fast inference, the
seed ranges and the staged, locked result files.

It sits between the controllers (:mod:`baselines`) and training (:mod:`train`): the studies
(:mod:`funnel_arm.experiments`) run policies and agents through it without importing the trainer.
"""
