"""``funnel-arm distill``: a network distilled from the MPC by DAgger (:mod:`train.distill`).

The episodes of each round run as jobs of :mod:`funnel_arm.experiments.executor` (local worker processes,
or Ray with ``--ray-address``/``RAY_ADDRESS``); a progress bar counts them. The run directory is resumable:
a restart with the same settings continues after the last finished round.

``--seeds 0-4 --out runs/mpc-net`` runs one ordinary distillation per seed, one after the other, into
``runs/mpc-net/seed-S/`` (the layout of ``funnel-arm sweep``, which ``funnel-arm compare --runs runs`` evaluates
and aggregates over the seeds); each records the ``--seed S`` command that makes it alone.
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
from runner.seeds import TRAIN_SEED_LIMIT

__all__ = ["PARAM_FLAGS", "add_arguments", "run"]

PARAM_FLAGS = {"episodes": "--episodes-per-round"}
"""The parameters of :class:`train.distill.DistillConfig` not spelled as their option."""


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
        "--seed",
        type=int_at_least(0),
        default=None,
        help=f"seed of episodes, mixing and fit (default 0), < {TRAIN_SEED_LIMIT}",
    )
    parser.add_argument(
        "--seeds", default=None, help="instead: one distillation per seed (0-4, 0,2,5 or 3) into OUT/seed-S/"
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
        results = run_jobs(
            jobs, workers=workers, ray_address=ray_address, on_result=lambda _: bar.update(1), raise_on_error=True
        )
        return [r.value for r in results]

    return map_episodes


def distill_command(config: Any, out: str | Path) -> str:
    """The ``funnel-arm distill`` command line that makes the distillation of ``config`` in ``out`` alone."""
    parts = [
        "funnel-arm distill --out",
        shlex.quote(str(out)),
        "--seed",
        str(config.seed),
        "--rounds",
        str(config.rounds),
        "--episodes-per-round",
        str(config.episodes),
        "--steps",
        str(config.steps),
        "--hidden",
        *map(str, config.hidden),
        "--lr",
        repr(float(config.lr)),
        "--batch",
        str(config.batch),
        "--scenario",
        config.scenario,
    ]
    if config.horizon is not None:
        parts += ["--horizon", repr(float(config.horizon))]
    return " ".join(parts)


def _run_seeds(args: argparse.Namespace, config: Any) -> int:
    """``funnel-arm distill --seeds``: one distillation per seed into ``OUT/seed-S``, one after the other."""
    from tqdm.auto import tqdm

    from funnel_arm.experiments.sweep import parse_seeds
    from train.distill import dagger, seed_runs
    from train.runs import lock_run_dir

    if args.seed is not None:
        raise ValueError("--seeds: cannot be combined with --seed")
    seeds = parse_seeds(args.seeds)
    t0 = time.time()
    seed_runs(config, args.out, seeds)  # every seed's directory checked before anything is written
    with lock_run_dir(args.out):
        runs = seed_runs(config, args.out, seeds)
        per_run = config.rounds * config.episodes
        bar = tqdm(
            total=len(runs) * per_run,
            initial=sum(done for _, _, done in runs) * config.episodes,
            desc="episodes labelled",
            unit="episode",
            file=sys.stderr,
        )
        for cfg, run_dir, done in runs:
            if done == cfg.rounds and (run_dir / "mpc_net.json").is_file():
                bar.write(f"seed {cfg.seed}: finished ({run_dir / 'mpc_net.json'}), skipped")
                continue
            t1 = time.time()
            with lock_run_dir(run_dir):
                _, meta = dagger(
                    cfg,
                    run_dir,
                    _mapper(args.workers, args.ray_address, bar),
                    command=distill_command(cfg, run_dir),
                    log=bar.write,
                )
            bar.write(
                f"seed {cfg.seed}: wrote {run_dir / 'mpc_net.json'}: {meta['labels']} labels, "
                f"{meta['label_seconds']:.0f} s labelling, {meta['fit_seconds']:.0f} s fitting, "
                f"{time.time() - t1:.0f} s in this run"
            )
    bar.close()
    print(f"wrote {len(runs)} distillations into {args.out} (seed-S/mpc_net.json) in {time.time() - t0:.0f} s")
    return 0


def run(args: argparse.Namespace) -> int:
    """``funnel-arm distill``: 0 when the network is written, 2 on bad input."""
    require_extra("casadi", "torch", what="funnel-arm distill")
    from tqdm.auto import tqdm

    from train.distill import DistillConfig, check_out, dagger
    from train.runs import lock_run_dir

    config = DistillConfig(
        rounds=args.rounds,
        episodes=args.episodes_per_round,
        seed=0 if args.seed is None else args.seed,
        scenario=args.scenario,
        horizon=args.horizon,
        hidden=tuple(args.hidden),
        steps=args.steps,
        lr=args.lr,
        batch=args.batch,
    )
    if args.seeds is not None:
        return _run_seeds(args, config)
    command = "funnel-arm distill " + " ".join(shlex.quote(a) for a in sys.argv[2:])
    t0 = time.time()
    with lock_run_dir(args.out):
        done = check_out(config, args.out)
        bar = tqdm(
            total=config.rounds * config.episodes,
            initial=done * config.episodes,
            desc="episodes labelled",
            unit="episode",
            file=sys.stderr,
        )
        net, meta = dagger(
            config, args.out, _mapper(args.workers, args.ray_address, bar), command=command, log=bar.write
        )
    bar.close()
    out = Path(args.out)
    print(
        f"wrote {out / 'mpc_net.json'} and {out / 'mpc_net.npz'}: {meta['labels']} labels, "
        f"{meta['label_seconds']:.0f} s labelling, {meta['fit_seconds']:.0f} s fitting, "
        f"{time.time() - t0:.0f} s in this run"
    )
    return 0
