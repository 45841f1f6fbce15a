"""The ``funnel-arm`` command line: one subcommand per task, each in its own module.

Every subcommand module defines ``add_arguments(parser)`` and ``run(args) -> int`` and imports its heavy
dependencies (torch, stable-baselines3, matplotlib) inside ``run``, so that ``funnel-arm --help`` is fast.

Errors: every invalid value or file ends in one line on stderr, ``funnel-arm COMMAND: <message>``, that
names the flag or the file and what is allowed, with exit code 2 (also when an optional extra is missing:
the line names the extra to install). A subcommand reports a user error by raising :class:`ValueError`
(or :class:`~funnel_env.extras.MissingExtraError`); anything else is a bug and keeps its traceback.
``funnel-arm --debug COMMAND ...`` shows the traceback of user errors too. Ctrl-C exits with 130.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from typing import NoReturn

from funnel_env.extras import MissingExtraError, missing_extra_message

__all__ = ["COMMANDS", "build_parser", "error_line", "main"]

_C = "funnel_arm.commands."

# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "bench": ("benchmarks.bench_env", "time FunnelArm-v0 steps against Acrobot-v1 in the same run"),
    "bench-vector": ("benchmarks.bench_vector", "time the batched vector env against SyncVectorEnv"),
    "bench-sb3": ("benchmarks.bench_sb3_ppo", "time SB3 PPO on the batched SB3 adapter against DummyVecEnv"),
    "reproduce": ("funnel_arm.commands.reproduce", "reproduce the paper's case study with controllers (23) and (24)"),
    "train": ("funnel_arm.commands.train", "train a stable-baselines3 agent (PPO, SAC, TD3) on FunnelArm-v0"),
    "evaluate": (_C + "evaluate", "evaluate a scripted policy or a saved agent on a scenario"),
    "compare": (_C + "compare", "compare every baseline and shipped agent on every scenario"),
    "robustness": (_C + "robustness", "sweep every policy over noise, delay, lag, mismatch, disturbance and dt"),
    "sweep": (_C + "sweep", "train several seeds of every algorithm (resumable; local processes or Ray)"),
    "aggregate": (_C + "aggregate", "interval estimates over seeds (IQM, CIs, profiles) from a runs.csv"),
    "attack": (_C + "attack", "run the adversary zoo behind a safety filter on every scenario"),
    "tune": (_C + "tune", "tune an algorithm's hyperparameters with Optuna (SQLite study, resumable, workers)"),
    "oracle": (_C + "oracle", "solve the optimal-control lower bound (oracle) of the tracking error per episode"),
    "distill": (_C + "distill", "distill the MPC into a small network by DAgger (resumable; local processes or Ray)"),
}


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


class OneLineParser(argparse.ArgumentParser):
    """An argument parser whose errors are one line on stderr (exit code 2)."""

    def error(self, message: str) -> NoReturn:
        """Print ``PROG: error: MESSAGE (see PROG --help)`` and exit with code 2."""
        self.exit(2, f"{self.prog}: error: {_one_line(message)} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every available subcommand.

    Returns
    -------
    argparse.ArgumentParser
        Its errors are one line on stderr (exit code 2).
    """
    from funnel_env import __version__

    parser = OneLineParser(
        prog="funnel-arm",
        description="Benchmark for output tracking of a non-minimum phase robot arm (Berger & Lanza 2021).",
    )
    parser.add_argument("--version", action="version", version=f"funnel-arm {__version__}")
    parser.add_argument("--debug", action="store_true", help="show the traceback of errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_text) in COMMANDS.items():
        try:
            mod = importlib.import_module(module)
        except ImportError as exc:  # an optional extra is missing
            msg = missing_extra_message(exc.name) if exc.name else str(exc)
            p = sub.add_parser(name, help=f"{help_text} (unavailable: {msg})", add_help=False)
            p.add_argument("rest", nargs=argparse.REMAINDER)
            p.set_defaults(_error=msg)
            continue
        p = sub.add_parser(name, help=help_text, description=(mod.__doc__ or help_text).strip().splitlines()[0])
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def error_line(exc: BaseException) -> str | None:
    """The one-line message of a user error, or None if ``exc`` is not one (a bug: keep the traceback).

    Parameters
    ----------
    exc : BaseException
        What the subcommand raised.
    """
    if isinstance(exc, MissingExtraError):
        return _one_line(str(exc))
    if isinstance(exc, ModuleNotFoundError) and exc.name:
        return missing_extra_message(exc.name)
    if isinstance(exc, ValueError):
        from train.errors import UserPolicyError

        hint = " (funnel-arm --debug ... shows the traceback)" if isinstance(exc, UserPolicyError) else ""
        return _one_line(str(exc)) + hint
    if isinstance(exc, OSError) and exc.filename is not None:  # a file that cannot be read or written
        return _one_line(f"{exc.filename}: {exc.strerror or exc}")
    return None


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``funnel-arm`` console script.

    Parameters
    ----------
    argv : list of str, optional
        The arguments (default ``sys.argv[1:]``).

    Returns
    -------
    int
        0 on success, 2 for a user error (one line on stderr), 130 after Ctrl-C.
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "_error", None):
        print(f"funnel-arm {args.command}: {args._error}", file=sys.stderr)
        return 2
    if not getattr(args, "_run", None):
        parser.print_help()
        return 0
    try:
        return int(args._run(args) or 0)
    except KeyboardInterrupt:
        return 130
    except Exception as exc:
        line = None if args.debug else error_line(exc)
        if line is None:
            raise
        print(f"funnel-arm {args.command}: {line}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
