"""The benchmark's scenarios: fixed, seeded, documented configurations.

A :class:`Scenario` is what a controller may know (the published nominal model, the reference's
timing, the funnels, the horizon); :meth:`Scenario.sample` draws what an episode really is (the plant's
true parameters, the disturbance and the target angle) from the environment's RNG.

=========  =======  ============================================================================
name       horizon  per episode
=========  =======  ============================================================================
paper      3 s      the paper exactly: nominal plant, d(t) = 0.1 sin 5t + 0.2 cos 8t, yf = pi/4
long       8 s      as ``paper``; the reference is held at yf after 3 s, the funnels keep narrowing
random     3 s      d(t) a random 3-term multi-sine (amplitudes U[0, 0.15] N m, frequencies
                    U[1, 10] rad/s, phases U[0, 2 pi]); yf ~ U[pi/8, 3 pi/8]
mismatch   3 s      m, c, d of the plant each scaled by U[0.8, 1.2]; the scenario still publishes
                    the nominal values; paper disturbance and reference
=========  =======  ============================================================================

Every scenario also publishes its **uncertainty set** (:attr:`Scenario.uncertainty`, an
:class:`UncertaintySet`): the relative ranges from which it draws the plant's l, m, c, d and a bound on
|d(t)|, i.e. what a robust controller may assume about any episode of the scenario:

=========  ==========================  ==========================
name       l, m, c, d (x nominal)      sup |d(t)| (N m)
=========  ==========================  ==========================
paper      1 (exact)                   0.3 (0.1 + 0.2)
long       1 (exact)                   0.3
random     1 (exact)                   0.45 (3 terms of at most 0.15)
mismatch   l 1; m, c, d in [0.8, 1.2]  0.3
=========  ==========================  ==========================

Imperfections (:mod:`funnel_env.imperfections`: noise, delay, actuator lag, plant scaling) are outside
the published set.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from funnel_env.disturbances import SumOfSines, paper_disturbance, random_multisine
from funnel_env.funnels import PAPER_FUNNELS, Funnel
from funnel_env.params import PAPER_PARAMS, ArmParams
from funnel_env.reference import PAPER_REFERENCE, TransitionReference

__all__ = ["Scenario", "Episode", "UncertaintySet", "SCENARIOS", "get_scenario"]

_PARAM_NAMES = ("l", "m", "c", "d")
MULTISINE_TERMS, MULTISINE_AMP = 3, 0.15
"""Terms and largest amplitude (N m) of the ``random`` scenario's multi-sine disturbance."""


@dataclass(frozen=True)
class UncertaintySet:
    """What a scenario may draw, published: relative parameter ranges and a disturbance bound.

    An episode belongs to the set when each of its plant's l, m, c, d lies in ``[lo, hi] x`` the nominal
    value (``s`` scales with ``l``) and its disturbance satisfies ``sup_t |d(t)| <= disturbance_bound``.

    Parameters
    ----------
    l, m, c, d : tuple of float
        ``(lo, hi)`` relative factors of the nominal value, ``0 < lo <= 1 <= hi``; ``(1, 1)``: exact.
    disturbance_bound : float
        Bound on |d(t)| in N m, finite and >= 0.

    Raises
    ------
    ValueError
        Naming the field and the allowed range.
    """

    l: tuple[float, float] = (1.0, 1.0)  # noqa: E741 - the paper's name
    m: tuple[float, float] = (1.0, 1.0)
    c: tuple[float, float] = (1.0, 1.0)
    d: tuple[float, float] = (1.0, 1.0)
    disturbance_bound: float = 0.0

    def __post_init__(self) -> None:
        for name in _PARAM_NAMES:
            v = getattr(self, name)
            try:
                lo, hi = (float(x) for x in v)
            except (TypeError, ValueError):
                raise ValueError(f"UncertaintySet.{name} must be a pair (lo, hi) of factors, got {v!r}") from None
            if not (math.isfinite(lo) and math.isfinite(hi) and 0.0 < lo <= 1.0 <= hi):
                raise ValueError(f"UncertaintySet.{name} must satisfy 0 < lo <= 1 <= hi (finite), got {v!r}")
            object.__setattr__(self, name, (lo, hi))
        b = float(self.disturbance_bound)
        if not (math.isfinite(b) and b >= 0.0):
            raise ValueError(f"UncertaintySet.disturbance_bound must be a finite number >= 0 (N m), got {b!r}")
        object.__setattr__(self, "disturbance_bound", b)

    @property
    def uncertain(self) -> tuple[str, ...]:
        """The parameters whose range is not a single point."""
        return tuple(n for n in _PARAM_NAMES if getattr(self, n)[0] != getattr(self, n)[1])

    def vertices(self, nominal: ArmParams) -> list[ArmParams]:
        """The plants at the corners of the parameter box (``2**len(uncertain)``; the nominal plant if none).

        Order: binary over :attr:`uncertain` (lo before hi), the first parameter slowest.
        """
        names = self.uncertain
        out = []
        for corner in itertools.product((0, 1), repeat=len(names)):
            ch = {n: getattr(nominal, n) * getattr(self, n)[i] for n, i in zip(names, corner, strict=True)}
            if "l" in ch:
                ch["s"] = nominal.s * ch["l"] / nominal.l
            out.append(nominal.replace(**ch))
        return out

    def plant(self, nominal: ArmParams, factors: Any, name: str = "plant_factors") -> ArmParams:
        """The plant ``m, c, d = factors x nominal`` (l stays nominal), checked to lie in this set.

        Parameters
        ----------
        nominal : ArmParams
        factors : sequence of 3 floats
            The relative factors of m, c and d.
        name : str
            How messages name ``factors`` (default ``plant_factors``; the env's reset passes
            ``options['plant_factors']``).

        Raises
        ------
        ValueError
            Naming ``name``, the parameter and its allowed range, for factors that are not three finite
            numbers or lie outside the set.
        """
        try:
            f = [float(v) for v in np.asarray(factors, dtype=float).reshape(-1)]
        except (TypeError, ValueError):
            raise ValueError(f"{name} must be three factors (m, c, d) of the nominal plant, got {factors!r}") from None
        if len(f) != 3:
            raise ValueError(f"{name} must be three factors (m, c, d) of the nominal plant, got {factors!r}")
        for n, v in zip(("m", "c", "d"), f, strict=True):
            lo, hi = getattr(self, n)
            if not (math.isfinite(v) and lo <= v <= hi):
                raise ValueError(f"{name}: the factor of {n} must lie in the published set [{lo:g}, {hi:g}], got {v!r}")
        return nominal.replace(m=nominal.m * f[0], c=nominal.c * f[1], d=nominal.d * f[2])

    def contains(self, nominal: ArmParams, episode: Episode, rtol: float = 1e-12) -> bool:
        """Whether ``episode`` (its plant and disturbance bound) lies in this set around ``nominal``."""
        for n in _PARAM_NAMES:
            lo, hi = getattr(self, n)
            f = getattr(episode.plant, n) / getattr(nominal, n)
            if not (lo * (1.0 - rtol) <= f <= hi * (1.0 + rtol)):
                return False
        return episode.disturbance.bound <= self.disturbance_bound * (1.0 + rtol)

    def as_dict(self) -> dict[str, object]:
        """The fields as plain Python values (JSON-friendly)."""
        return {**{n: list(getattr(self, n)) for n in _PARAM_NAMES}, "disturbance_bound": self.disturbance_bound}


