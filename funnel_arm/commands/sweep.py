"""Training sweep: several seeds of every algorithm, each an ordinary training run, locally or on Ray.

The command line of :mod:`funnel_arm.experiments.sweep` (``funnel-arm sweep``).
"""

from __future__ import annotations

import argparse
import sys
import time

from funnel_arm.commands.argtypes import int_at_least, int_in
from funnel_arm.experiments.sweep import SweepSettings, parse_algos, parse_hyperparams, parse_seeds, sweep
from funnel_env.extras import require_extra
from funnel_env.vector import MAX_ARM_STEPS

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``funnel-arm sweep``."""
    parser.add_argument(
        "--algos",
        default="ppo,sac,td3",
        help=(
            "algorithms, comma-separated; ALGO+res, ALGO+filter, ALGO+res+filter, ALGO+robust, ALGO+res+robust, "
            "ALGO+robust-single too"
        ),
    )
    parser.add_argument("--seeds", default="0-4", help="training seeds: 0-4, 0,2,5 or 3 (default 0-4)")
    parser.add_argument("--out", required=True, help="sweep directory (OUT/ALGO/seed-S per run)")
    parser.add_argument(
        "--timesteps", type=int_at_least(1), default=None, help="steps per run (default: the shipped agent's)"
    )
    parser.add_argument(
        "--eval-freq",
        type=int_at_least(0),
        default=None,
        help="steps between evaluations (default 10000)",
    )
    parser.add_argument("--eval-episodes", type=int_at_least(1), default=20, help="held-out episodes per evaluation")
    parser.add_argument(
        "--checkpoint-freq",
        type=int_at_least(0),
        default=None,
        help="steps between checkpoints (default: --eval-freq's)",
    )
    parser.add_argument(
        "--n-envs", type=int_in(1, MAX_ARM_STEPS), default=None, help="parallel envs (default: the shipped agent's)"
    )
    parser.add_argument(
        "--hyperparams",
        action="append",
        default=[],
        metavar="ALGO=PATH",
        help="a zoo-format YAML for one algorithm (or a base algorithm and its variants); repeatable",
    )
    parser.add_argument(
        "--intervention-penalty",
        type=float,
        default=0.0,
        metavar="W",
        help="the safe variants' reward is lowered by W |u_applied - u_agent| / u_max (default 0)",
    )
    parser.add_argument(
        "--workers", type=int_at_least(0), default=None, help="local worker processes (default: the cores)"
    )
    parser.add_argument("--ray-address", default=None, help="train on the Ray cluster at ADDR (default: $RAY_ADDRESS)")


def run(args: argparse.Namespace) -> int:
    """``funnel-arm sweep``: 0 when every run is finished, 1 if a run failed (re-run to retry), 2 on bad input."""
    from funnel_arm.experiments.executor import ClusterLost

    require_extra("yaml", "stable_baselines3", "torch", what="training")
    t0 = time.time()
    algos = parse_algos(args.algos)
    seeds = parse_seeds(args.seeds)
    settings = SweepSettings(
        timesteps=args.timesteps,
        eval_freq=args.eval_freq,
        checkpoint_freq=args.checkpoint_freq,
        n_envs=args.n_envs,
        hyperparams=parse_hyperparams(args.hyperparams, algos),
        eval_episodes=args.eval_episodes,
        intervention_penalty=args.intervention_penalty,
    )
    try:
        plans, results = sweep(args.out, algos, seeds, settings, workers=args.workers, ray_address=args.ray_address)
    except ClusterLost as exc:
        print(f"funnel-arm sweep: {exc}; the runs keep their checkpoints: run the same command again", file=sys.stderr)
        return 1
    failed = [r for r in results if not r.ok]
    print(f"sweep: {len(results) - len(failed)} runs trained, {len(failed)} failed, in {time.time() - t0:.0f} s")
    if failed:
        for r in failed:
            print(f"funnel-arm sweep: {r.params}: {r.error}", file=sys.stderr)
        return 1
    print(f"every run is finished; evaluate them with: funnel-arm compare --runs {args.out} --out RESULTS")
    return 0
