"""Checks shared by the residual, the filters and the shield: batches of observations and actions, one task."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from baselines.base import OBS_DIM, Policy
from funnel_env.env import TaskSpec

__all__ = ["obs_batch", "action_batch", "check_torques", "check_same_task"]


def obs_batch(obs: ArrayLike) -> NDArray:
    """``obs`` as a float batch (N, 17) of finite observations; ValueError naming the first bad entry otherwise."""
    try:
        o = np.asarray(obs, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"obs must be numbers of shape ({OBS_DIM},) or (N, {OBS_DIM}), got {obs!r:.80}") from None
    shape = o.shape
    if o.ndim == 1:
        o = o[None, :]
    Policy.check_obs(o, shape, who="filters and residuals")
    return o


def action_batch(action: ArrayLike, n: int, name: str = "action") -> NDArray:
    """``action`` as floats of shape (n,); ValueError naming ``name`` unless (n,), (n, 1) or, for n = 1, (1,)/()."""
    try:
        a = np.asarray(action, dtype=float)
    except (TypeError, ValueError):
        got = " ".join(repr(action).split())
        raise ValueError(f"{name} must be numbers of shape ({n}, 1), got {got:.100}") from None
    if a.size != n or a.ndim > 2 or (a.ndim == 2 and a.shape[1] != 1):
        raise ValueError(f"{name} must have shape ({n}, 1) or ({n},), got shape {a.shape}")
    a = a.reshape(n)
    if not np.isfinite(a).all():
        raise ValueError(
            f"{name} must be finite, got non-finite values at rows {np.flatnonzero(~np.isfinite(a)).tolist()}"
        )
    return a


def check_torques(u: NDArray, name: str) -> None:
    """ValueError naming the rows where a filter's torque is not finite (a finite but absurd state, e.g. 1e308)."""
    bad = ~np.isfinite(u)
    if bad.any():
        raise ValueError(
            f"obs: the {name} filter has no finite torque at rows {np.flatnonzero(bad)[:5].tolist()} (controller "
            f"(23) is not finite there: the state is far outside the funnels)"
        )


def check_same_task(expected: TaskSpec, got: TaskSpec, what: str = "filter") -> None:
    """ValueError naming the first field (dt, horizon, u_max, normalize_action, scenario) that differs."""
    for field in ("dt", "horizon", "u_max", "normalize_action"):
        a, b = getattr(expected, field), getattr(got, field)
        if (abs(a - b) > 1e-12 * max(1.0, abs(a))) if isinstance(a, float) else a != b:
            raise ValueError(
                f"{field}: the {what} was built for {field} = {a!r}, the environment has {field} = {b!r}; "
                f"build it from this environment's task"
            )
    s, t = expected.scenario, got.scenario
    if (s.nominal, s.reference.t0, s.reference.tf, s.funnels) != (t.nominal, t.reference.t0, t.reference.tf, t.funnels):
        raise ValueError(
            f"scenario: the {what} was built for the nominal model, reference timing and funnels of scenario "
            f"{s.name!r}, the environment's scenario {t.name!r} publishes others"
        )
