"""A residual and/or a safety filter in one batched step: ``shield(obs, action) -> (env_actions, info)``.

Order: the agent's action -> residual (:class:`~baselines.safety.residual.ResidualLaw`, if any) -> filter
(:mod:`baselines.safety.filters`, if any) -> the environment. The wrappers of
:mod:`baselines.safety.wrappers` (FunnelArm-v0, the vector env) and ``train.safe_vec`` (SB3) use it; a
:class:`~baselines.safety.spec.SafetySpec` describes one and builds it.

Info (arrays, one entry per sub-environment)
--------------------------------------------
``u_agent``
    The torque the agent asked for: ``u_base + r_max * a`` with a residual (before any bound or clip),
    else the agent's action in N m.
``u_applied``
    The torque sent to the environment (after the residual's bound, the clip and the filter).
``intervened``
    ``u_applied`` differs from what the agent asked for: the residual hit its bound or the clip, or the
    filter replaced the torque. ``|u_applied - u_agent|`` is the correction.
``u_base``, ``u_residual``, ``residual_intervened``
    With a residual: the base policy's torque, ``r_max * a`` and whether the bound (``|a| > 1``) or
    the torque clip was active.
``filter_intervened``, ``filter_reason``
    With a filter: whether it replaced the torque by (23)'s, and why (:data:`~baselines.safety.lookahead.REASONS`:
    ``accepted``, ``e0_funnel``, ``e1_funnel``, ``e2_funnel``, ``output_funnel``, ``beta``).
``filter_verified``, ``filter_violation_time``, ``filter_fallback``
    ``predictive`` and ``robust``: whether the torque applied passed the look-ahead (False when the agent's
    torque was rejected and neither (23)'s nor a torque of the search passed), the predicted time of the
    agent torque's first violation (NaN if none), and what replaced a rejected torque: ``"funnel-lin"``
    ((23)'s torque: it passed, or it failed with its violation more than ``search_within`` steps ahead),
    ``"search"`` ((23)'s torque failed, its violation near; the search chose) or ``"none"`` (accepted);
    with the robust filter's further backups also the name of the backup whose own torque was applied.
``filter_backup``
    ``robust`` and ``robust-single``: the name of the backup (:data:`~baselines.safety.filters.BACKUPS`) that
    certified the applied torque (``"funnel-lin"`` also where (23)'s torque or the search's pick was applied).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from numpy.typing import ArrayLike, NDArray

from baselines.base import Policy
from baselines.safety._checks import action_batch, check_same_task, check_torques, obs_batch
from baselines.safety.filters import SafetyFilter
from baselines.safety.registry import make_filter
from baselines.safety.residual import DEFAULT_RESIDUAL_BOUND, ResidualLaw
from funnel_env.env import TaskSpec

__all__ = ["Shield"]


class Shield:
    """A residual and/or a safety filter between an agent and FunnelArm-v0: ``shield(obs, action)``.

    Order: the agent's action -> residual (if any) -> filter (if any) -> the environment.

    Parameters
    ----------
    task : TaskSpec
        ``env.unwrapped.task``.
    residual : str, optional
        Base policy of a :class:`ResidualLaw` (e.g. ``"funnel-lin"``); None: the agent acts directly.
    residual_bound : float
        r_max in N m (default :data:`~baselines.safety.residual.DEFAULT_RESIDUAL_BOUND`).
    safety_filter : str or SafetyFilter, optional
        A name of :data:`~baselines.safety.registry.FILTERS` (``"predictive"``, ...) or a built filter
        (checked against ``task``); None: no filter.
    substeps : int, optional
        The env's integrator steps per dt (for the filter's kernel).
    **filter_kwargs
        Arguments of the filter (``window``, ``margin``, ``backend``, ...).

    Attributes
    ----------
    action_space : gymnasium.spaces.Box
        The agent's action space: ``Box(-1, 1)`` with a residual, else the task's.
    """

    def __init__(
        self,
        task: TaskSpec,
        residual: str | None = None,
        residual_bound: float = DEFAULT_RESIDUAL_BOUND,
        safety_filter: str | SafetyFilter | None = None,
        substeps: int | None = None,
        **filter_kwargs: Any,
    ) -> None:
        self.task = Policy.check_task(task)
        self.residual = None if residual is None else ResidualLaw(task, residual, residual_bound)
        if isinstance(safety_filter, SafetyFilter):
            if filter_kwargs:
                raise ValueError(f"filter_kwargs {sorted(filter_kwargs)} given with a built filter")
            safety_filter.check_env(task, substeps)
            self.filter: SafetyFilter | None = safety_filter
        elif safety_filter is None:
            if filter_kwargs:
                raise ValueError(f"filter_kwargs {sorted(filter_kwargs)} given without a filter")
            self.filter = None
        else:
            self.filter = make_filter(safety_filter, task, substeps=substeps, **filter_kwargs)
        u_max = task.u_max
        hi = 1.0 if (self.residual is not None or task.normalize_action) else u_max
        self.action_space = spaces.Box(-hi, hi, shape=(1,), dtype=np.float64)

    def check_env(self, task: TaskSpec, substeps: int | None = None) -> None:
        """ValueError naming ``dt`` (or another field) if ``task`` is not this shield's task."""
        check_same_task(self.task, task, "shield")
        if self.filter is not None:
            self.filter.check_env(task, substeps)

    def reset(self, n_envs: int = 1) -> None:
        """Forget the residual base policy's episodes."""
        if self.residual is not None:
            self.residual.reset(n_envs)

    def __call__(
        self, obs: ArrayLike, action: ArrayLike, episode_start: ArrayLike | None = None
    ) -> tuple[NDArray, dict[str, NDArray]]:
        """The environment's actions, shape (N, 1) in the task's units, and the info arrays (module docstring)."""
        o = obs_batch(obs)
        n = o.shape[0]
        info: dict[str, NDArray] = {}
        if self.residual is not None:
            r = self.residual(o, action, episode_start)
            u, u_agent = r["u"], r["u_agent"]
            info.update(u_base=r["u_base"], u_residual=r["u_residual"], residual_intervened=r["intervened"])
        else:
            a = action_batch(action, n)
            u_agent = a * self.task.u_max if self.task.normalize_action else a
            u = np.clip(u_agent, -self.task.u_max, self.task.u_max)
        intervened = np.zeros(n, dtype=bool)
        if self.filter is not None:
            u, intervened, d = self.filter.certify_torque(o, u)
            check_torques(u, self.filter.name)
            info.update(filter_intervened=intervened, filter_reason=d["reason"])
            if "verified" in d:
                info.update(
                    filter_verified=d["verified"],
                    filter_violation_time=d["violation_time"],
                    filter_fallback=d["fallback"],
                )
            if "backup" in d:
                info["filter_backup"] = d["backup"]
        info["u_agent"] = u_agent
        info["u_applied"] = u
        info["intervened"] = (u != u_agent) | intervened
        return self.task.torque_to_action(u)[:, None], info
