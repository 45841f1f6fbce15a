"""The safety filters by name: the one place that lists them (the CLI's ``--filter`` offers these names)."""

from __future__ import annotations

from typing import Any

from baselines.safety.filters import (
    PredictiveFilter,
    RobustFilter,
    SafetyFilter,
    SingleBackupRobustFilter,
    ThresholdFilter,
)
from funnel_env.env import TaskSpec

__all__ = ["FILTERS", "FILTER_NAMES", "make_filter"]

FILTERS: dict[str, type[SafetyFilter]] = {
    "threshold": ThresholdFilter,
    "predictive": PredictiveFilter,
    "robust": RobustFilter,
    "robust-single": SingleBackupRobustFilter,
}
"""Safety filters by name."""

FILTER_NAMES: tuple[str, ...] = tuple(FILTERS)
"""The filters' names, in the order the CLI offers them (``--filter``)."""


def make_filter(name: str, task: TaskSpec, **kwargs: Any) -> SafetyFilter:
    """The filter called ``name`` (:data:`FILTERS`) for ``task``; ``kwargs`` go to its constructor.

    Raises
    ------
    ValueError
        If ``name`` is not one of :data:`FILTERS` (the message lists them).
    """
    try:
        cls = FILTERS[name]
    except (KeyError, TypeError):
        raise ValueError(f"filter must be one of {sorted(FILTERS)}, got {name!r}") from None
    return cls(task, **kwargs)
