"""Safety for any policy: residual laws, safety filters that certify each torque, and their wrappers.

=====================  ============================================================================
:mod:`.filters`        :class:`SafetyFilter` and its registry :data:`FILTERS` (``threshold``,
                       ``predictive``, ``robust``), :class:`ResidualLaw`, :class:`Shield`
:mod:`.lookahead`      the compiled closed-loop look-ahead of controller (23) that the predictive
                       filters run (:class:`NominalLoop`)
:mod:`.wrappers`       :class:`SafeActionWrapper` (a Gymnasium env) and :class:`SafeVectorEnv` (the
                       batched vector env) behind a shield
=====================  ============================================================================
"""

from baselines.safety.filters import (
    DEFAULT_RESIDUAL_BOUND,
    FILTERS,
    PredictiveFilter,
    ResidualLaw,
    RobustFilter,
    SafetyFilter,
    Shield,
    ThresholdFilter,
    make_filter,
)
from baselines.safety.lookahead import REASONS, NominalLoop
from baselines.safety.wrappers import SafeActionWrapper, SafeVectorEnv, build_shield

__all__ = [
    "DEFAULT_RESIDUAL_BOUND",
    "FILTERS",
    "REASONS",
    "NominalLoop",
    "PredictiveFilter",
    "ResidualLaw",
    "RobustFilter",
    "SafeActionWrapper",
    "SafeVectorEnv",
    "SafetyFilter",
    "Shield",
    "ThresholdFilter",
    "build_shield",
    "make_filter",
]
