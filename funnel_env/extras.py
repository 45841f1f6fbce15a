"""Optional extras: which ``pip install funnel-arm[EXTRA]`` brings a module, and the error that names it.

A missing optional dependency ends in a :class:`MissingExtraError` whose message names the extra to install;
the command line prints it as one line (exit code 2). Standard library only.
"""

from __future__ import annotations

import importlib.util
import sys

__all__ = ["EXTRA_OF_MODULE", "MissingExtraError", "missing_extra_message", "require_extra"]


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
    "PIL": "plots",
    "numba": "fast",
    "pygame": "render",
    "optuna": "tune",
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
