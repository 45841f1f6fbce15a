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

import contextlib
import json
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from funnel_env.errors import ParamError
from funnel_env.numerics import NUMERICS_FILE
from runner.rollout import EpisodeBatch, PolicySpec

if TYPE_CHECKING:
    from baselines.safety import SafetySpec
    from funnel_env.scenarios import Scenario

__all__ = [
    "EVALUATE_OUTPUTS",
    "TABLE_COLUMNS",
    "Evaluation",
    "evaluate",
    "table_row",
    "format_table",
]

EVALUATE_OUTPUTS = ("evaluation.csv", "episodes.csv", "evaluation.json", "oracle", NUMERICS_FILE)
"""The files that :func:`evaluate` writes into its ``out``."""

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
def check_scenario(scenario: str, name: str = "scenario") -> Scenario:
    """The scenario called ``scenario``; a :class:`~funnel_env.errors.ParamError` of ``name`` (the caller's
    parameter) if there is none."""
    from funnel_env.scenarios import get_scenario

    try:
        return get_scenario(scenario)
    except ValueError as exc:
        raise ParamError(name, f"{{param}}: {exc}") from None


def check_eval_task(scenario: str, dt: float, horizon: float | None, env_kwargs: dict[str, Any] | None = None) -> None:
    """Build the evaluation environment once, so that a bad ``dt``/``horizon`` fails before any work.

    Raises
    ------
    ParamError
        Naming ``dt`` (and ``horizon`` when it is given) and what the environment requires.
    """
    import gymnasium as gym

    import funnel_env  # noqa: F401 - registers FunnelArm-v0

    kw = {"scenario": scenario, "dt": dt, **(env_kwargs or {})}
    if horizon is not None:
        kw["horizon"] = horizon
    try:
        gym.make("FunnelArm-v0", **kw).close()
    except (TypeError, ValueError) as exc:
        given = f" {dt:g}" + (f", {{param:horizon}} {horizon:g}" if horizon is not None else " (scenario's horizon)")
        raise ParamError("dt", f"{{param}}{given}: {exc}") from None


def shielded(spec: PolicySpec, safety: SafetySpec | None) -> PolicySpec:
    """``spec`` behind the shield ``safety`` (unchanged for none), labelled ``NAME+res(BASE)+FILTER``.

    A saved agent that already acts through a shield (its JSON's ``safety``) cannot get another one.
    """
    if not safety:
        return spec
    if spec.safety:
        raise ParamError("safety", f"{{param}}: {spec.name} already acts through {spec.safety.to_dict()}")
    tag = "+".join(x for x in (safety.residual and f"res({safety.residual})", safety.filter_name) if x)
    scripted = spec.scripted or (spec.name if spec.agent is None and spec.factory is None and not spec.random else None)
    return PolicySpec(f"{spec.name}+{tag}", spec.env_kwargs, spec.agent, spec.factory, safety, spec.random, scripted)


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


# -- the study ----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Evaluation:
    """What :func:`evaluate` measured.

    Attributes
    ----------
    rows : list of dict
        The table (:data:`TABLE_COLUMNS`): the policy's row, then the oracle's on the same seeds (if any).
    batch : EpisodeBatch
        The policy's episodes.
    out : Path or None
        The directory written (complete), or None without ``out``.
    """

    rows: list[dict[str, Any]]
    batch: EpisodeBatch
    out: Path | None


