"""Performance funnels phi(t) = 1 / (a exp(-b t) + c_f) (Berger & Lanza 2021, Sec. 5)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["Funnel", "PAPER_FUNNELS"]


@dataclass(frozen=True)
class Funnel:
    """Funnel function phi(t) = 1 / (a e^{-b t} + c_f); the error must satisfy phi(t) |e(t)| < 1.

    Parameters
    ----------
    a : float
        Initial excess width, >= 0 (the boundary 1/phi starts at a + c_f).
    b : float
        Decay rate in 1/s, >= 0.
    c_f : float
        Asymptotic boundary width, > 0 (so phi stays bounded).

    Raises
    ------
    ValueError
        If a parameter is not finite or outside its range; the message names it.
    """

    a: float
    b: float
    c_f: float

    def __post_init__(self) -> None:
        for name, lo, strict in (("a", 0.0, False), ("b", 0.0, False), ("c_f", 0.0, True)):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"Funnel.{name} must be a finite number, got {v!r}")
            if (v <= lo) if strict else (v < lo):
                rng = "(0, inf)" if strict else "[0, inf)"
                raise ValueError(f"Funnel.{name} must lie in {rng}, got {v!r}")
            object.__setattr__(self, name, float(v))

    def phi(self, t: ArrayLike) -> NDArray:
        """phi(t)."""
        return 1.0 / (self.a * np.exp(-self.b * np.asarray(t, dtype=float)) + self.c_f)

    def width(self, t: ArrayLike) -> NDArray:
        """The funnel boundary 1/phi(t) = a e^{-b t} + c_f."""
        return self.a * np.exp(-self.b * np.asarray(t, dtype=float)) + self.c_f

    def derivatives(self, t: ArrayLike) -> tuple[NDArray, NDArray, NDArray]:
        """(phi, phi_dot, phi_ddot) at ``t``.

        phi_dot = a b e^{-bt} phi**2, phi_ddot = a b e^{-bt} phi**2 (2 a b e^{-bt} phi - b).
        """
        e = self.a * np.exp(-self.b * np.asarray(t, dtype=float))
        phi = 1.0 / (e + self.c_f)
        phid = self.b * e * phi * phi
        return phi, phid, phid * (2.0 * self.b * e * phi - self.b)

    def scalar(self, t: float) -> tuple[float, float]:
        """(phi, phi_dot) at a float ``t`` in plain Python (fast path for a single environment)."""
        e = self.a * math.exp(-self.b * t)
        phi = 1.0 / (e + self.c_f)
        return phi, self.b * e * phi * phi


PAPER_FUNNELS = (Funnel(1.5, 0.8, 0.001), Funnel(1.5, 0.8, 0.001), Funnel(60.0, 0.2, 0.001))
"""(phi0, phi1, phi2) of Sec. 5: phi0 = phi1 = 1/(1.5 e^{-0.8t} + 0.001), phi2 = 1/(60 e^{-0.2t} + 0.001)."""
