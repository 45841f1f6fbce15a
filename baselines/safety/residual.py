"""The residual law: the agent's action is a bounded correction of a scripted controller.

``u = clip(u_base(obs) + r_max * a, -u_max, u_max)`` for an agent action ``a`` in [-1, 1]; ``u_base`` is any
scripted policy of :data:`baselines.POLICIES` (default ``funnel-lin``, controller (23)), ``r_max`` the
residual bound in N m (default :data:`DEFAULT_RESIDUAL_BOUND`, at most :data:`MAX_RESIDUAL_BOUND`).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from numpy.typing import ArrayLike, NDArray

from baselines.base import Policy
from baselines.safety._checks import action_batch, obs_batch
from funnel_env.checks import check_positive
from funnel_env.env import TaskSpec
from funnel_env.errors import ParamError

__all__ = ["DEFAULT_RESIDUAL_BOUND", "MAX_RESIDUAL_BOUND", "ResidualLaw", "check_residual_bound"]

DEFAULT_RESIDUAL_BOUND = 2.0
"""Default residual bound r_max in N m: (23) plus a uniformly random residual in [-2, 2] N m succeeds on the
``random`` seeds on which (23) alone succeeds (``benchmarks/bench_filter.py --residual-check``)."""

MAX_RESIDUAL_BOUND = 1000.0
"""Upper bound of a residual's bound, N m (the torque itself is at most ``u_max``, 5 N m by default)."""


def check_residual_bound(value: Any, name: str = "residual_bound") -> float:
    """``value`` as a residual bound in N m: a real number in (0, :data:`MAX_RESIDUAL_BOUND`].

    Raises
    ------
    ValueError
        Naming ``name``: not a finite number > 0, or above :data:`MAX_RESIDUAL_BOUND`.
    """
    v = check_positive(name, value, " (N m)")
    if v > MAX_RESIDUAL_BOUND:
        raise ParamError(name, f"{{param}} must lie in (0, {MAX_RESIDUAL_BOUND:g}] N m, got {value!r}")
    return v


class ResidualLaw:
    """``u = clip(u_base(obs) + r_max * a, -u_max, u_max)`` for agent actions ``a`` in [-1, 1] (batched).

    Parameters
    ----------
    task : TaskSpec
        ``env.unwrapped.task``.
    base : str
        A scripted policy of :data:`baselines.POLICIES` (default ``funnel-lin``, controller (23)).
    residual_bound : float
        ``r_max`` in N m, in (0, :data:`MAX_RESIDUAL_BOUND`] (default :data:`DEFAULT_RESIDUAL_BOUND`).
    **base_kwargs
        Arguments of the base policy.

    Attributes
    ----------
    action_space : gymnasium.spaces.Box
        ``Box(-1, 1, (1,))``: the agent's action space. Actions outside are clipped to it (and flagged).
    policy : Policy
        The base policy (stateful per sub-environment, e.g. the observer of ``funnel-hg``).

    Raises
    ------
    ValueError
        ``residual_bound`` outside (0, :data:`MAX_RESIDUAL_BOUND`] (:func:`check_residual_bound`), or ``base``
        not one of the policy names (the message lists them).
    """

    def __init__(
        self,
        task: TaskSpec,
        base: str = "funnel-lin",
        residual_bound: float = DEFAULT_RESIDUAL_BOUND,
        **base_kwargs: Any,
    ) -> None:
        from baselines import POLICIES, make_policy

        r = check_residual_bound(residual_bound)
        if base not in POLICIES:
            raise ValueError(f"residual base policy must be one of {sorted(POLICIES)}, got {base!r}")
        self.task = Policy.check_task(task)
        self.base = base
        self.residual_bound = r
        self.policy: Policy = make_policy(base, task, **base_kwargs)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float64)

    def reset(self, n_envs: int = 1) -> None:
        """Forget the base policy's episodes."""
        self.policy.reset(n_envs)

    def __call__(self, obs: ArrayLike, action: ArrayLike, episode_start: ArrayLike | None = None) -> dict[str, NDArray]:
        """Torques for agent actions ``action`` (shape (N, 1) or (N,)) at ``obs`` (N, 17).

        Returns
        -------
        dict of ndarray (N,)
            ``u`` (the torque, N m), ``u_base``, ``u_residual`` (``r_max * clip(a, -1, 1)``), ``u_agent``
            (``u_base + r_max * a``, unbounded) and ``intervened`` (``u != u_agent``).
        """
        o = obs_batch(obs)
        n = o.shape[0]
        a = action_batch(action, n)
        act, _ = self.policy.predict(o, episode_start=episode_start)
        u_base = np.asarray(act, dtype=float).reshape(n)
        if self.task.normalize_action:
            u_base = u_base * self.task.u_max
        res = self.residual_bound * np.clip(a, -1.0, 1.0)
        u_agent = u_base + self.residual_bound * a
        u = np.clip(u_base + res, -self.task.u_max, self.task.u_max)
        return {"u": u, "u_base": u_base, "u_residual": res, "u_agent": u_agent, "intervened": u != u_agent}
