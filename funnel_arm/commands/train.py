"""``funnel-arm train``: train a stable-baselines3 agent (PPO, SAC, TD3) on FunnelArm-v0 (:mod:`train.trainer`)."""

from __future__ import annotations

import argparse
import shlex
import sys
import time
from typing import TYPE_CHECKING, Any

from funnel_arm.commands.argtypes import int_at_least, int_in
from funnel_env.extras import require_extra
from funnel_env.vector import MAX_ARM_STEPS
from runner.seeds import ALGOS, TRAIN_SEED_LIMIT

if TYPE_CHECKING:
    from train.run_config import TrainConfig

__all__ = ["PARAM_FLAGS", "add_arguments", "config_of", "parse_env_kwargs", "run"]

PARAM_FLAGS = {"env_overrides": "--env-kwarg", "filter_name": "--filter"}
"""The parameters of :class:`train.run_config.TrainConfig` (and its SafetySpec) not spelled as their option."""


def _seed(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        v = -1
    if not 0 <= v < TRAIN_SEED_LIMIT:
        raise argparse.ArgumentTypeError(f"must be an integer in [0, {TRAIN_SEED_LIMIT}), got {text!r}")
    return v


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``funnel-arm train``."""
    from baselines.safety import DEFAULT_RESIDUAL_BOUND

    parser.add_argument("--algo", choices=ALGOS, default="sac", help="algorithm (default sac)")
    parser.add_argument("--scenario", default="random", help="training scenario (default random)")
    parser.add_argument(
        "--timesteps", type=int_at_least(1), default=None, help="total steps (default: the file's n_timesteps)"
    )
    parser.add_argument("--seed", type=_seed, default=0, help=f"training seed in [0, {TRAIN_SEED_LIMIT}) (default 0)")
    parser.add_argument("--out", required=True, help="run directory")
    parser.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint")
    parser.add_argument(
        "--n-envs", type=int_in(1, MAX_ARM_STEPS), default=None, help="parallel environments (default: the file's)"
    )
    parser.add_argument("--hyperparams", default=None, help="zoo-format YAML (default train/hyperparams/ALGO.yml)")
    parser.add_argument("--eval-freq", type=int_at_least(0), default=10_000, help="steps between evaluations (0: none)")
    parser.add_argument(
        "--eval-episodes", type=int_at_least(1), default=20, help="held-out episodes per evaluation (>= 1)"
    )
    parser.add_argument(
        "--checkpoint-freq", type=int_at_least(0), default=10_000, help="steps between checkpoints (0: end only)"
    )
    parser.add_argument(
        "--env-kwarg",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="environment keyword argument over the file's (YAML value), e.g. tracking_weight=2",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument(
        "--residual", default=None, metavar="POLICY", help="learn a residual on this scripted policy (e.g. funnel-lin)"
    )
    parser.add_argument(
        "--residual-bound",
        type=float,
        default=None,
        metavar="R",
        help=f"residual bound in N m (> 0, default {DEFAULT_RESIDUAL_BOUND:g})",
    )
    parser.add_argument(
        "--filter", default=None, choices=tuple(_filter_names()), help="train behind this safety filter"
    )
    parser.add_argument(
        "--intervention-penalty",
        type=float,
        default=0.0,
        metavar="W",
        help="lower the reward by W |u_applied - u_agent| / u_max, the torque the shield changed (default 0)",
    )


def parse_env_kwargs(items: list[str]) -> dict[str, Any]:
    """``["key=value", ...]`` with YAML values.

    Raises
    ------
    ValueError
        Naming ``--env-kwarg`` for an item without ``=``, an empty key or a value that is not YAML.
    """
    import yaml

    out: dict[str, Any] = {}
    for it in items:
        k, sep, v = it.partition("=")
        if not sep or not k.strip():
            raise ValueError(f"--env-kwarg must be KEY=VALUE, got {it!r}")
        try:
            out[k.strip()] = yaml.safe_load(v)
        except yaml.YAMLError as exc:
            raise ValueError(f"--env-kwarg {it!r}: the value is not valid YAML ({type(exc).__name__})") from None
    return out


def config_of(args: argparse.Namespace) -> TrainConfig:
    """The :class:`~train.run_config.TrainConfig` of the parsed arguments (checked when it is made)."""
    from baselines.safety import SafetySpec
    from train.run_config import TrainConfig

    env_overrides = parse_env_kwargs(args.env_kwarg)
    safety = SafetySpec(args.residual, args.residual_bound, args.filter)
    return TrainConfig(
        algo=args.algo,
        scenario=args.scenario,
        timesteps=args.timesteps,
        seed=args.seed,
        n_envs=args.n_envs,
        hyperparams=args.hyperparams,
        eval_freq=args.eval_freq,
        eval_episodes=args.eval_episodes,
        checkpoint_freq=args.checkpoint_freq,
        env_overrides=env_overrides,
        safety=safety,
        intervention_penalty=args.intervention_penalty,
    )


def run(args: argparse.Namespace) -> int:
    """``funnel-arm train``: records the command line as typed (``funnel-arm`` and its arguments)."""
    require_extra("yaml", "stable_baselines3", "torch", what="training")
    from train.trainer import train

    command = "funnel-arm " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if sys.argv else None
    t0 = time.time()
    cfg = config_of(args)
    stem = train(cfg, args.out, resume=args.resume, progress_bar=not args.no_progress, command=command)
    print(f"saved {stem}.zip (+ .json) after {time.time() - t0:.0f} s")
    return 0


def _filter_names() -> list[str]:
    """The safety filters' names (:data:`baselines.safety.FILTER_NAMES`)."""
    from baselines.safety import FILTER_NAMES

    return list(FILTER_NAMES)
