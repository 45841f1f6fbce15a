"""Evaluate a scripted policy (by name) or a saved agent (by path) on a scenario, over held-out seeds.

One loop serves both kinds: a policy is anything with stable-baselines3's
``predict(obs, state=None, episode_start=None, deterministic=True)``; the scripted policies of
:mod:`baselines` are built from the evaluation environment's task, a saved agent is wrapped in
:class:`SB3Agent` (which applies its VecNormalize observation statistics). Every episode of a batch runs
in one vector environment (one sub-environment per seed) and is summarised by
:func:`funnel_env.metrics.summarize`; :func:`funnel_env.metrics.aggregate` gives mean and spread.

Saved agents are three files with one stem: ``NAME.zip`` (the SB3 model), ``NAME.pkl`` (VecNormalize
statistics, optional) and ``NAME.json`` (algorithm, environment keyword arguments, seed, versions).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from funnel_arm.argtypes import finite_float, int_at_least
from funnel_env.metrics import aggregate
from train.config import COMPARE_SEED_BASE, TRAIN_SEED_LIMIT, check_safety
from train.files import StagedDir, write_csv
from train.rollout import EpisodeBatch, PolicySpec, resolve_policy, run_episodes

__all__ = [
    "TABLE_COLUMNS",
    "table_row",
    "format_table",
    "add_arguments",
    "run",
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
)
"""The columns of every results table (``benchmark.csv``, ``evaluate``'s CSV).

The first twelve are the benchmark's metrics; ``t_end`` (mean time at which the episodes ended) follows,
so that a failed run's small errors, measured only until it terminated, are not mistaken for good
tracking; ``rms_over_oracle`` is the mean RMS error over the oracle's on the same seeds
(:mod:`funnel_arm.experiments.oracle`); ``intervention_fraction`` (steps on which a residual's bound or a
safety filter changed the agent's torque) and ``mean_correction`` (mean ``|u_applied - u_agent|``, N m) are
empty for policies that act without one."""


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


# -- CLI ---------------------------------------------------------------------------------------------
EVALUATE_OUTPUTS = ("evaluation.csv", "episodes.csv", "evaluation.json", "oracle")
"""The files ``funnel-arm evaluate --out DIR`` writes."""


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


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``funnel-arm evaluate``."""
    parser.add_argument(
        "--policy",
        required=True,
        help="a scripted policy name (funnel-lin, ...), a saved agent .zip, package.module:factory "
        "(a callable taking the env's TaskSpec and returning an object with SB3's predict), or random",
    )
    parser.add_argument("--scenario", default="paper", help="paper, long, random or mismatch (default paper)")
    parser.add_argument(
        "--episodes", type=int_at_least(1), default=1, help="number of episodes (seeds SEED, SEED+1, ...)"
    )
    parser.add_argument(
        "--seed",
        type=int_at_least(0),
        default=COMPARE_SEED_BASE,
        help=f"first seed (default {COMPARE_SEED_BASE}, held out)",
    )
    parser.add_argument("--dt", type=finite_float(0.0), default=0.01, help="control period in s (default 0.01)")
    parser.add_argument(
        "--horizon", type=finite_float(0.0), default=None, help="override the scenario's horizon (s, a multiple of dt)"
    )
    parser.add_argument("--out", default=None, help="directory for evaluation.csv, evaluation.json and episodes.csv")
    parser.add_argument("--no-oracle", action="store_true", help="skip the oracle row and rms_over_oracle")
    parser.add_argument(
        "--solve-oracle", action="store_true", help="solve the oracle for seeds the shipped results lack (CasADi)"
    )
    add_shield_arguments(parser)


def add_shield_arguments(parser: argparse.ArgumentParser) -> None:
    """``--filter``, ``--residual`` and ``--residual-bound``: put the policies behind a shield."""
    parser.add_argument(
        "--filter", default=None, choices=tuple(_filter_names()), help="evaluate behind this safety filter"
    )
    parser.add_argument(
        "--residual", default=None, metavar="POLICY", help="the policy's actions are residuals on this scripted policy"
    )
    parser.add_argument(
        "--residual-bound", type=finite_float(0.0), default=None, metavar="R", help="residual bound, N m (default 2)"
    )


def safety_from_args(args: argparse.Namespace) -> dict[str, Any]:
    """The shield of ``--filter`` / ``--residual`` / ``--residual-bound`` (``{}`` for none), checked."""
    try:
        return check_safety(args.residual, args.residual_bound, args.filter)
    except ValueError as exc:
        raise ValueError(f"--{str(exc).split(' ', 1)[0].replace('_', '-')}: {exc}") from None


def shielded(spec: PolicySpec, safety: dict[str, Any]) -> PolicySpec:
    """``spec`` behind the shield ``safety`` (unchanged for ``{}``), labelled ``NAME+res(BASE)+FILTER``.

    A saved agent that already acts through a shield (its JSON's ``safety``) cannot get another one.
    """
    if not safety:
        return spec
    if spec.safety:
        raise ValueError(f"--filter/--residual: {spec.name} already acts through {spec.safety}")
    tag = "+".join(x for x in (safety.get("residual") and f"res({safety['residual']})", safety.get("filter")) if x)
    scripted = spec.scripted or (spec.name if spec.agent is None and spec.factory is None and not spec.random else None)
    return PolicySpec(
        f"{spec.name}+{tag}", spec.env_kwargs, spec.agent, spec.factory, dict(safety), spec.random, scripted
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


def _oracle_row(row: dict[str, Any], batch: EpisodeBatch, args: argparse.Namespace, out: Path | None) -> list[dict]:
    """The oracle's row on the same seeds (:mod:`~funnel_arm.experiments.oracle`), ``row``'s ``rms_over_oracle`` set."""
    import tempfile

    from funnel_arm.experiments.oracle import oracle_episodes, oracle_summary_episodes, rms_over_oracle

    with tempfile.TemporaryDirectory() as tmp:
        cache = out / "oracle" if out is not None else Path(tmp)
        orc = oracle_episodes(args.scenario, batch.seeds, args.dt, args.horizon, cache, args.solve_oracle)
    rms = {s: e["rms_error"] for s, e in zip(batch.seeds, batch.episodes, strict=True)}
    row["rms_over_oracle"] = rms_over_oracle(rms, orc)
    if not orc:
        return []
    return [{**table_row("oracle", args.scenario, aggregate(oracle_summary_episodes(orc))), "rms_over_oracle": 1.0}]


def run(args: argparse.Namespace) -> int:
    """``funnel-arm evaluate``: print a table, write CSV/JSON (into ``--out``, replaced only when complete)."""
    check_scenario(args.scenario)
    spec = shielded(resolve_policy(args.policy), safety_from_args(args))
    check_eval_task(args.scenario, args.dt, args.horizon, spec.env_kwargs)
    stage = StagedDir(args.out, outputs=EVALUATE_OUTPUTS, command="funnel-arm evaluate") if args.out else None
    with stage or contextlib.nullcontext():
        seeds = list(range(args.seed, args.seed + args.episodes))
        if args.seed < TRAIN_SEED_LIMIT and spec.agent is not None:
            print(f"note: seeds below {TRAIN_SEED_LIMIT} are in the training range", file=sys.stderr)
        batch = run_episodes(spec, args.scenario, seeds, horizon=args.horizon, dt=args.dt)
        summary = batch.summary()
        row = table_row(spec.name, args.scenario, summary)
        rows = [row] + ([] if args.no_oracle else _oracle_row(row, batch, args, stage.path if stage else None))
        print(format_table(rows))
        if stage is not None:
            tmp = stage.path
            write_csv(tmp / "evaluation.csv", rows, TABLE_COLUMNS)
            per_ep = [{"seed": s, **ep} for s, ep in zip(batch.seeds, batch.episodes, strict=True)]
            write_csv(tmp / "episodes.csv", per_ep, tuple(per_ep[0]))
            doc = {"policy": args.policy, "scenario": args.scenario, "dt": args.dt, "seeds": seeds, "summary": summary}
            (tmp / "evaluation.json").write_text(json.dumps(_json_safe(doc), indent=2, allow_nan=False))
    if stage is not None:
        out = stage.out
        print(f"wrote {out / 'evaluation.csv'}, {out / 'episodes.csv'}, {out / 'evaluation.json'}")
    return 0


def _filter_names() -> list[str]:
    """The safety filters' names (:data:`baselines.safety.FILTERS`)."""
    from baselines.safety import FILTERS

    return list(FILTERS)
