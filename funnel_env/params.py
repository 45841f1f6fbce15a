"""Physical parameters of the Seifried & Blajer arm (Berger & Lanza 2021, Sec. 3 and Sec. 5)."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

__all__ = ["ArmParams", "PAPER_PARAMS"]


@dataclass(frozen=True)
class ArmParams:
    """Parameters of the two-link arm with a passive spring-damper joint.

    Parameters
    ----------
    l : float
        Link length in m (both links), > 0. Paper: 1.
    m : float
        Link mass in kg (both links, uniform, inertia m l**2 / 12), > 0. Paper: 1.
    c : float
        Spring constant of the passive joint in N m/rad, > 0. Paper: 1.
    d : float
        Damping coefficient of the passive joint in N m s/rad, > 0. Paper: 0.25.
    s : float
        Position of the tracking point on the passive link in m, in [0, l]. Paper: s = l
        (end-effector), which gives the output y = alpha + beta / 2, eq. (6).

    Raises
    ------
    ValueError
        If a field is not finite, not positive, or ``s`` lies outside ``[0, l]``; the message names
        the field and the allowed range.
    """

    l: float = 1.0
    m: float = 1.0
    c: float = 1.0
    d: float = 0.25
    s: float = 1.0

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            try:
                value = float(value)
            except (TypeError, ValueError):
                raise ValueError(f"ArmParams.{f.name} must be a real number, got {value!r}") from None
            if not math.isfinite(value):
                raise ValueError(f"ArmParams.{f.name} must be finite, got {value!r}")
            object.__setattr__(self, f.name, value)
        for name in ("l", "m", "c", "d"):
            if getattr(self, name) <= 0.0:
                raise ValueError(f"ArmParams.{name} must be > 0 (allowed range (0, inf)), got {getattr(self, name)!r}")
        if not 0.0 <= self.s <= self.l:
            raise ValueError(f"ArmParams.s must lie in [0, l] = [0, {self.l}], got {self.s!r}")

    @property
    def k(self) -> float:
        """Inertia scale k = l**2 m of eq. (5)."""
        return self.l * self.l * self.m

    @property
    def sigma(self) -> float:
        """Output weight s / (s + l) of eq. (6): y = alpha + sigma * beta."""
        return self.s / (self.s + self.l)

    def replace(self, **changes: float) -> ArmParams:
        """Return a copy with some fields changed (validated again)."""
        return replace(self, **changes)


PAPER_PARAMS = ArmParams()
"""The paper's values, Sec. 5: l = 1 m, m = 1 kg, c = 1 N m/rad, d = 0.25 N m s/rad, s = l."""
