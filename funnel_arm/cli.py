"""The ``funnel-arm`` command line: one subcommand per task, each in its own module.

Every subcommand module defines ``add_arguments(parser)`` and ``run(args) -> int`` and imports its heavy
dependencies (torch, stable-baselines3, matplotlib) inside ``run``, so that ``funnel-arm --help`` is fast.

Errors: every invalid value or file ends in one line on stderr, ``funnel-arm COMMAND: <message>``, that
names the flag or the file and what is allowed, with exit code 2 (also when an optional extra is missing:
the line names the extra to install). A subcommand reports a user error by raising :class:`ValueError`
(or :class:`~funnel_env.extras.MissingExtraError`); anything else is a bug and keeps its traceback.
``funnel-arm --debug COMMAND ...`` shows the traceback of user errors too. Ctrl-C exits with 130; SIGTERM (what
``timeout``, Slurm and docker send) is handled as Ctrl-C (outputs are left as after Ctrl-C) and exits with 143.
"""

from __future__ import annotations

import argparse
import importlib
import os
import signal
import sys
from typing import NoReturn

from funnel_env import numerics  # first: importing funnel_env pins the numerics before numpy and torch load
from funnel_env.errors import ParamError
from funnel_env.extras import MissingExtraError, missing_extra_message

__all__ = ["COMMANDS", "NUMERICS_FILE", "RESULT_COMMANDS", "build_parser", "error_line", "mark_native_results", "main"]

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
    "animate": (_C + "animate", "one episode of several policies side by side, as an animated GIF or WebP"),
    "oracle": (_C + "oracle", "solve the optimal-control lower bound (oracle) of the tracking error per episode"),
    "verify": (_C + "verify", "re-run a sample of the shipped results and report bit-equal or the largest difference"),
    "convert-agent": (_C + "convert_agent", "convert a pickled or foreign SB3 agent to the weights-only format, once"),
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
        p.set_defaults(_run=mod.run, _flags=flag_map(p, getattr(mod, "PARAM_FLAGS", {})))
    return parser


def flag_map(parser: argparse.ArgumentParser, overrides: dict[str, str]) -> dict[str, str]:
    """``{parameter: flag}`` of one command: each option's ``dest`` to its long flag, then ``overrides``.

    A library :class:`~funnel_env.errors.ParamError` names a parameter; the command line prints its message
    with this map's flag in its place. A command whose library parameter is not spelled like the option's
    ``dest`` says so in its module's ``PARAM_FLAGS``.
    """
    flags = {}
    for action in parser._actions:
        longs = [o for o in action.option_strings if o.startswith("--")]
        if longs and action.dest not in ("help",):
            flags.setdefault(action.dest, longs[0])
    return {**flags, **overrides}


def error_line(exc: BaseException, flags: dict[str, str] | None = None) -> str | None:
    """The one-line message of a user error, or None if ``exc`` is not one (a bug: keep the traceback).

    Parameters
    ----------
    exc : BaseException
        What the subcommand raised.
    flags : dict, optional
        The command's ``{parameter: flag}`` (:func:`flag_map`): a :class:`~funnel_env.errors.ParamError` of a
        parameter in it is told with the flag in the parameter's place (and so are the other parameters that
        its message names, ``{param:NAME}``).
    """
    if isinstance(exc, MissingExtraError):
        return _one_line(str(exc))
    if isinstance(exc, ModuleNotFoundError) and exc.name:
        return missing_extra_message(exc.name)
    if isinstance(exc, ValueError):
        from runner.errors import LegacyFormatError, UserPolicyError

        hint = " (funnel-arm --debug ... shows the traceback)" if isinstance(exc, UserPolicyError) else ""
        if isinstance(exc, LegacyFormatError) and exc.path is not None:
            hint = f"; if you trust the file, convert it once: funnel-arm convert-agent {exc.path} --out NEW"
        if isinstance(exc, ParamError) and flags:
            return _one_line(exc.naming(flags.get(exc.param, exc.param), flags)) + hint
        return _one_line(str(exc)) + hint
    if isinstance(exc, OSError) and exc.filename is not None:  # a file that cannot be read or written
        return _one_line(f"{exc.filename}: {exc.strerror or exc}")
    return None


