"""Pure control laws of the funnel controllers (Berger & Lanza 2021, eqs. (20)-(24); Berger, Le & Reis 2018).

Everything here is a function of explicit arrays (batched over any leading shape) and shared by the
sampled policies (:mod:`baselines.policies`) and the continuous-time reproduction
(:mod:`baselines.reproduce`). The corrections to the paper's printed text (see the docs, Model) are applied:
``e0^[1]`` uses ``ybar_ref'`` (the paper prints ``y_ref'``), ``kappa0 = 1`` (``k0^[1]`` is the derivative of ``k0``),
the observer gain is ``L = (l1, l2, l3)`` with ``y_new^[1] = zeta2``, ``y_new^[2] = zeta3``, and the sign is
``u = +k2 e2`` (the new output's high-frequency gain ``lam2 p2 Gamma`` is negative on B).

Behaviour at a funnel violation
-------------------------------
The gain ``k_i = 1/(1 - phi_i^2 e_i^2)`` exists only while ``phi_i |e_i| < 1``. Beyond, the formula
would give a negative gain (a silent sign flip). Here every gain is *saturated*:
``k_i = 1 / max(1 - phi_i^2 e_i^2, 1/gain_cap)``, so ``k_i <= gain_cap`` keeps its sign, and where the
cap is active its time derivative (used in ``e1^[1]``) is taken as 0, the derivative of the implemented
(constant) gain. The diagnostics flag ``capped`` (per gain) and ``violation`` (some ``phi_i|e_i| >= 1``).
The default cap :data:`GAIN_CAP` = 1e3 becomes active at ``phi_i |e_i| > sqrt(1 - 1e-3) = 0.9995``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg import expm

from funnel_env.normal_form import Linearization
from funnel_env.reference import NewReference, TransitionReference

__all__ = [
    "GAIN_CAP",
    "PAPER_OBSERVER_GAINS",
    "funnel_gain",
    "funnel_law",
    "funnel_law_scalar",
    "naive_law",
    "observer_matrix",
    "observer_discretization",
    "ScaledNewReference",
]

GAIN_CAP = 1.0e3
"""Default cap of the funnel gains k_i (see the module docstring)."""

PAPER_OBSERVER_GAINS = (1.0e2, 1.0e5, 1.0e6)
"""High-gain observer gains (l1, l2, l3) of Sec. 5."""


def funnel_gain(ratio: ArrayLike, gain_cap: float = GAIN_CAP) -> tuple[NDArray, NDArray]:
    """Saturated funnel gain ``k = 1/max(1 - ratio**2, 1/gain_cap)`` and the mask where the cap is active.

    Parameters
    ----------
    ratio : array_like
        ``phi(t) e(t)`` (the sign does not matter).
    gain_cap : float
        Upper bound of the gain, finite and > 1. (The paper's law has no bound; below the cap the two agree.)
    """
    r = np.asarray(ratio, dtype=float)
    den = 1.0 - r * r
    floor = 1.0 / gain_cap
    capped = ~(den > floor)  # NaN counts as capped
    with np.errstate(divide="ignore"):
        k = 1.0 / np.where(capped, floor, den)
    return k, capped


def funnel_law(
    e0: ArrayLike,
    e0_1: ArrayLike,
    e0_2: ArrayLike,
    phi: tuple[ArrayLike, ArrayLike, ArrayLike],
    phi0_dot: ArrayLike,
    gain_cap: float = GAIN_CAP,
) -> tuple[NDArray, dict[str, NDArray]]:
    """The relative-degree-3 funnel law of (21), (23)/(24) for the new output.

    Parameters
    ----------
    e0, e0_1, e0_2 : array_like
        ``e0 = y_new - ybar_ref`` (20) and its derivatives ``e0^[1] = y_new^[1] - ybar_ref'``,
        ``e0^[2] = y_new^[2] - ybar_ref''`` (21, corrected).
    phi : tuple of array_like
        ``(phi0, phi1, phi2)`` at the current time.
    phi0_dot : array_like
        Time derivative of ``phi0``.
    gain_cap : float
        Cap of each gain (module docstring).

    Returns
    -------
    u : ndarray
        Torque ``u = + k2 e2`` (23)/(24).
    diagnostics : dict of ndarray
        ``e0, e1, e2, k0, k1, k2``, ``ratio`` (shape ``(..., 3)``: ``phi_i |e_i|``), ``capped`` (bool,
        ``(..., 3)``) and ``violation`` (bool: some ``phi_i |e_i| >= 1``).
    """
    e0 = np.asarray(e0, dtype=float)
    e0_1 = np.asarray(e0_1, dtype=float)
    e0_2 = np.asarray(e0_2, dtype=float)
    phi0, phi1, phi2 = (np.asarray(p, dtype=float) for p in phi)
    k0, c0 = funnel_gain(phi0 * e0, gain_cap)
    e1 = e0_1 + k0 * e0  # (23): e1 = e0^[1] + k0 e0
    # (21) with kappa0 = 1: k0^[1] = 2 k0^2 phi0 e0 (phi0' e0 + phi0 e0^[1]); 0 where k0 is held at its cap
    k0_1 = np.where(c0, 0.0, 2.0 * k0 * k0 * phi0 * e0 * (phi0_dot * e0 + phi0 * e0_1))
    e1_1 = e0_2 + k0 * e0_1 + k0_1 * e0  # (21)
    k1, c1 = funnel_gain(phi1 * e1, gain_cap)
    e2 = e1_1 + k1 * e1  # (23): e2 = e1^[1] + k1 e1
    k2, c2 = funnel_gain(phi2 * e2, gain_cap)
    u = k2 * e2  # (23)/(24): positive sign
    ratio = np.stack([np.abs(phi0 * e0), np.abs(phi1 * e1), np.abs(phi2 * e2)], axis=-1)
    diag = {
        "e0": e0,
        "e1": e1,
        "e2": e2,
        "k0": k0,
        "k1": k1,
        "k2": k2,
        "ratio": ratio,
        "capped": np.stack([c0, c1, c2], axis=-1),
        "violation": ~np.all(ratio < 1.0, axis=-1),
    }
    return u, diag


def funnel_law_scalar(
    e0: float,
    e0_1: float,
    e0_2: float,
    phi0: float,
    phi1: float,
    phi2: float,
    phi0_dot: float,
    gain_cap: float = GAIN_CAP,
) -> tuple[float, float, float, float]:
    """:func:`funnel_law` for plain floats (the fast continuous-time right-hand side).

    Returns ``(u, phi0 |e0|, phi1 |e1|, phi2 |e2|)``; same operations as :func:`funnel_law`.
    """
    floor = 1.0 / gain_cap
    r0 = phi0 * e0
    den = 1.0 - r0 * r0
    if den > floor:
        k0 = 1.0 / den
        k0_1 = 2.0 * k0 * k0 * phi0 * e0 * (phi0_dot * e0 + phi0 * e0_1)
    else:
        k0 = gain_cap
        k0_1 = 0.0
    e1 = e0_1 + k0 * e0
    e1_1 = e0_2 + k0 * e0_1 + k0_1 * e0
    r1 = phi1 * e1
    den = 1.0 - r1 * r1
    k1 = 1.0 / den if den > floor else gain_cap
    e2 = e1_1 + k1 * e1
    r2 = phi2 * e2
    den = 1.0 - r2 * r2
    k2 = 1.0 / den if den > floor else gain_cap
    return k2 * e2, abs(r0), abs(r1), abs(r2)


def naive_law(
    e: ArrayLike,
    e_dot: ArrayLike,
    phi0: ArrayLike,
    phi0_dot: ArrayLike,
    phi1: ArrayLike,
    gain_cap: float = GAIN_CAP,
    hf_sign: float = -1.0,
) -> tuple[NDArray, dict[str, NDArray]]:
    """Relative-degree-2 funnel law of Berger, Le & Reis (2018) on the original output.

    ``e0 = y - y_ref``, ``k0 = 1/(1 - phi0^2 e0^2)``, ``e1 = e0' + k0 e0``, ``k1 = 1/(1 - phi1^2 e1^2)``,
    ``u = -sign(Gamma) k1 e1``; on B the high-frequency gain ``Gamma`` (Sec. 3) is negative
    (``hf_sign = -1``), so ``u = + k1 e1``. Gains are saturated as in :func:`funnel_gain`.
    ``phi0_dot`` is unused by the law (kept for a uniform call) but checked for shape.

    Returns
    -------
    u : ndarray
    diagnostics : dict of ndarray
        ``e0, e1, k0, k1``, ``ratio`` (``(..., 2)``), ``capped`` (``(..., 2)``), ``violation``.
    """
    if hf_sign not in (-1.0, 1.0):
        raise ValueError(f"hf_sign must be -1 or +1, got {hf_sign!r}")
    e0 = np.asarray(e, dtype=float)
    e0_1 = np.asarray(e_dot, dtype=float)
    phi0 = np.asarray(phi0, dtype=float)
    np.broadcast_shapes(np.shape(phi0_dot), e0.shape)
    phi1 = np.asarray(phi1, dtype=float)
    k0, c0 = funnel_gain(phi0 * e0, gain_cap)
    e1 = e0_1 + k0 * e0
    k1, c1 = funnel_gain(phi1 * e1, gain_cap)
    u = -hf_sign * k1 * e1
    ratio = np.stack([np.abs(phi0 * e0), np.abs(phi1 * e1)], axis=-1)
    return u, {
        "e0": e0,
        "e1": e1,
        "k0": k0,
        "k1": k1,
        "ratio": ratio,
        "capped": np.stack([c0, c1], axis=-1),
        "violation": ~np.all(ratio < 1.0, axis=-1),
    }


def observer_matrix(gains: tuple[float, float, float] = PAPER_OBSERVER_GAINS) -> tuple[NDArray, NDArray]:
    """(A, L) of the high-gain observer (24): ``zeta' = A zeta + L Psi``, ``A = Z - L e1^T``.

    ``zeta1' = l1 (Psi - zeta1) + zeta2``, ``zeta2' = l2 (Psi - zeta1) + zeta3``, ``zeta3' = l3 (Psi - zeta1)``.
    """
    l1, l2, l3 = (float(g) for g in gains)
    A = np.array([[-l1, 1.0, 0.0], [-l2, 0.0, 1.0], [-l3, 0.0, 0.0]])
    return A, np.array([l1, l2, l3])


def observer_discretization(
    h: float, gains: tuple[float, float, float] = PAPER_OBSERVER_GAINS
) -> tuple[NDArray, NDArray]:
    """Exact zero-order-hold discretisation of the observer over ``h``: ``zeta_{k+1} = Ad zeta_k + Bd Psi_k``.

    ``expm([[A, L], [0, 0]] h) = [[Ad, Bd], [0, 1]]`` (scipy.linalg.expm), exact for ``Psi`` held over the step.
    """
    if not (math.isfinite(h) and h >= 0.0):
        raise ValueError(f"h must be a finite number >= 0, got {h!r}")
    A, L = observer_matrix(gains)
    M = np.zeros((4, 4))
    M[:3, :3] = A
    M[:3, 3] = L
    E = expm(M * h)
    return E[:3, :3].copy(), E[:3, 3].copy()


@dataclass(frozen=True)
class ScaledNewReference:
    """The new reference (18)-(19) of any transition ``y0 -> yf`` with the timing of ``timing``, batched.

    ybar_ref is affine in (y0, yf): with ``u(t)`` the :class:`~funnel_env.reference.NewReference` of the
    unit transition 0 -> 1, ``ybar_ref = -p2 y0 + (yf - y0) u(t)`` (a constant y0 has the bounded
    solution ``-p2 y0`` of (18)), and the derivatives scale by ``yf - y0``. So one closed-form evaluation
    serves a batch of episodes with different targets.
    """

    timing: TransitionReference
    lam: float
    p2: float

    @classmethod
    def from_linearization(cls, reference: TransitionReference, lin: Linearization) -> ScaledNewReference:
        """Build from a reference (only its t0, tf are used) and the linearised internal dynamics."""
        return cls(reference, lin.lam2, lin.p2)

    @cached_property
    def unit(self) -> NewReference:
        """The closed-form NewReference of the unit transition 0 -> 1 with this timing."""
        return NewReference(TransitionReference(0.0, 1.0, self.timing.t0, self.timing.tf), self.lam, self.p2)

    def derivatives(self, t: ArrayLike, y0: ArrayLike, yf: ArrayLike) -> tuple[NDArray, NDArray, NDArray]:
        """(ybar_ref, ybar_ref', ybar_ref'') at times ``t`` for the transitions ``y0 -> yf`` (broadcast)."""
        return self.unit.derivatives(t, y0, yf)

    def scalar(self, t: float, y0: float, yf: float) -> tuple[float, float, float]:
        """(ybar_ref, ybar_ref', ybar_ref'') at a float ``t`` in plain Python (fast path of :meth:`derivatives`)."""
        return self.unit.scalar(t, y0, yf)