def evaluate(
    policy: str,
    scenario: str = "paper",
    seeds: Sequence[int] = (0,),
    dt: float = 0.01,
    horizon: float | None = None,
    out: str | Path | None = None,
    safety: SafetySpec | None = None,
    oracle: str = "shipped",
) -> Evaluation:
    """Evaluate one policy on ``scenario`` over ``seeds``; write its tables into ``out`` (replaced when complete).

    Parameters
    ----------
    policy : str
        What :func:`runner.rollout.resolve_policy` takes: a scripted policy, a shipped or saved agent, a user
        policy ``package.module:factory``, ...
    scenario : str
    seeds : sequence of int
        One episode per seed (at most :data:`runner.seeds.MAX_EPISODES`).
    dt : float
        The control period.
    horizon : float, optional
        Override the scenario's horizon (a multiple of ``dt``).
    out : path, optional
        Write ``evaluation.csv``, ``episodes.csv`` and ``evaluation.json`` here (:data:`EVALUATE_OUTPUTS`;
        staged: the directory holds the old results or all of the new ones).
    safety : SafetySpec, optional
        Put the policy behind this shield (:func:`shielded`).
    oracle : {"shipped", "solve", "none"}
        Add the oracle's row and ``rms_over_oracle`` from the shipped results (``shipped``), solving the seeds
        they lack (``solve``, CasADi; cached in ``out/oracle``), or not at all (``none``).

    Raises
    ------
    ParamError
        Naming the parameter, before any work.
    """
    from runner.files import StagedDir, atomic_write, write_csv
    from runner.rollout import resolve_policy, run_episodes
    from runner.seeds import TRAIN_SEED_LIMIT

    if oracle not in _ORACLE_MODES:
        raise ParamError("oracle", f"{{param}} must be one of {list(_ORACLE_MODES)}, got {oracle!r}")
    check_scenario(scenario)
    spec = shielded(resolve_policy(policy), safety)
    check_eval_task(scenario, dt, horizon, spec.env_kwargs)
    seeds = list(seeds)
    stage = None
    if out is not None:  # "" is refused by StagedDir, not taken for no out
        stage = StagedDir(out, outputs=EVALUATE_OUTPUTS, command="funnel-arm evaluate")
    with stage or contextlib.nullcontext():
        if seeds and min(seeds) < TRAIN_SEED_LIMIT and spec.agent is not None:
            print(f"note: seeds below {TRAIN_SEED_LIMIT} are in the training range", file=sys.stderr)
        batch = run_episodes(spec, scenario, seeds, horizon=horizon, dt=dt)
        summary = batch.summary()
        row = table_row(spec.name, scenario, summary)
        cache = stage.path / "oracle" if stage is not None else None
        rows = [row] + ([] if oracle == "none" else _oracle_row(row, batch, scenario, dt, horizon, cache, oracle))
        if stage is not None:
            tmp = stage.path
            write_csv(tmp / "evaluation.csv", rows, TABLE_COLUMNS)
            per_ep = [{"seed": s, **ep} for s, ep in zip(batch.seeds, batch.episodes, strict=True)]
            write_csv(tmp / "episodes.csv", per_ep, tuple(per_ep[0]))
            doc = {"policy": policy, "scenario": scenario, "dt": dt, "seeds": seeds, "summary": summary}
            text = json.dumps(_json_safe(doc), indent=2, allow_nan=False)
            atomic_write(tmp / "evaluation.json", lambda p: p.write_text(text))
    return Evaluation(rows, batch, None if stage is None else stage.out)


_ORACLE_MODES = ("shipped", "solve", "none")


def _oracle_row(
    row: dict[str, Any],
    batch: EpisodeBatch,
    scenario: str,
    dt: float,
    horizon: float | None,
    cache: Path | None,
    oracle: str,
) -> list[dict[str, Any]]:
    """The oracle's row on the same seeds (:mod:`funnel_arm.experiments.oracle`); sets ``row``'s ``rms_over_oracle``."""
    import tempfile

    from funnel_arm.experiments.oracle import oracle_episodes, oracle_summary_episodes, rms_over_oracle
    from funnel_env.metrics import aggregate

    with tempfile.TemporaryDirectory() as tmp:
        orc = oracle_episodes(scenario, batch.seeds, dt, horizon, cache or Path(tmp), oracle == "solve")
    rms = {s: e["rms_error"] for s, e in zip(batch.seeds, batch.episodes, strict=True)}
    row["rms_over_oracle"] = rms_over_oracle(rms, orc)
    if not orc:
        return []
    return [{**table_row("oracle", scenario, aggregate(oracle_summary_episodes(orc))), "rms_over_oracle": 1.0}]