@dataclass(frozen=True)
class Episode:
    """What one episode really is (drawn by :meth:`Scenario.sample`)."""

    plant: ArmParams
    reference: TransitionReference
    disturbance: SumOfSines


@dataclass(frozen=True)
class Scenario:
    """A benchmark configuration.

    Parameters
    ----------
    name : str
    horizon : float
        Episode length in s.
    nominal : ArmParams
        The published model (what model-based controllers use).
    reference : TransitionReference
        The nominal reference; ``random`` replaces its ``yf`` per episode (the observation carries it).
    funnels : tuple of Funnel
        (phi0, phi1, phi2); phi0 defines the output funnel |y - y_ref| < 1/phi0(t).
    randomize_disturbance : bool
    target_range : tuple of float or None
        Range of yf drawn per episode, or None for the nominal value.
    mismatch : float
        Relative half-width of the uniform perturbation of m, c, d (0 for none).
    """

    name: str
    horizon: float
    nominal: ArmParams = PAPER_PARAMS
    reference: TransitionReference = PAPER_REFERENCE
    funnels: tuple[Funnel, Funnel, Funnel] = PAPER_FUNNELS
    randomize_disturbance: bool = False
    target_range: tuple[float, float] | None = None
    mismatch: float = 0.0
    description: str = field(default="", compare=False)

    @property
    def uncertainty(self) -> UncertaintySet:
        """The published uncertainty set: every episode :meth:`sample` draws lies in it (module docstring)."""
        r = (1.0 - self.mismatch, 1.0 + self.mismatch)
        bound = MULTISINE_TERMS * MULTISINE_AMP if self.randomize_disturbance else paper_disturbance().bound
        return UncertaintySet(m=r, c=r, d=r, disturbance_bound=bound)

    def sample(self, rng: np.random.Generator) -> Episode:
        """Draw one episode's plant, reference and disturbance from ``rng``.

        The draws happen in a fixed order (mismatch, target, disturbance), so a seed fixes the episode.
        """
        plant = self.nominal
        if self.mismatch:
            f = rng.uniform(1.0 - self.mismatch, 1.0 + self.mismatch, size=3)
            plant = plant.replace(m=plant.m * f[0], c=plant.c * f[1], d=plant.d * f[2])
        ref = self.reference
        if self.target_range is not None:
            ref = ref.with_target(float(rng.uniform(*self.target_range)))
        if self.randomize_disturbance:
            dist = random_multisine(rng, MULTISINE_TERMS, (0.0, MULTISINE_AMP))
        else:
            dist = paper_disturbance()
        return Episode(plant, ref, dist)


SCENARIOS: dict[str, Scenario] = {
    "paper": Scenario("paper", 3.0, description="the paper's case study, 0-3 s"),
    "long": Scenario("long", 8.0, description="the paper's case study over 0-8 s"),
    "random": Scenario(
        "random",
        3.0,
        randomize_disturbance=True,
        target_range=(math.pi / 8.0, 3.0 * math.pi / 8.0),
        description="random multi-sine disturbance and target angle per episode",
    ),
    "mismatch": Scenario("mismatch", 3.0, mismatch=0.2, description="plant m, c, d perturbed by up to 20 %"),
}


def get_scenario(name: str) -> Scenario:
    """The scenario called ``name``; raises ``ValueError`` naming the allowed values otherwise."""
    try:
        return SCENARIOS[name]
    except (KeyError, TypeError):
        raise ValueError(f"scenario must be one of {sorted(SCENARIOS)}, got {name!r}") from None
