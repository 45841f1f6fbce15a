"""The ``funnel-arm`` command line: one subcommand per task, each in its own module.

Every subcommand module defines ``add_arguments(parser)`` and ``run(args) -> int`` and imports its heavy
dependencies (torch, stable-baselines3, matplotlib) inside ``run``, so that ``funnel-arm --help`` is fast.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "bench": ("benchmarks.bench_env", "time FunnelArm-v0 steps against Acrobot-v1 in the same run"),
    "bench-vector": ("benchmarks.bench_vector", "time the batched vector env against SyncVectorEnv"),
    "reproduce": ("baselines.reproduce", "reproduce the paper's case study with controllers (23) and (24)"),
    "train": ("train.train", "train a stable-baselines3 agent (PPO, SAC, TD3) on FunnelArm-v0"),
    "evaluate": ("train.evaluate", "evaluate a scripted policy or a saved agent on a scenario"),
    "compare": ("train.compare", "compare every baseline and shipped agent on every scenario"),
    "robustness": ("train.robustness", "sweep every policy over noise, delay, lag, mismatch, disturbance and dt"),
}


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every available subcommand."""
    from funnel_env import __version__

    parser = argparse.ArgumentParser(
        prog="funnel-arm",
        description="Benchmark for output tracking of a non-minimum phase robot arm (Berger & Lanza 2021).",
    )
    parser.add_argument("--version", action="version", version=f"funnel-arm {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_text) in COMMANDS.items():
        try:
            mod = importlib.import_module(module)
        except ImportError as exc:  # an optional extra is missing
            p = sub.add_parser(name, help=f"{help_text} (unavailable: {exc})")
            p.set_defaults(_error=str(exc))
            continue
        p = sub.add_parser(name, help=help_text, description=(mod.__doc__ or help_text).strip().splitlines()[0])
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``funnel-arm`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "_error", None):
        parser.exit(2, f"funnel-arm {args.command}: {args._error}\n")
    if not getattr(args, "_run", None):
        parser.print_help()
        return 0
    return int(args._run(args) or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
