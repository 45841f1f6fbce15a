"""Argument types of the ``funnel-arm`` subcommands (argparse ``type=`` callables whose errors say what is allowed)."""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable

__all__ = ["add_filter_argument", "finite_float", "int_at_least", "int_in"]


def add_filter_argument(parser: argparse.ArgumentParser, *, none: bool = False, **kwargs: object) -> None:
    """``--filter NAME``, one of the safety filters (:data:`baselines.safety.FILTER_NAMES`), declared once for
    every command; ``none``: ``none`` is a choice too (the command also runs without a filter). ``kwargs`` go to
    ``add_argument`` (``help``, ``required``, ``default``)."""
    from baselines.safety import FILTER_NAMES

    parser.add_argument("--filter", choices=(*FILTER_NAMES, *(("none",) if none else ())), **kwargs)  # type: ignore[arg-type]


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


def int_in(lo: int, hi: int) -> Callable[[str], int]:
    """An argparse ``type``: an integer in ``[lo, hi]`` (the message says so)."""

    def parse(text: str) -> int:
        try:
            v = int(text)
        except (TypeError, ValueError):
            v = None
        if v is None or not lo <= v <= hi:
            raise argparse.ArgumentTypeError(f"must be an integer in [{lo}, {hi}], got {text!r}")
        return v

    parse.__name__ = f"int_in_{lo}_{hi}"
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
