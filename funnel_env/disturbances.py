"""Torque disturbances d(t) on the actuated joint (Sec. 5: d(t) = 0.1 sin 5t + 0.2 cos 8t).

All are one class, a constant plus a sum of sines and cosines,
``d(t) = offset + sum_i (a_i sin(w_i t) + b_i cos(w_i t))``, which is cheap to evaluate in plain Python
(single environment) and as arrays (vector environment).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "SumOfSines",
    "paper_disturbance",
    "no_disturbance",
    "constant_disturbance",
    "random_multisine",
]


@dataclass(frozen=True)
class SumOfSines:
    """d(t) = offset + sum_i (sin_amp[i] sin(freq[i] t) + cos_amp[i] cos(freq[i] t)), in N m.

    Parameters
    ----------
    offset : float
        Constant part.
    sin_amp, cos_amp, freq : tuple of float
        Amplitudes (N m) and angular frequencies (rad/s) of equal length.
    """

    offset: float = 0.0
    sin_amp: tuple[float, ...] = ()
    cos_amp: tuple[float, ...] = ()
    freq: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "sin_amp", tuple(float(v) for v in self.sin_amp))
        object.__setattr__(self, "cos_amp", tuple(float(v) for v in self.cos_amp))
        object.__setattr__(self, "freq", tuple(float(v) for v in self.freq))
        object.__setattr__(self, "offset", float(self.offset))
        if not len(self.sin_amp) == len(self.cos_amp) == len(self.freq):
            raise ValueError("SumOfSines: sin_amp, cos_amp and freq must have equal lengths")
        if not all(math.isfinite(v) for v in (self.offset, *self.sin_amp, *self.cos_amp, *self.freq)):
            raise ValueError("SumOfSines: every amplitude, frequency and the offset must be finite")
        object.__setattr__(self, "_terms", tuple(zip(self.sin_amp, self.cos_amp, self.freq, strict=True)))

    def __call__(self, t: float) -> float:
        """d(t) for a float ``t`` (plain Python)."""
        v = self.offset
        sin, cos = math.sin, math.cos
        for a, b, w in self._terms:  # type: ignore[attr-defined]
            if a:
                v += a * sin(w * t)
            if b:
                v += b * cos(w * t)
        return v

    def evaluate(self, t: ArrayLike) -> NDArray:
        """d(t) for an array of times."""
        t = np.asarray(t, dtype=float)
        v = np.full(t.shape, self.offset)
        for a, b, w in self._terms:  # type: ignore[attr-defined]
            if a:
                v = v + a * np.sin(w * t)
            if b:
                v = v + b * np.cos(w * t)
        return v

    @property
    def bound(self) -> float:
        """An upper bound of |d(t)|."""
        return abs(self.offset) + sum(math.hypot(a, b) for a, b in zip(self.sin_amp, self.cos_amp, strict=True))


def paper_disturbance() -> SumOfSines:
    """d(t) = 0.1 sin(5t) + 0.2 cos(8t), Sec. 5 (one shared immutable instance)."""
    return _PAPER_DISTURBANCE


def no_disturbance() -> SumOfSines:
    """d(t) = 0."""
    return SumOfSines()


def constant_disturbance(value: float) -> SumOfSines:
    """d(t) = value."""
    return SumOfSines(offset=value)


def random_multisine(
    rng: np.random.Generator,
    n_terms: int = 3,
    amp_range: tuple[float, float] = (0.0, 0.15),
    freq_range: tuple[float, float] = (1.0, 10.0),
) -> SumOfSines:
    """A random multi-sine: per term an amplitude, a frequency (rad/s) and a phase, uniform, from ``rng``.

    With the defaults the bound sum of amplitudes is at most 0.45 N m, comparable to the paper's 0.3 N m.
    """
    if n_terms < 0:
        raise ValueError(f"n_terms must be >= 0, got {n_terms!r}")
    amp = rng.uniform(*amp_range, size=n_terms)
    freq = rng.uniform(*freq_range, size=n_terms)
    phase = rng.uniform(0.0, 2.0 * np.pi, size=n_terms)
    return SumOfSines(0.0, tuple(amp * np.cos(phase)), tuple(amp * np.sin(phase)), tuple(freq))


_PAPER_DISTURBANCE = SumOfSines(0.0, (0.1, 0.0), (0.0, 0.2), (5.0, 8.0))
