"""Compare every scripted baseline and every shipped agent on every scenario (the benchmark's main job).

The command line of :mod:`funnel_arm.experiments.compare` (``funnel-arm compare``).
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace
from pathlib import Path

from funnel_arm.commands.argtypes import finite_float, int_at_least, int_in
from funnel_arm.commands.evaluate import add_shield_arguments, safety_from_args
from funnel_arm.experiments.compare import (
    COMPARE_OUTPUTS,
    SCENARIO_ORDER,
    CompareConfig,
    check_scenarios,
    compare,
    resolve_agents,
    retrain_agents,
    scenario_seeds,
)
from funnel_arm.experiments.evaluate import format_table
from funnel_arm.plots import aggregate_figures, compare_figures
from funnel_env.extras import require_extra
from runner.agents import shipped_agents
from runner.files import StagedDir
from runner.seeds import MAX_EPISODES

__all__ = ["PARAM_FLAGS", "add_arguments", "run"]

PARAM_FLAGS = {
    "policies": "--policies/--policy",
    "factory": "--policy",
    "filter_name": "--filter",
    "safety": "--filter/--residual",
    "timesteps": "--retrain-timesteps",
}
"""The flags of the library's parameters that are spelled otherwise (the rest: each option's ``dest``)."""


def _run_runs(args: argparse.Namespace) -> int:
    """``funnel-arm compare --runs DIR``: evaluate every run of a sweep, then aggregate over its seeds."""
    from funnel_arm.experiments.aggregate import AGGREGATE_OUTPUTS, write_aggregate
    from funnel_arm.experiments.sweep import evaluate_runs

    t0 = time.time()
    for flag, used in (("--retrain", args.retrain), ("--agents", args.agents is not None), ("--policy", args.policy)):
        if used:
            raise ValueError(f"--runs: cannot be combined with {flag}")
    shield = (("--filter", args.filter), ("--residual", args.residual), ("--residual-bound", args.residual_bound))
    for flag, value in shield:
        if value is not None:
            raise ValueError(
                f"--runs: cannot be combined with {flag} (each run is evaluated as it was trained, behind the "
                "safety configuration of its ALGO+res/+filter directory)"
            )
    require_extra("stable_baselines3", "torch", "rliable", what="--runs")
    scenarios = check_scenarios(args.scenarios)
    seeds = {sc: scenario_seeds(sc, args.episodes_random, args.episodes_mismatch) for sc in scenarios}
    refs = ["funnel-lin"] if args.policies is None else list(args.policies)
    with StagedDir(args.out, outputs=AGGREGATE_OUTPUTS, command="funnel-arm compare --runs") as stage:
        evaluate_runs(args.runs, stage.path, seeds, args.dt, args.horizon, refs, workers=args.workers)
        files = ["runs.csv", "episodes.csv"]
        figures = None if args.no_plots else aggregate_figures
        files += write_aggregate(stage.path / "runs.csv", stage.path, figures=figures)
    print(f"wrote {', '.join(str(Path(args.out) / f) for f in files)} in {time.time() - t0:.0f} s")
    return 0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``funnel-arm compare``."""
    parser.add_argument("--out", default="results", help="output directory (default results), replaced when complete")
    parser.add_argument("--retrain", action="store_true", help="train the shipped agents afresh first")
    parser.add_argument(
        "--episodes-random", type=int_in(1, MAX_EPISODES), default=100, help="held-out seeds of random (default 100)"
    )
    parser.add_argument(
        "--episodes-mismatch", type=int_in(1, MAX_EPISODES), default=20, help="held-out seeds of mismatch (default 20)"
    )
    parser.add_argument(
        "--dt", type=finite_float(0.0), default=0.01, help="control period of every policy (default 0.01 s)"
    )
    parser.add_argument("--policies", nargs="*", default=None, help="scripted policies (default: all)")
    parser.add_argument(
        "--policy",
        action="append",
        default=[],
        metavar="MODULE:FACTORY",
        help="also a user policy: package.module:factory (a callable taking the env's TaskSpec and returning an "
        "object with SB3's predict); repeatable",
    )
    parser.add_argument("--agents", nargs="*", default=None, help="saved agents .zip (default: train/agents/*.zip)")
    parser.add_argument("--scenarios", nargs="*", default=list(SCENARIO_ORDER), help="scenarios (default: all)")
    parser.add_argument("--horizon", type=finite_float(0.0), default=None, help="override every scenario's horizon (s)")
    parser.add_argument(
        "--retrain-timesteps", type=int_at_least(1), default=None, help="with --retrain: steps per agent (>= 1)"
    )
    parser.add_argument("--no-plots", action="store_true", help="skip the figures")
    oracle = parser.add_mutually_exclusive_group()
    oracle.add_argument("--no-oracle", action="store_true", help="skip the oracle row and rms_over_oracle")
    oracle.add_argument(
        "--solve-oracle", action="store_true", help="solve the oracle for seeds the shipped results lack (CasADi)"
    )
    parser.add_argument(
        "--runs",
        default=None,
        metavar="DIR",
        help="instead: evaluate every run of a funnel-arm sweep directory and aggregate over seeds "
        "(funnel_arm.experiments.aggregate)",
    )
    parser.add_argument("--workers", type=int_at_least(0), default=None, help="with --runs: worker processes")
    add_shield_arguments(parser)


