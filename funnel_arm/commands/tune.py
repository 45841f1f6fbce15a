"""Tune the hyperparameters of PPO, SAC or TD3 on FunnelArm-v0 with Optuna, as rl-baselines3-zoo's ``-optimize``.

The command line of :mod:`funnel_arm.experiments.tune` (``funnel-arm tune``).
"""

from __future__ import annotations

import argparse
import shlex
import sys
import time
from pathlib import Path

from funnel_arm.commands.argtypes import int_at_least
from funnel_arm.experiments.tune import JOURNAL_SCHEME, MAX_SEEDS_PER_TRIAL, StorageError, TuneConfig, redact, tune
from funnel_env.extras import require_extra
from runner.seeds import ALGOS, TRAIN_SEED_LIMIT

__all__ = ["MAX_SEEDS_PER_TRIAL", "PARAM_FLAGS", "add_arguments", "run"]

PARAM_FLAGS = {"study": "--study-name"}
"""The fields of :class:`~funnel_arm.experiments.tune.TuneConfig` not spelled as their option."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``funnel-arm tune``."""
    parser.add_argument("--algo", choices=ALGOS, required=True, help="algorithm to tune")
    parser.add_argument(
        "--trials", type=int_at_least(1), required=True, help="finished trials of the study in total (>= 1)"
    )
    parser.add_argument("--timesteps", type=int_at_least(1), required=True, help="training steps per trial")
    parser.add_argument("--study-dir", required=True, help="directory of the study (study.db, trials/, best.yml)")
    parser.add_argument(
        "--storage",
        metavar="URL",
        help="Optuna storage of the study, shared by workers on several machines: postgresql://USER:PASSWORD@HOST/DB, "
        f"mysql://..., sqlite:///PATH or {JOURNAL_SCHEME}PATH (a journal file); default DIR/study.db",
    )
    parser.add_argument(
        "--study-name", metavar="NAME", help="the study's name in its storage (default funnel-arm-ALGO)"
    )
    parser.add_argument("--workers", type=int_at_least(1), default=1, help="worker processes on the study (default 1)")
    parser.add_argument(
        "--seed",
        type=int_at_least(0),
        default=0,
        help=f"trial k trains on seed (SEED + k) mod {TRAIN_SEED_LIMIT}, with K seeds per trial on seeds "
        "SEED + k K + j (default 0; seeds the samplers too)",
    )
    parser.add_argument(
        "--seeds-per-trial",
        type=int_at_least(1),
        default=1,
        help="agents per trial, one per training seed; the trial scores its worst seed (default 1)",
    )
    parser.add_argument("--scenario", default="random", help="training scenario (default random)")
    parser.add_argument(
        "--evaluations", type=int_at_least(1), default=10, help="held-out evaluations per trial (default 10)"
    )
    parser.add_argument(
        "--eval-episodes", type=int_at_least(1), default=20, help="held-out episodes per evaluation (default 20)"
    )
    parser.add_argument(
        "--heartbeat",
        type=int_at_least(1),
        default=30,
        help="seconds between heartbeats of a trial; a killed worker's trial is retried after twice this (default 30)",
    )


def run(args: argparse.Namespace) -> int:
    """``funnel-arm tune``."""
    require_extra("optuna", "yaml", "stable_baselines3", "torch", what="tuning")
    argv = [redact(a) if a == args.storage else a for a in sys.argv[1:]]  # no password in the records
    command = "funnel-arm " + " ".join(shlex.quote(a) for a in argv) if sys.argv else None
    cfg = TuneConfig(
        algo=args.algo,
        trials=args.trials,
        timesteps=args.timesteps,
        study_dir=Path(args.study_dir),
        scenario=args.scenario,
        seed=args.seed,
        evaluations=args.evaluations,
        eval_episodes=args.eval_episodes,
        heartbeat=args.heartbeat,
        seeds_per_trial=args.seeds_per_trial,
        command=command,
        storage=args.storage,
        study=args.study_name,
    )
    t0 = time.time()
    try:
        tune(cfg, workers=args.workers, log=lambda line: print(line, flush=True))
    except StorageError as exc:
        raise ValueError(f"--storage {exc}") from None
    print(f"done in {time.time() - t0:.0f} s")
    return 0
