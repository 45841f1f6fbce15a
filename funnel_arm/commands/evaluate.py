"""Evaluate a scripted policy (by name) or a saved agent (by path) on a scenario, over held-out seeds.

The command line of :mod:`funnel_arm.experiments.evaluate` (``funnel-arm evaluate``).
"""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

from funnel_arm.commands.argtypes import add_filter_argument, finite_float, int_at_least, int_in
from runner.seeds import COMPARE_SEED_BASE, MAX_EPISODES

if TYPE_CHECKING:
    from baselines.safety import SafetySpec

__all__ = ["PARAM_FLAGS", "add_arguments", "add_shield_arguments", "safety_from_args", "run"]

PARAM_FLAGS = {"filter_name": "--filter", "factory": "--policy", "safety": "--filter/--residual"}
"""The flags of the library's parameters that are spelled otherwise (the rest: each option's ``dest``)."""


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
    oracle = parser.add_mutually_exclusive_group()
    oracle.add_argument("--no-oracle", action="store_true", help="skip the oracle row and rms_over_oracle")
    oracle.add_argument(
        "--solve-oracle", action="store_true", help="solve the oracle for seeds the shipped results lack (CasADi)"
    )
    add_shield_arguments(parser)


def add_shield_arguments(parser: argparse.ArgumentParser) -> None:
    """``--filter``, ``--residual`` and ``--residual-bound``: put the policies behind a shield."""
    from baselines.safety import DEFAULT_RESIDUAL_BOUND

    add_filter_argument(parser, default=None, help="evaluate behind this safety filter")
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

    return SafetySpec(args.residual, args.residual_bound, args.filter)


def run(args: argparse.Namespace) -> int:
    """``funnel-arm evaluate``: print a table, write CSV/JSON (into ``--out``, replaced only when complete)."""
    from funnel_arm.experiments.evaluate import evaluate, format_table

    seeds = range(args.seed, args.seed + args.episodes)
    oracle = "none" if args.no_oracle else "solve" if args.solve_oracle else "shipped"
    result = evaluate(
        args.policy, args.scenario, seeds, args.dt, args.horizon, args.out, safety_from_args(args), oracle
    )
    print(format_table(result.rows))
    if result.out is not None:
        out = result.out
        print(f"wrote {out / 'evaluation.csv'}, {out / 'episodes.csv'}, {out / 'evaluation.json'}")
    return 0
