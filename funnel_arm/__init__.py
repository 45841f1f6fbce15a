"""The ``funnel-arm`` command line, the top layer of the project.

The layers import one way only: :mod:`funnel_env` (the model, the environments) is imported by
:mod:`baselines` (the scripted controllers), which is imported by :mod:`runner` (the episode loop, saved
agents, result files), which is imported by :mod:`train` (RL training); :mod:`funnel_arm` (the studies and
this command line) and :mod:`benchmarks` sit on top.
"""
