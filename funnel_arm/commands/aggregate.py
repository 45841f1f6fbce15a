"""Interval estimates over training seeds (rliable): IQM and mean with stratified-bootstrap CIs, probability

The command line of :mod:`funnel_arm.experiments.aggregate` (``funnel-arm aggregate``).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from funnel_arm.commands.argtypes import int_at_least
from funnel_arm.experiments.aggregate import BOOTSTRAP_REPS, aggregate_runs
from funnel_arm.plots import aggregate_figures
from funnel_env.extras import require_extra

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``funnel-arm aggregate``."""
    parser.add_argument("--runs-csv", required=True, help="runs.csv of funnel-arm compare --runs")
    parser.add_argument("--out", required=True, help="output directory (replaced when complete)")
    parser.add_argument(
        "--reps",
        type=int_at_least(100),
        default=BOOTSTRAP_REPS,
        help=f"bootstrap replications (default {BOOTSTRAP_REPS})",
    )
    parser.add_argument("--no-plots", action="store_true", help="skip the figures")


def run(args: argparse.Namespace) -> int:
    """``funnel-arm aggregate``."""
    require_extra("rliable", what="the interval estimates")
    t0 = time.time()
    if not args.no_plots:
        require_extra("matplotlib", what="the plots (or --no-plots)")
    figures = None if args.no_plots else aggregate_figures
    files = aggregate_runs(args.runs_csv, args.out, reps=args.reps, figures=figures)
    print(f"wrote {', '.join(str(Path(args.out) / f) for f in files)} in {time.time() - t0:.0f} s")
    return 0
