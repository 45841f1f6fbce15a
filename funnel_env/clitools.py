"""Helpers that the ``funnel-arm`` subcommands share: argument types, optional extras, output directories.

The subcommand modules live in ``baselines``, ``train`` and ``benchmarks``, which all import
``funnel_env``; this module is here so that they can share these helpers without importing each other
(or the CLI package above them). It imports only the standard library.

Error policy of the command line (:func:`funnel_arm.cli.main`): a user error is a :class:`ValueError`
(its message names the flag or the file and what is allowed) or a :class:`MissingExtraError`; the CLI
prints it as one line on stderr and exits with code 2.
"""

from __future__ import annotations

import argparse
import fnmatch
import importlib.util
import math
import os
import shutil
import sys
import tempfile
from collections.abc import Callable, Iterable
from pathlib import Path
from types import TracebackType

__all__ = [
    "EXTRA_OF_MODULE",
    "MissingExtraError",
    "require_extra",
    "int_at_least",
    "finite_float",
    "StagedDir",
]

EXTRA_OF_MODULE: dict[str, str] = {
    "yaml": "rl",
    "rliable": "stats",
    "ray": "cluster",
    "stable_baselines3": "rl",
    "torch": "rl",
    "tensorboard": "rl",
    "tqdm": "rl",
    "rich": "rl",
    "matplotlib": "plots",
    "numba": "fast",
    "pygame": "render",
    "casadi": "opt",
}
"""The optional extra of ``funnel-arm`` (``pip install 'funnel-arm[EXTRA]'``) that provides each module."""


class MissingExtraError(ImportError):
    """An optional dependency is not installed; the message names the extra to install."""


def require_extra(*modules: str, what: str | None = None) -> None:
    """Raise :class:`MissingExtraError` unless every one of ``modules`` can be imported.

    Parameters
    ----------
    *modules : str
        Top-level module names (keys of :data:`EXTRA_OF_MODULE`).
    what : str, optional
        What needs them, e.g. ``"the figures (or --no-plots)"`` (for the message).

    Raises
    ------
    MissingExtraError
        Naming the first missing module and its extra, e.g. ``pip install 'funnel-arm[rl]'``.
    """
    for mod in modules:
        if not _importable(mod):
            raise MissingExtraError(missing_extra_message(mod, what))


def _importable(mod: str) -> bool:
    if mod in sys.modules:  # None: imports of it are blocked
        return sys.modules[mod] is not None
    try:
        return importlib.util.find_spec(mod) is not None
    except (ImportError, ValueError):
        return False


def missing_extra_message(module: str, what: str | None = None) -> str:
    """One line: which extra provides ``module`` (needed for ``what``) and how to install it."""
    root = module.split(".")[0]
    extra = EXTRA_OF_MODULE.get(root)
    for_what = f" for {what}" if what else ""
    if extra is None:
        return f"needs the Python package {root!r}{for_what}, which is not installed"
    return f"needs the {extra} extra{for_what} ({root!r} is not installed): pip install 'funnel-arm[{extra}]'"


# -- argument types ----------------------------------------------------------------------------------
def int_at_least(lo: int) -> Callable[[str], int]:
    """An argparse ``type``: an integer ``>= lo`` (the message says so)."""

    def parse(text: str) -> int:
        try:
            v = int(text)
        except (TypeError, ValueError):
            raise argparse.ArgumentTypeError(f"must be an integer >= {lo}, got {text!r}") from None
        if v < lo:
            raise argparse.ArgumentTypeError(f"must be an integer >= {lo}, got {text!r}")
        return v

    parse.__name__ = f"int_at_least_{lo}"
    return parse


