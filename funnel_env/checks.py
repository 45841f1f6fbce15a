"""The checks of a single value, shared by every layer: each returns the value or raises a ParamError naming it.

A function that takes a number from its caller checks it once, where it enters, with one of these; the
message names the parameter (the command line prints its flag instead, :mod:`funnel_env.errors`)::

    dt = check_positive("dt", dt)            # "dt must be a finite number > 0, got 0"
    n = check_int("seeds", n, 1, 10_000)     # "seeds must be an integer in [1, 10000], got 0"

``bool`` is refused wherever a number is asked for (``True`` is an ``int`` to Python, never a count or a
length here). Standard library only.
"""

from __future__ import annotations

import math
from numbers import Integral, Real
from typing import Any

from funnel_env.errors import ParamError

__all__ = ["check_finite", "check_int", "check_positive", "is_int", "is_real"]


def is_int(value: Any) -> bool:
    """Whether ``value`` is an integer (``int``, numpy integers), not a ``bool``."""
    return isinstance(value, Integral) and not isinstance(value, bool)


def is_real(value: Any) -> bool:
    """Whether ``value`` is a finite real number (``int``, ``float``, numpy scalars), not a ``bool``."""
    return isinstance(value, Real) and not isinstance(value, bool) and math.isfinite(float(value))


def check_finite(name: str, value: Any, unit: str = "") -> float:
    """``value`` as a float if it is a finite number; else a ParamError of ``name`` (``unit``: e.g. ``" (s)"``)."""
    if not is_real(value):
        raise ParamError(name, f"{{param}} must be a finite number{unit}, got {value!r}")
    return float(value)


def check_positive(name: str, value: Any, unit: str = "") -> float:
    """``value`` as a float if it is a finite number > 0; else a ParamError of ``name``."""
    if not (is_real(value) and float(value) > 0):
        raise ParamError(name, f"{{param}} must be a finite number > 0{unit}, got {value!r}")
    return float(value)


def check_int(name: str, value: Any, low: int, high: int | None = None) -> int:
    """``value`` as an int if it is an integer in ``[low, high]`` (``high`` None: no upper bound); else a ParamError
    of ``name`` (``"must be an integer in [1, 10000]"``, ``"must be an integer >= 0"``)."""
    if is_int(value) and low <= value and (high is None or value <= high):
        return int(value)
    allowed = f">= {low}" if high is None else f"in [{low}, {high}]"
    raise ParamError(name, f"{{param}} must be an integer {allowed}, got {value!r}")
