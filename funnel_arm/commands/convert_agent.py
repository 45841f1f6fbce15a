"""Convert an agent of the pickled format, or one trained elsewhere, to the weights-only format, once.

``funnel-arm convert-agent OLD --out NEW`` reads ``OLD`` and writes ``NEW.zip`` + ``NEW.json``, which
``evaluate``, ``compare``, ``robustness`` and ``attack`` load like the shipped agents. ``OLD`` is one of

* an agent saved by an earlier funnel-arm (``OLD.zip`` + ``OLD.json`` [+ ``OLD.pkl``]);
* a stable-baselines3 ``.zip`` trained elsewhere (give ``--algo``; ``--normalizer`` its VecNormalize ``.pkl``,
  ``--env-kwarg`` the environment's settings);
* an rl-baselines3-zoo run folder (``logs/sac/FunnelArm-v0_1``): the algorithm and the environment's settings
  come from its ``FunnelArm-v0/config.yml``, the statistics from ``FunnelArm-v0/vecnormalize.pkl``.

This is the one command that unpickles (stable-baselines3's own zip and the ``.pkl`` hold pickled Python objects,
which can run code when they are read): run it only on files you trust. The new agent's actions are checked to
equal the old one's, bit for bit, before its files are kept. It never overwrites a file.
"""

from __future__ import annotations

import argparse

from funnel_arm.commands.train import parse_env_kwargs
from runner.seeds import ALGOS

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``funnel-arm convert-agent``."""
    parser.add_argument("source", metavar="OLD", help="the agent to convert: NAME.zip, or a zoo run folder")
    parser.add_argument("--out", required=True, help="the new agent's NAME.zip (or NAME); its files must not exist")
    parser.add_argument(
        "--algo",
        choices=ALGOS,
        default=None,
        help="the algorithm of a stable-baselines3 .zip without a funnel-arm NAME.json",
    )
    parser.add_argument(
        "--normalizer",
        default=None,
        metavar="PKL",
        help="its VecNormalize statistics (default: OLD.pkl beside it, if any)",
    )
    parser.add_argument(
        "--env-kwarg",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="an environment setting the agent was trained with (repeatable; e.g. normalize_action=true)",
    )


def run(args: argparse.Namespace) -> int:
    """Convert ``args.source`` to ``args.out``."""
    from train.convert import convert_agent

    env_kwargs = parse_env_kwargs(args.env_kwarg)
    out = convert_agent(args.source, args.out, algo=args.algo, normalizer=args.normalizer, env_kwargs=env_kwargs)
    print(f"wrote {out} and {out.with_suffix('.json')} (weights-only; loads without unpickling)")
    return 0
