"""The ``funnel-arm`` command line, the top layer of the project.

The layers import one way only: :mod:`funnel_env` (the model, the environments) is imported by
:mod:`baselines` (the scripted controllers), which is imported by :mod:`train` (RL training,
evaluation, comparison); :mod:`funnel_arm` (this command line) and :mod:`benchmarks` sit on top.
"""
