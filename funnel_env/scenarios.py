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
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from funnel_env.disturbances import SumOfSines, paper_disturbance, random_multisine
from funnel_env.funnels import PAPER_FUNNELS, Funnel
from funnel_env.params import PAPER_PARAMS, ArmParams
from funnel_env.reference import PAPER_REFERENCE, TransitionReference

__all__ = ["Scenario", "Episode", "SCENARIOS", "get_scenario"]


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
        dist = random_multisine(rng) if self.randomize_disturbance else paper_disturbance()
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
