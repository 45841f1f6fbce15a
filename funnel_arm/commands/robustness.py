"""Robustness sweep: every policy against sensor noise, delay, actuator lag, torque noise, plant mismatch,

The command line of :mod:`funnel_arm.experiments.robustness` (``funnel-arm robustness``).
"""

from __future__ import annotations

import argparse
import sys

from funnel_arm.commands.argtypes import int_at_least
from funnel_arm.experiments.robustness import CACHE, CRITERIA, RobustnessConfig, format_scores, run_robustness
from funnel_arm.plots import robustness_figures
from funnel_env.extras import require_extra

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``funnel-arm robustness``."""
    parser.add_argument("--out", required=True, help="output directory (written atomically)")
    parser.add_argument(
        "--policies",
        nargs="+",
        default=None,
        help="scripted policies, shipped agents (ppo, sac, td3) or agent paths (default: all of both)",
    )
    parser.add_argument("--criteria", nargs="+", default=None, help=f"criteria (default: all of {list(CRITERIA)})")
    parser.add_argument(
        "--levels",
        nargs="+",
        default=None,
        help="N (that many of each criterion's default levels) and/or CRITERION=V1,V2,... (explicit values)",
    )
    parser.add_argument("--seeds", type=int, default=None, help="episodes per level (default 20, --quick 8)")
    parser.add_argument("--scenario", default="random", help="base scenario (default random, held-out seeds)")
    parser.add_argument(
        "--workers", type=int_at_least(0), default=None, help="local worker processes (default: the cores)"
    )
    parser.add_argument(
        "--ray-address", default=None, help="run the jobs on the Ray cluster at ADDR (default: $RAY_ADDRESS)"
    )
    parser.add_argument("--quick", action="store_true", help="4 levels per criterion, 8 seeds, a 3 x 3 map")
    parser.add_argument("--horizon", type=float, default=None, help="override the scenario's horizon (s)")
    parser.add_argument(
        "--dt", type=float, default=0.01, help="base control period of every criterion but dt (default 0.01 s)"
    )
    parser.add_argument("--no-map", action="store_true", help="skip the (mismatch x disturbance) map")
    parser.add_argument("--no-plots", action="store_true", help="skip the figures")


def run(args: argparse.Namespace) -> int:
    """``funnel-arm robustness``: 0 on success, 1 if a job failed (``--out`` is unchanged, the finished jobs are
    in ``OUT.partial``); bad input raises (the command line's exit 2)."""
    if not args.no_plots:
        require_extra("matplotlib", what="the figures (or --no-plots)")
    config = RobustnessConfig(
        policies=args.policies,
        criteria=args.criteria,
        levels=args.levels,
        seeds=args.seeds,
        scenario=args.scenario,
        quick=args.quick,
        horizon=args.horizon,
        dt=args.dt,
        map_grid=not args.no_map,
    )
    figures = None if args.no_plots else robustness_figures
    res = run_robustness(config, args.out, args.workers, args.ray_address, figures, progress=sys.stderr)
    print(format_scores(res.scores))
    if res.partial is not None:
        done = sum(1 for _ in (res.partial / CACHE).glob("[!.]*.json"))
        if res.failures:
            print(f"funnel-arm robustness: {len(res.failures)} jobs failed:", file=sys.stderr)
            for r in res.failures:
                print(f"  {r.params}: {r.error}", file=sys.stderr)
        if res.lost:
            print(f"funnel-arm robustness: {res.lost}", file=sys.stderr)
        print(
            f"funnel-arm robustness: {res.out} is unchanged; the results of the {done} of {res.jobs} jobs that "
            f"finished are in {res.partial} (run the same command again to run only the missing jobs)",
            file=sys.stderr,
        )
        return 1
    print(
        f"{res.episodes} episodes in {res.seconds:.1f} s: {res.throughput:.0f} episodes/s"
        + (f" ({res.cached} jobs from an earlier run's cache)" if res.cached else "")
        + f"; wrote {', '.join(res.files)} into {res.out}"
    )
    return 0
