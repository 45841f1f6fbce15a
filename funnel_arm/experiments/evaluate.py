"""Evaluate a scripted policy (by name) or a saved agent (by path) on a scenario, over held-out seeds.

One loop serves both kinds: a policy is anything with stable-baselines3's
``predict(obs, state=None, episode_start=None, deterministic=True)``; the scripted policies of
:mod:`baselines` are built from the evaluation environment's task, a saved agent is wrapped in
:class:`SB3Agent` (which applies its VecNormalize observation statistics). Every episode of a batch runs
in one vector environment (one sub-environment per seed) and is summarised by
:func:`funnel_env.metrics.summarize`; :func:`funnel_env.metrics.aggregate` gives mean and spread.

Saved agents are two files with one stem: ``NAME.zip`` (the SB3 model and its VecNormalize statistics, as data:
:mod:`runner.weights`) and ``NAME.json`` (algorithm, environment keyword arguments, seed, versions).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

from runner.rollout import PolicySpec

if TYPE_CHECKING:
    from baselines.safety import SafetySpec

if TYPE_CHECKING:
    from baselines.safety import SafetySpec

__all__ = [
    "TABLE_COLUMNS",
    "table_row",
    "format_table",
]

TABLE_COLUMNS = (
    "policy",
    "scenario",
    "episodes",
    "rms_error",
    "max_abs_error",
    "final_abs_error",
    "violation_fraction",
    "first_violation_time",
    "success_rate",
    "max_abs_u",
    "effort",
    "min_beta_margin",
    "t_end",
    "rms_over_oracle",
    "intervention_fraction",
    "mean_correction",
    "tv_per_s",
    "cpu_us_median",
    "cpu_us_p99",
)
"""The columns of every results table (``benchmark.csv``, ``evaluate``'s CSV).

The first twelve are the benchmark's metrics; ``t_end`` (mean time at which the episodes ended) follows,
so that a failed run's small errors, measured only until it terminated, are not mistaken for good
tracking; ``rms_over_oracle`` is the mean RMS error over the oracle's on the same seeds
(:mod:`funnel_arm.experiments.oracle`); ``intervention_fraction`` (steps on which a residual's bound or a
safety filter changed the agent's torque) and ``mean_correction`` (mean ``|u_applied - u_agent|``, N m) are
empty for policies that act without one. ``tv_per_s`` is the mean of the torque's total variation per second
(sum |u[k+1] - u[k]| over the episode's duration, N m/s: chatter). ``cpu_us_median`` and ``cpu_us_p99`` are
the policy's CPU time per control step and environment over every step of the row's episodes, in µs
(:data:`funnel_env.metrics.TIMING_COLUMNS`: a batched policy's batch time divided by its batch size, its
shield included); they are measured in the run (empty for the oracle, and for rows read from a file that has
none)."""


# -- tables ------------------------------------------------------------------------------------------
def table_row(policy: str, scenario: str, summary: dict[str, Any]) -> dict[str, Any]:
    """One row of :data:`TABLE_COLUMNS` from an :func:`~funnel_env.metrics.aggregate` summary."""
    row = {"policy": policy, "scenario": scenario}
    for c in TABLE_COLUMNS[2:]:
        row[c] = summary.get(c)
    return row


def _fmt(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        return f"{v:.4g}"
    return str(v)


def format_table(rows: list[dict[str, Any]], markdown: bool = False) -> str:
    """The rows as an aligned text table or a Markdown table."""
    cells = [[_fmt(r[c]) for c in TABLE_COLUMNS] for r in rows]
    if markdown:
        lines = ["| " + " | ".join(TABLE_COLUMNS) + " |", "|" + "|".join("---" for _ in TABLE_COLUMNS) + "|"]
        lines += ["| " + " | ".join(c) + " |" for c in cells]
        return "\n".join(lines)
    widths = [max(len(h), *(len(c[i]) for c in cells)) for i, h in enumerate(TABLE_COLUMNS)]
    lines = ["  ".join(h.ljust(w) for h, w in zip(TABLE_COLUMNS, widths, strict=True))]
    lines += ["  ".join(x.ljust(w) for x, w in zip(c, widths, strict=True)) for c in cells]
    return "\n".join(lines)


# -- checks ------------------------------------------------------------------------------------------
def check_scenario(scenario: str, flag: str = "--scenario") -> None:
    """ValueError naming ``flag`` unless ``scenario`` is a scenario name."""
    from funnel_env.scenarios import get_scenario

    try:
        get_scenario(scenario)
    except ValueError as exc:
        raise ValueError(f"{flag}: {exc}") from None


def check_eval_task(scenario: str, dt: float, horizon: float | None, env_kwargs: dict[str, Any] | None = None) -> None:
    """Build the evaluation environment once, so that a bad ``--dt``/``--horizon`` fails before any work.

    Raises
    ------
    ValueError
        Naming ``--dt`` and ``--horizon`` and what the environment requires.
    """
    import gymnasium as gym

    import funnel_env  # noqa: F401 - registers FunnelArm-v0

    kw = {"scenario": scenario, "dt": dt, **(env_kwargs or {})}
    if horizon is not None:
        kw["horizon"] = horizon
    try:
        gym.make("FunnelArm-v0", **kw).close()
    except (TypeError, ValueError) as exc:
        given = f"--dt {dt:g}" + (f", --horizon {horizon:g}" if horizon is not None else " (scenario's horizon)")
        raise ValueError(f"{given}: {exc}") from None


def shielded(spec: PolicySpec, safety: SafetySpec | None) -> PolicySpec:
    """``spec`` behind the shield ``safety`` (unchanged for none), labelled ``NAME+res(BASE)+FILTER``.

    A saved agent that already acts through a shield (its JSON's ``safety``) cannot get another one.
    """
    if not safety:
        return spec
    if spec.safety:
        raise ValueError(f"--filter/--residual: {spec.name} already acts through {spec.safety.to_dict()}")
    tag = "+".join(x for x in (safety.residual and f"res({safety.residual})", safety.filter_name) if x)
    scripted = spec.scripted or (spec.name if spec.agent is None and spec.factory is None and not spec.random else None)
    return PolicySpec(
        f"{spec.name}+{tag}", spec.env_kwargs, spec.agent, spec.factory, safety, spec.random, scripted, spec.flag
    )


def _json_safe(value: Any) -> Any:
    """``value`` with every non-finite float as None (JSON ``null``): standard JSON has no NaN or Infinity."""
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    return value