def finite_float(lo: float | None = None, *, strict: bool = True, hi: float | None = None) -> Callable[[str], float]:
    """An argparse ``type``: a finite number, ``> lo`` (``>= lo`` if not ``strict``) and ``<= hi`` if given."""
    rel = ">" if strict else ">="
    want = "a finite number" + (f" {rel} {lo:g}" if lo is not None else "") + (f" and <= {hi:g}" if hi else "")

    def parse(text: str) -> float:
        try:
            v = float(text)
        except (TypeError, ValueError):
            raise argparse.ArgumentTypeError(f"must be {want}, got {text!r}") from None
        ok = math.isfinite(v) and (lo is None or (v > lo if strict else v >= lo)) and (hi is None or v <= hi)
        if not ok:
            raise argparse.ArgumentTypeError(f"must be {want}, got {text!r}")
        return v

    parse.__name__ = "finite_float"
    return parse


# -- output directories ------------------------------------------------------------------------------
class StagedDir:
    """An output directory that is written in a temporary directory beside it and moved into place at the end.

    Created before any work, so that an ``--out`` that is a file, cannot be created or written, or holds
    files that the command does not write fails first. :meth:`commit` replaces ``out`` by the complete new
    directory (the old one is moved aside and removed); :meth:`discard` (or leaving a ``with`` block by an
    exception) removes the temporary directory and leaves ``out`` as it was. ``out`` thus always holds
    either all of the old results or all of the new ones.

    Parameters
    ----------
    out : str or Path
        The output directory (need not exist).
    flag : str
        The option that named it (for messages).
    outputs : iterable of str, optional
        Glob patterns of the entries that the command writes; an existing ``out`` holding anything else is
        refused (its contents would be replaced). None: ``out`` must be empty or absent.
    command : str
        The command (for messages).

    Attributes
    ----------
    out : Path
        The final directory.
    path : Path
        The temporary directory to write into.

    Raises
    ------
    ValueError
        If ``out`` is a file, holds foreign entries, or cannot be written (the message names it).
    """

    def __init__(
        self, out: str | Path, flag: str = "--out", outputs: Iterable[str] | None = None, command: str = "funnel-arm"
    ) -> None:
        self.out = Path(out)
        self.flag = flag
        if self.out.exists() and not self.out.is_dir():
            raise ValueError(f"{flag}: {self.out} is a file, not a directory")
        if self.out.is_dir():
            patterns = tuple(outputs or ())
            for entry in sorted(p.name for p in self.out.iterdir()):
                if not any(fnmatch.fnmatch(entry, pat) for pat in patterns):
                    raise ValueError(
                        f"{flag}: {self.out} holds {entry!r}, which {command} does not write; its contents are "
                        f"replaced, so give a new or empty directory, or one of an earlier {command} run"
                    )
            if not os.access(self.out, os.W_OK | os.X_OK):
                raise ValueError(f"{flag}: {self.out} is not writable")
        parent = self.out.absolute().parent
        for anc in (parent, *parent.parents):
            if anc.exists():
                if not anc.is_dir():
                    raise ValueError(f"{flag}: {anc} is a file, not a directory")
                break
        try:
            parent.mkdir(parents=True, exist_ok=True)
            self.path = Path(tempfile.mkdtemp(prefix=f".{self.out.name}.partial-", dir=parent))
        except OSError as exc:
            raise ValueError(f"{flag}: cannot create {self.out} ({exc.strerror or exc})") from None
        self._done = False

    def commit(self) -> Path:
        """Move the complete new directory into place (replacing ``out``); returns ``out``."""
        if self._done:
            return self.out
        os.chmod(self.path, 0o755)  # mkdtemp creates 0700
        old = None
        if self.out.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{self.out.name}.old-", dir=self.path.parent))
            os.rmdir(old)
            os.rename(self.out, old)
        try:
            os.rename(self.path, self.out)
        except BaseException:
            if old is not None:
                os.rename(old, self.out)
            raise
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
        self._done = True
        return self.out

    def discard(self) -> None:
        """Remove the temporary directory (``out`` is left as it was)."""
        if not self._done:
            shutil.rmtree(self.path, ignore_errors=True)
            self._done = True

    def __enter__(self) -> StagedDir:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        if exc_type is None:
            self.commit()
        else:
            self.discard()