NUMERICS_FILE = numerics.NUMERICS_FILE
"""Written into ``--out`` by a command whose numerics were not pinned (:func:`mark_native_results`)."""

RESULT_COMMANDS = frozenset({"evaluate", "compare", "robustness", "attack", "oracle", "aggregate", "reproduce"})
"""The commands whose ``--out`` holds result tables, and so gets :data:`NUMERICS_FILE` when not pinned
(train, sweep and tune write run directories that other commands read: there only the stderr line)."""


def mark_native_results(command: str, out: object) -> None:
    """Mark results made without pinned numerics: a line on stderr, and :data:`NUMERICS_FILE` in ``out``.

    When the numerics are pinned (:func:`funnel_env.numerics.status`) nothing is printed, and a
    :data:`NUMERICS_FILE` that an earlier run left in ``out`` is removed, so the mark always says how the
    last run into ``out`` computed.

    Parameters
    ----------
    command : str
        The subcommand (for the stderr line; :data:`RESULT_COMMANDS` get the file).
    out : str or Path or None
        The command's output directory, if it has one and it exists.
    """
    st = numerics.status()
    in_out = command in RESULT_COMMANDS and out is not None and os.path.isdir(out)
    if st["numerics"] == "pinned":
        if in_out and os.path.isfile(os.path.join(out, NUMERICS_FILE)):
            os.remove(os.path.join(out, NUMERICS_FILE))
        return
    print(f"funnel-arm {command}: {numerics.describe()}", file=sys.stderr)
    if in_out:
        import json

        with open(os.path.join(out, NUMERICS_FILE), "w") as fh:
            json.dump(st, fh, indent=2)
            fh.write("\n")


class _Terminated:
    """A SIGTERM handler that does what SIGINT's current handler does (``KeyboardInterrupt`` by default)."""

    def __init__(self) -> None:
        self.received = False

    def __call__(self, signum: int, frame: object) -> None:
        self.received = True
        handler = signal.getsignal(signal.SIGINT)
        if callable(handler) and handler is not self:
            handler(signal.SIGINT, frame)
        else:
            raise KeyboardInterrupt


def _handle_sigterm() -> _Terminated | None:
    """Install :class:`_Terminated` for SIGTERM (where signals can be set: the main thread); returns it."""
    term = _Terminated()
    try:
        signal.signal(signal.SIGTERM, term)
    except (ValueError, OSError, AttributeError):  # not the main thread, or no SIGTERM
        return None
    return term


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``funnel-arm`` console script.

    Parameters
    ----------
    argv : list of str, optional
        The arguments (default ``sys.argv[1:]``).

    Returns
    -------
    int
        0 on success, 2 for a user error (one line on stderr), 130 after Ctrl-C, 143 after SIGTERM.
    """
    numerics.pin(warn=True)
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "_error", None):
        print(f"funnel-arm {args.command}: {args._error}", file=sys.stderr)
        return 2
    if not getattr(args, "_run", None):
        parser.print_help()
        return 0
    previous = signal.getsignal(signal.SIGTERM)
    term = _handle_sigterm()
    try:
        code = int(args._run(args) or 0)
        mark_native_results(args.command, getattr(args, "out", None))
        return code
    except KeyboardInterrupt:
        return 128 + signal.SIGTERM if term is not None and term.received else 130
    except Exception as exc:
        line = None if args.debug else error_line(exc, getattr(args, "_flags", None))
        if line is None:
            raise
        print(f"funnel-arm {args.command}: {line}", file=sys.stderr)
        return 2
    finally:
        if term is not None:
            signal.signal(signal.SIGTERM, signal.SIG_DFL if previous is None else previous)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
