"""What a shield is, as data: :class:`SafetySpec`, the ``"safety"`` entry of an agent's and a run's JSON.

A spec names a residual (a scripted base policy and the residual bound) and/or a safety filter (a name of
:data:`~baselines.safety.registry.FILTERS` and its keyword arguments); it is checked when it is made, so a
bad one fails before any work, and it builds the :class:`~baselines.safety.shield.Shield` for an
environment's task::

    from baselines.safety import SafetySpec
    spec = SafetySpec(residual="funnel-lin", filter_name="predictive")   # bound: DEFAULT_RESIDUAL_BOUND
    spec.to_dict()    # {"residual": "funnel-lin", "residual_bound": 2.0, "filter": "predictive"}
    shield = spec.build_shield(env.unwrapped.task)

The JSON form (:meth:`SafetySpec.to_dict`, :meth:`SafetySpec.from_dict`) is ``{}`` for no shield, else
``{"residual": NAME or null, "residual_bound": r_max or null (null without a residual), "filter": NAME or
null}``, with ``"filter_kwargs"`` only when the filter has keyword arguments.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from baselines.safety.residual import DEFAULT_RESIDUAL_BOUND, check_residual_bound
from funnel_env.errors import ParamError

if TYPE_CHECKING:
    from baselines.safety.shield import Shield
    from funnel_env.env import TaskSpec

__all__ = ["SafetySpec"]

_KEYS = ("residual", "residual_bound", "filter", "filter_kwargs")
"""The keys of the JSON form."""


def _check(residual: Any, residual_bound: Any, filter_name: Any) -> float | None:
    """The residual bound to record (None without a residual); a ParamError naming the parameter otherwise."""
    from baselines import POLICIES
    from baselines.safety.registry import FILTERS

    if residual is None:
        if residual_bound is not None:
            raise ParamError("residual_bound", "{param} needs a residual ({param:residual} NAME)")
    elif not isinstance(residual, str) or residual not in POLICIES:
        raise ParamError("residual", f"{{param}} must be one of {sorted(POLICIES)} (the base policy), got {residual!r}")
    if filter_name is not None and (not isinstance(filter_name, str) or filter_name not in FILTERS):
        raise ParamError("filter_name", f"{{param}} must be one of {sorted(FILTERS)}, got {filter_name!r}")
    if residual is None:
        return None
    return check_residual_bound(DEFAULT_RESIDUAL_BOUND if residual_bound is None else residual_bound)


@dataclass(frozen=True)
class SafetySpec:
    """A residual and/or a safety filter between an agent and the environment, checked when made.

    ``SafetySpec()`` is no shield (it is falsy, and its JSON form is ``{}``).

    Parameters
    ----------
    residual : str, optional
        The base policy of a residual (:data:`baselines.POLICIES`, e.g. ``"funnel-lin"``); None: the agent
        acts directly.
    residual_bound : float, optional
        r_max in N m, in (0, :data:`~baselines.safety.residual.MAX_RESIDUAL_BOUND`]; with a residual and no
        bound, :data:`~baselines.safety.residual.DEFAULT_RESIDUAL_BOUND`. Only with a residual.
    filter_name : str, optional
        A name of :data:`~baselines.safety.registry.FILTERS`; None: no filter.
    filter_kwargs : mapping, optional
        Keyword arguments of the filter (``window``, ``margin``, ``backend``, ...); only with a filter.

    Raises
    ------
    ParamError
        Naming the parameter: an unknown base policy or filter (the message lists the names), a residual
        bound outside its range or given without a residual, filter keyword arguments without a filter.
    """

    residual: str | None = None
    residual_bound: float | None = None
    filter_name: str | None = None
    filter_kwargs: Mapping[str, Any] = field(default_factory=dict, hash=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "residual_bound", _check(self.residual, self.residual_bound, self.filter_name))
        if not isinstance(self.filter_kwargs, Mapping) or not all(isinstance(k, str) for k in self.filter_kwargs):
            raise ParamError(
                "filter_kwargs", f"{{param}} must be a mapping of keyword arguments, got {self.filter_kwargs!r}"
            )
        if self.filter_kwargs and self.filter_name is None:
            raise ParamError("filter_kwargs", f"{{param}} {sorted(self.filter_kwargs)} given without a filter")
        object.__setattr__(self, "filter_kwargs", dict(self.filter_kwargs))

    def __bool__(self) -> bool:
        """Whether there is a residual or a filter."""
        return self.residual is not None or self.filter_name is not None

    def to_dict(self) -> dict[str, Any]:
        """The JSON form: ``{}`` for no shield, else ``{"residual", "residual_bound", "filter"}`` (module docstring)."""
        if not self:
            return {}
        doc: dict[str, Any] = {
            "residual": self.residual,
            "residual_bound": self.residual_bound,
            "filter": self.filter_name,
        }
        if self.filter_kwargs:
            doc["filter_kwargs"] = dict(self.filter_kwargs)
        return doc

    @classmethod
    def from_dict(cls, doc: Mapping[str, Any] | None) -> SafetySpec:
        """The spec of a JSON form (:meth:`to_dict`); ``{}`` and None give no shield.

        Raises
        ------
        ValueError
            Naming ``safety`` for a form that is not a mapping or has unknown keys, else as the class.
        """
        if doc is None:
            return cls()
        if not isinstance(doc, Mapping):
            raise ParamError("safety", f"{{param}} must be a mapping with the keys {list(_KEYS[:3])}, got {doc!r}")
        unknown = sorted(set(doc) - set(_KEYS))
        if unknown:
            raise ParamError("safety", f"{{param}}: unknown keys {unknown} (allowed: {', '.join(_KEYS)})")
        return cls(doc.get("residual"), doc.get("residual_bound"), doc.get("filter"), doc.get("filter_kwargs") or {})

    def build_shield(self, task: TaskSpec, substeps: int | None = None) -> Shield:
        """The :class:`~baselines.safety.shield.Shield` of this spec for ``task`` (``env.unwrapped.task``).

        Parameters
        ----------
        task : TaskSpec
        substeps : int, optional
            The environment's integrator steps per dt (for the filter's kernel).
        """
        from baselines.safety.shield import Shield

        bound = DEFAULT_RESIDUAL_BOUND if self.residual_bound is None else self.residual_bound
        return Shield(task, self.residual, bound, self.filter_name, substeps=substeps, **self.filter_kwargs)
