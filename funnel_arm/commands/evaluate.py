"""Evaluate a scripted policy (by name) or a saved agent (by path) on a scenario, over held-out seeds.

The command line of :mod:`funnel_arm.experiments.evaluate` (``funnel-arm evaluate``).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from funnel_arm.commands.argtypes import finite_float, int_at_least, int_in
from funnel_arm.experiments.evaluate import (
    TABLE_COLUMNS,
    _json_safe,
    check_eval_task,
    check_scenario,
    format_table,
    shielded,
    table_row,
)
from funnel_env.metrics import aggregate
from funnel_env.numerics import NUMERICS_FILE
from runner.files import StagedDir, atomic_write, write_csv
from runner.rollout import EpisodeBatch, resolve_policy, run_episodes
from runner.seeds import COMPARE_SEED_BASE, MAX_EPISODES, TRAIN_SEED_LIMIT

if TYPE_CHECKING:
    from baselines.safety import SafetySpec

__all__ = ["add_arguments", "add_shield_arguments", "safety_from_args", "run"]


EVALUATE_OUTPUTS = ("evaluation.csv", "episodes.csv", "evaluation.json", "oracle", NUMERICS_FILE)
"""The files ``funnel-arm evaluate --out DIR`` writes."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``funnel-arm evaluate``."""
    parser.add_argument(
        "--policy",
        required=True,
        help="a scripted policy name (funnel-lin, ...), a shipped agent's name (sac, ...), a saved agent .zip, "
        "package.module:factory "
        "(a callable taking the env's TaskSpec and returning an object with SB3's predict), random, or an "
        "attacker (adv-bang, ..., adv-learned)",
    )
    parser.add_argument("--scenario", default="paper", help="paper, long, random or mismatch (default paper)")
    parser.add_argument(
        "--episodes", type=int_in(1, MAX_EPISODES), default=1, help="number of episodes (seeds SEED, SEED+1, ...)"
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
    from baselines.safety import DEFAULT_RESIDUAL_BOUND

    parser.add_argument(
        "--filter", default=None, choices=tuple(_filter_names()), help="evaluate behind this safety filter"
    )
    parser.add_argument(
        "--residual", default=None, metavar="POLICY", help="the policy's actions are residuals on this scripted policy"
    )
    parser.add_argument(
        "--residual-bound",
        type=finite_float(0.0),
        default=None,
        metavar="R",
        help=f"residual bound, N m (default {DEFAULT_RESIDUAL_BOUND:g})",
    )


def safety_from_args(args: argparse.Namespace) -> SafetySpec:
    """The shield of ``--filter`` / ``--residual`` / ``--residual-bound`` (falsy for none), checked."""
    from baselines.safety import SafetySpec

    try:
        return SafetySpec.check(args.residual, args.residual_bound, args.filter, flags={"residual": "--residual"})
    except ValueError as exc:
        raise ValueError(f"--{str(exc).split(' ', 1)[0].replace('_', '-')}: {exc}") from None


def _oracle_row(row: dict[str, Any], batch: EpisodeBatch, args: argparse.Namespace, out: Path | None) -> list[dict]:
    """The oracle's row on the same seeds (:mod:`funnel_arm.experiments.oracle`); sets ``row``'s ``rms_over_oracle``."""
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
    spec = shielded(resolve_policy(args.policy, flag="--policy", user_flag="--policy"), safety_from_args(args))
    check_eval_task(args.scenario, args.dt, args.horizon, spec.env_kwargs)
    stage = None
    if args.out is not None:  # "" is refused by StagedDir, not taken for no --out
        stage = StagedDir(args.out, "--out", outputs=EVALUATE_OUTPUTS, command="funnel-arm evaluate")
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
            text = json.dumps(_json_safe(doc), indent=2, allow_nan=False)
            atomic_write(tmp / "evaluation.json", lambda p: p.write_text(text))
    if stage is not None:
        out = stage.out
        print(f"wrote {out / 'evaluation.csv'}, {out / 'episodes.csv'}, {out / 'evaluation.json'}")
    return 0


def _filter_names() -> list[str]:
    """The safety filters' names (:data:`baselines.safety.FILTER_NAMES`)."""
    from baselines.safety import FILTER_NAMES

    return list(FILTER_NAMES)
