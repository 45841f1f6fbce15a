"""Scripted policies for FunnelArm-v0: the funnel controllers (23), (24) of Berger & Lanza (2021) and comparisons.

Build one from the task that the environment publishes::

    from baselines import make_policy
    policy = make_policy("funnel-lin", env.unwrapped.task)
    action = policy.act(obs)                      # or policy.predict(obs, episode_start=...)

Names (:data:`POLICIES`): ``funnel-lin`` (23), ``funnel-hg`` (24), ``funnel-naive`` (relative-degree-2
funnel control on y, Berger, Le & Reis 2018), ``lqr`` (LQR on the linearisation at 0), ``mpc`` (a
nonlinear MPC, :mod:`baselines.mpc`) and ``mpc-funnel`` (funnel MPC, the funnel kept by the stage cost); the
two MPCs need the ``opt`` extra and are left out of the default lists of ``compare`` and ``robustness``
(:data:`SLOW_POLICIES`). :mod:`baselines.oracle` is the optimal-control
lower bound of one episode (not a policy).
"""

from __future__ import annotations

from collections.abc import Callable

from baselines.base import Policy, lookup
from baselines.mpc import FunnelMPCPolicy, MPCPolicy
from baselines.policies import FunnelHGPolicy, FunnelLinPolicy, FunnelNaivePolicy, LQRPolicy
from funnel_env.env import TaskSpec

__all__ = ["Policy", "POLICIES", "make_policy", "FunnelLinPolicy", "FunnelHGPolicy", "FunnelNaivePolicy", "LQRPolicy"]
__all__ += ["SLOW_POLICIES", "MPCPolicy", "FunnelMPCPolicy"]

POLICIES: dict[str, Callable[[TaskSpec], Policy]] = {
    "funnel-lin": FunnelLinPolicy,
    "funnel-hg": FunnelHGPolicy,
    "funnel-naive": FunnelNaivePolicy,
    "lqr": LQRPolicy,
    "mpc": MPCPolicy,
    "mpc-funnel": FunnelMPCPolicy,
}
"""Policy factories by name; each takes the task (``env.unwrapped.task``)."""

SLOW_POLICIES: frozenset[str] = frozenset({"mpc", "mpc-funnel"})
"""Policies that solve an optimisation problem per step (CasADi): left out of the default lists of
``funnel-arm compare`` (its MPC rows come from shipped results) and run only when named."""


def make_policy(name: str, task: TaskSpec, **kwargs) -> Policy:
    """The policy called ``name`` for ``task``; ``kwargs`` go to its constructor.

    Raises
    ------
    ValueError
        If ``name`` is not one of :data:`POLICIES` (the message lists them).
    """
    return lookup(POLICIES, name, "policy name")(task, **kwargs)
