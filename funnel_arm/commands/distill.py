"""``funnel-arm distill``: a network distilled from the MPC by DAgger (:mod:`train.distill`).

The episodes of each round run as jobs of :mod:`funnel_arm.experiments.executor` (local worker processes,
or Ray with ``--ray-address``/``RAY_ADDRESS``); a progress bar counts them. The run directory is resumable:
a restart with the same settings continues after the last finished round.
"""

from __future__ import annotations

import argparse
import shlex
import sys
import time
from pathlib import Path
from typing import Any

from funnel_arm.commands.argtypes import finite_float, int_at_least
from funnel_env.extras import require_extra
from train.config import TRAIN_SEED_LIMIT

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``funnel-arm distill``."""
    parser.add_argument("--out", required=True, help="run directory (resumed if it holds a distillation)")
    parser.add_argument("--rounds", type=int_at_least(1), default=8, help="DAgger rounds (default 8)")
    parser.add_argument(
        "--episodes-per-round", type=int_at_least(1), default=15, help="episodes per round (default 15)"
    )
    parser.add_argument("--steps", type=int_at_least(1), default=4000, help="Adam steps per round (default 4000)")
    parser.add_argument("--hidden", type=int_at_least(1), nargs="+", default=[256, 256], help="hidden widths")
    parser.add_argument("--lr", type=finite_float(0.0), default=1e-3, help="Adam's learning rate (default 1e-3)")
    parser.add_argument("--batch", type=int_at_least(1), default=256, help="minibatch rows (default 256)")
    parser.add_argument(
        "--seed", type=int_at_least(0), default=0, help=f"seed of episodes, mixing and fit, < {TRAIN_SEED_LIMIT}"
    )
    parser.add_argument("--scenario", default="random", help="training scenario (default random, training seeds)")
    parser.add_argument(
        "--horizon", type=finite_float(0.0), default=None, help="training episodes' length in s (default: scenario's)"
    )
    parser.add_argument("--workers", type=int_at_least(0), default=None, help="local worker processes (default: cores)")
    parser.add_argument("--ray-address", default=None, help="label on the Ray cluster at ADDR (default: $RAY_ADDRESS)")


def _mapper(workers: int | None, ray_address: str | None, bar: Any) -> Any:
    from funnel_arm.experiments.executor import Job, run_jobs

    def map_episodes(fn: Any, kwargs_list: list[dict[str, Any]]) -> list[Any]:
        jobs = [Job(fn, kwargs=kw, params={"seed": kw["seed"], "beta": kw["beta"]}) for kw in kwargs_list]
        results = run_jobs(jobs, workers=workers, ray_address=ray_address, on_result=lambda _: bar.update(1),
                           raise_on_error=True)  # fmt: skip
        return [r.value for r in results]

    return map_episodes


def run(args: argparse.Namespace) -> int:
    """``funnel-arm distill``: 0 when the network is written, 2 on bad input."""
    require_extra("casadi", "torch", what="funnel-arm distill")
    from tqdm.auto import tqdm

    from funnel_env.scenarios import get_scenario
    from train.distill import DistillConfig, check_out, dagger
    from train.files import DirLock

    try:
        get_scenario(args.scenario)
    except ValueError as exc:
        raise ValueError(f"--scenario: {exc}") from None
    if args.seed >= TRAIN_SEED_LIMIT:
        raise ValueError(f"--seed must be an integer in [0, {TRAIN_SEED_LIMIT}), got {args.seed}")
    try:
        config = DistillConfig(rounds=args.rounds, episodes=args.episodes_per_round, seed=args.seed,
                               scenario=args.scenario, horizon=args.horizon, hidden=tuple(args.hidden),
                               steps=args.steps, lr=args.lr, batch=args.batch)  # fmt: skip
    except ValueError as exc:
        raise ValueError(f"--horizon: {exc}") from None
    command = "funnel-arm distill " + " ".join(shlex.quote(a) for a in sys.argv[2:])
    t0 = time.time()
    with DirLock(args.out, "--out"):
        done = check_out(config, args.out, "--out")
        bar = tqdm(total=config.rounds * config.episodes, initial=done * config.episodes, desc="episodes labelled",
                   unit="episode", file=sys.stderr)  # fmt: skip
        net, meta = dagger(config, args.out, _mapper(args.workers, args.ray_address, bar), command=command,
                           log=bar.write, flag="--out")  # fmt: skip
    bar.close()
    out = Path(args.out)
    print(f"wrote {out / 'mpc_net.json'} and {out / 'mpc_net.npz'}: {meta['labels']} labels, "
          f"{meta['label_seconds']:.0f} s labelling, {meta['fit_seconds']:.0f} s fitting, "
          f"{time.time() - t0:.0f} s in this run")  # fmt: skip
    return 0