def run(args: argparse.Namespace) -> int:
    """``funnel-arm compare``."""
    from baselines import POLICIES, SLOW_POLICIES

    t0 = time.time()
    if args.runs is not None:
        return _run_runs(args)
    if args.retrain_timesteps is not None and not args.retrain:
        raise ValueError("--retrain-timesteps needs --retrain")
    default_policies = args.policies is None and not args.policy
    policies = [n for n in POLICIES if n not in SLOW_POLICIES] if args.policies is None else list(args.policies)
    policies += args.policy
    agents = args.agents if args.agents is not None else [str(a) for a in shipped_agents()]
    if agents:
        require_extra("stable_baselines3", "torch", what="saved agents (or --agents with none)")
    if args.retrain:
        require_extra("yaml", what="--retrain")
    config = CompareConfig(  # checked here, once, before any work (the retraining included)
        policies=None if default_policies else policies,
        agents=agents,
        scenarios=tuple(args.scenarios),
        episodes_random=args.episodes_random,
        episodes_mismatch=args.episodes_mismatch,
        dt=args.dt,
        horizon=args.horizon,
        oracle=not args.no_oracle,
        solve_oracle=args.solve_oracle,
    )
    if not policies and not agents:
        raise ValueError("nothing to compare: --policies and --agents are both empty")
    if args.retrain:  # every agent file checked before the retraining (compare checks the new ones after it)
        resolve_agents(agents)
    if not args.no_plots:
        require_extra("matplotlib", what="the figures (or --no-plots)")
    safety = safety_from_args(args)
    stage = StagedDir(args.out, outputs=COMPARE_OUTPUTS, command="funnel-arm compare")
    try:
        if args.retrain:
            t1 = time.time()
            fresh = retrain_agents([Path(a) for a in agents], stage.path, args.retrain_timesteps)
            print(f"retraining {len(fresh)} agents took {time.time() - t1:.0f} s")
            config = replace(config, agents=tuple(str(a) for a in fresh))
        figures = None if args.no_plots else compare_figures
        rows = compare(config, stage, figures, safety or None)
    except BaseException:
        stage.discard()
        raise
    print(format_table(rows))
    out = Path(args.out)
    written = ["benchmark.csv", "benchmark.md", "episodes.csv"]
    if not args.no_plots:
        figs = ("paper_trajectories.png", "random_distribution.png", "paper_shield.png", "realtime.png")
        written += [f for f in figs if (out / f).exists()]
    print(f"wrote {', '.join(str(out / f) for f in written)} in {time.time() - t0:.0f} s")
    return 0
