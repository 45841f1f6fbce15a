"""``funnel-arm oracle``: the optimal-control lower bound of the tracking error, for many episodes.

The command line of :mod:`funnel_arm.experiments.oracle` (``funnel-arm oracle``).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from funnel_arm.commands.argtypes import finite_float, int_at_least, int_in
from funnel_arm.experiments.oracle import run_policy_many, solve_many
from funnel_env.extras import require_extra
from runner.seeds import COMPARE_SEED_BASE, MAX_EPISODES

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``funnel-arm oracle``."""
    parser.add_argument("--scenario", default="paper", help="paper, long, random or mismatch (default paper)")
    parser.add_argument("--episodes", type=int_in(1, MAX_EPISODES), default=1, help="number of seeds (default 1)")
    parser.add_argument(
        "--seed",
        type=int_at_least(0),
        default=COMPARE_SEED_BASE,
        help=f"first seed (default {COMPARE_SEED_BASE}, the first held-out seed of funnel-arm compare)",
    )
    parser.add_argument("--dt", type=finite_float(0.0), default=0.01, help="control period (default 0.01 s)")
    parser.add_argument("--horizon", type=finite_float(0.0), default=None, help="episode length (default: scenario's)")
    parser.add_argument("--workers", type=int_at_least(0), default=None, help="local worker processes (default: cores)")
    parser.add_argument("--ray-address", default=None, help="run the solves as Ray tasks on this cluster")
    parser.add_argument("--out", default="oracle", help="output directory (default oracle); resumed if it exists")
    parser.add_argument(
        "--policy",
        default=None,
        help="instead of the oracle: run this scripted policy (e.g. mpc) closed loop on the seeds, in parallel, "
        "into DIR/episodes.csv",
    )


def _run_policy(args: argparse.Namespace, seeds: list[int], t0: float) -> int:
    """``funnel-arm oracle --policy NAME``: the policy's closed-loop episodes into ``DIR/episodes.csv``."""
    from baselines import POLICIES

    if args.policy not in POLICIES:
        raise ValueError(f"--policy must be one of {sorted(POLICIES)}, got {args.policy!r}")
    rows = run_policy_many(
        args.policy, args.scenario, seeds, args.out, args.dt, args.horizon, args.workers, args.ray_address
    )
    if rows:
        rms = sum(r["rms_error"] for r in rows) / len(rows)
        print(
            f"{args.policy} on {args.scenario}: {len(rows)} episodes, {sum(bool(r['success']) for r in rows)} "
            f"successful, mean RMS error {rms:.6f} rad, {sum(r['fallbacks'] for r in rows)} solver fallbacks"
        )
    print(f"wrote {Path(args.out) / 'episodes.csv'} in {time.time() - t0:.0f} s")
    return 0 if len(rows) == len(seeds) else 1


def run(args: argparse.Namespace) -> int:
    """``funnel-arm oracle``."""
    from funnel_arm.experiments.evaluate import check_scenario

    t0 = time.time()
    check_scenario(args.scenario)
    try:
        from funnel_env.env import FunnelArmEnv

        FunnelArmEnv(args.scenario, dt=args.dt, horizon=args.horizon)
    except ValueError as exc:
        raise ValueError(f"--dt/--horizon: {exc}") from None
    out = Path(args.out)
    if not str(args.out).strip():
        raise ValueError("--out: empty; give a directory")
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out: {out} is a file, not a directory")
    seeds = list(range(args.seed, args.seed + args.episodes))
    if args.policy is not None:
        return _run_policy(args, seeds, t0)
    require_extra("casadi", what="funnel-arm oracle")
    rows = solve_many(args.scenario, seeds, args.out, args.dt, args.horizon, args.workers, args.ray_address)
    ok = [r for r in rows if r["converged"]]
    bad = [r for r in rows if not r["converged"]]
    if rows:
        rms = sum(r["rms_error"] for r in rows) / len(rows)
        succ = sum(bool(r["success"]) for r in rows)
        print(
            f"oracle on {args.scenario}: {len(rows)} episodes, {len(ok)} converged, {succ} successful, "
            f"mean RMS error {rms:.6f} rad, max funnel ratio {max(r['max_funnel_ratio'] for r in rows):.4f}"
        )
    for r in bad:
        print(f"  seed {r['seed']}: IPOPT status {r['status']}")
    print(f"wrote {Path(args.out) / 'oracle.csv'} and {Path(args.out) / 'torques.npz'} in {time.time() - t0:.0f} s")
    return 0 if len(rows) == len(seeds) else 1
