"""Safety for any policy: residual laws, safety filters that certify each torque, and their wrappers.

=====================  ============================================================================
:mod:`.spec`           :class:`SafetySpec`: a residual and/or a filter as checked data (the ``"safety"``
                       entry of an agent's JSON); it builds the :class:`Shield`
:mod:`.residual`       :class:`ResidualLaw` (a bounded residual on a scripted policy),
                       :data:`DEFAULT_RESIDUAL_BOUND`
:mod:`.filters`        :class:`SafetyFilter` and the filters ``threshold``, ``predictive``, ``robust``,
                       ``robust-single``
:mod:`.registry`       the filters by name: :data:`FILTERS`, :data:`FILTER_NAMES`, :func:`make_filter`
:mod:`.shield`         :class:`Shield`: residual and filter in one batched step, and what it reports
:mod:`.lookahead`      the compiled closed-loop look-ahead of controller (23) that the predictive
                       filters run (:class:`NominalLoop`)
:mod:`.wrappers`       :class:`SafeActionWrapper` (a Gymnasium env) and :class:`SafeVectorEnv` (the
                       batched vector env) behind a shield
=====================  ============================================================================
"""

from baselines.safety.filters import (
    BACKUPS,
    PredictiveFilter,
    RobustFilter,
    SafetyFilter,
    SingleBackupRobustFilter,
    ThresholdFilter,
)
from baselines.safety.lookahead import REASONS, NominalLoop
from baselines.safety.registry import FILTER_NAMES, FILTERS, make_filter
from baselines.safety.residual import DEFAULT_RESIDUAL_BOUND, MAX_RESIDUAL_BOUND, ResidualLaw
from baselines.safety.shield import Shield
from baselines.safety.spec import SafetySpec
from baselines.safety.wrappers import SafeActionWrapper, SafeVectorEnv

__all__ = [
    "BACKUPS",
    "DEFAULT_RESIDUAL_BOUND",
    "FILTERS",
    "FILTER_NAMES",
    "MAX_RESIDUAL_BOUND",
    "REASONS",
    "NominalLoop",
    "PredictiveFilter",
    "ResidualLaw",
    "RobustFilter",
    "SafeActionWrapper",
    "SafeVectorEnv",
    "SafetyFilter",
    "SafetySpec",
    "Shield",
    "SingleBackupRobustFilter",
    "ThresholdFilter",
    "make_filter",
]
