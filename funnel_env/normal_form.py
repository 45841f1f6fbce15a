"""Byrnes-Isidori form, internal dynamics (11) and their linearisation (12)-(17) (Sec. 4.2-4.3).

eta1 = beta, eta2 = (1/3 + cos(beta)/2) alpha_dot + beta_dot/3 (second row of M over k), with
y_dot = alpha_dot + sigma beta_dot, sigma = s/(s+l). The internal dynamics are derived here from (5),
not taken from the paper's appendix (garbled in the OCR). For s = l they reduce to the paper's
Q = [[0, -12], [-c/k, 12 d/k]], P = (10, -10 d/k).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from funnel_env.dynamics import _split, output, output_rate
from funnel_env.params import ArmParams

__all__ = ["internal_state", "internal_dynamics", "Linearization", "linearization"]


def internal_state(p: ArmParams, x: ArrayLike) -> NDArray:
    """eta = (beta, (1/3 + cos beta / 2) alpha_dot + beta_dot / 3), eq. (9)-(10), shape ``(..., 2)``."""
    _, b, ad, bd = _split(x)
    return np.stack([b, (1.0 / 3.0 + 0.5 * np.cos(b)) * ad + bd / 3.0], axis=-1)


def internal_dynamics(p: ArmParams, eta: ArrayLike, ydot: ArrayLike) -> NDArray:
    """The internal dynamics (11), d eta / dt as a function of (eta, y_dot), shape ``(..., 2)``.

    With m21 = 1/3 + cos(eta1)/2 and det = 1/3 - sigma m21:
    beta_dot = (eta2 - m21 y_dot)/det, alpha_dot = (y_dot/3 - sigma eta2)/det,
    d eta1/dt = beta_dot,
    d eta2/dt = -(c/k) eta1 - (d/k) beta_dot - sin(eta1) alpha_dot (alpha_dot + beta_dot) / 2.
    """
    eta = np.asarray(eta, dtype=float)
    ydot = np.asarray(ydot, dtype=float)
    e1, e2 = eta[..., 0], eta[..., 1]
    m21 = 1.0 / 3.0 + 0.5 * np.cos(e1)
    det = 1.0 / 3.0 - p.sigma * m21
    bd = (e2 - m21 * ydot) / det
    ad = (ydot / 3.0 - p.sigma * e2) / det
    de2 = -(p.c / p.k) * e1 - (p.d / p.k) * bd - 0.5 * np.sin(e1) * ad * (ad + bd)
    return np.stack([bd, de2], axis=-1)


@dataclass(frozen=True)
class Linearization:
    """Linearised internal dynamics (12) at eta = 0, y_dot = 0, and the unstable mode (13)-(17).

    Attributes
    ----------
    params : ArmParams
    Q : ndarray (2, 2)
    P : ndarray (2,)
    lam1, lam2 : float
        Eigenvalues of Q, lam1 < 0 < lam2 (paper: -2.274917, 5.274917).
    D : float
        (k/c)(lam1 - lam2) (paper: -7.549834).
    p2 : float
        Input weight of the unstable mode, d eta_hat2/dt = lam2 eta_hat2 + p2 y_dot (paper: 3.071232).
    """

    params: ArmParams
    Q: NDArray
    P: NDArray
    lam1: float
    lam2: float
    D: float
    p2: float

    def unstable_mode(self, eta: ArrayLike) -> NDArray:
        """eta_hat2 = (1/D)(-eta1 + lam2 (k/c) eta2), a left eigenvector of Q for lam2."""
        eta = np.asarray(eta, dtype=float)
        p = self.params
        return (-eta[..., 0] + self.lam2 * p.k / p.c * eta[..., 1]) / self.D

    def psi(self, x: ArrayLike) -> NDArray:
        """The new output y_new = Psi(x) = eta_bar2 = eta_hat2 - p2 y, eqs. (15), (17), (22)."""
        return self.unstable_mode(internal_state(self.params, x)) - self.p2 * output(self.params, x)

    def psi_derivatives(self, x: ArrayLike) -> tuple[NDArray, NDArray, NDArray]:
        """(y_new, y_new^[1], y_new^[2]) by the linearisation, eq. (16)/(22).

        y_new^[1] = lam2 (Psi + p2 y), y_new^[2] = lam2**2 (Psi + p2 y) + lam2 p2 y_dot.
        """
        psi = self.psi(x)
        hat = psi + self.p2 * output(self.params, x)
        y1 = self.lam2 * hat
        y2 = self.lam2 * y1 + self.lam2 * self.p2 * output_rate(self.params, x)
        return psi, y1, y2


def linearization(p: ArmParams) -> Linearization:
    """Linearise the internal dynamics (11) of ``p`` at the origin, eq. (12)-(13).

    Raises
    ------
    ValueError
        If the linearised internal dynamics have no unstable mode (s/l <= 2/3, Seifried & Blajer),
        or are singular (s/l = 2/3).
    """
    det0 = 1.0 / 3.0 - 5.0 * p.sigma / 6.0
    if det0 == 0.0:
        raise ValueError("the internal dynamics are singular at s/l = 2/3; choose s/l != 2/3")
    a = 1.0 / det0
    bb = -(5.0 / 6.0) / det0
    Q = np.array([[0.0, a], [-p.c / p.k, -p.d * a / p.k]])
    P = np.array([bb, -p.d * bb / p.k])
    tr = Q[0, 0] + Q[1, 1]
    dt = Q[0, 0] * Q[1, 1] - Q[0, 1] * Q[1, 0]
    disc = tr * tr / 4.0 - dt
    if disc <= 0.0:
        raise ValueError(
            f"the linearised internal dynamics of s/l = {p.s / p.l} have complex eigenvalues (no unstable real "
            "mode); the funnel design needs s/l > 2/3"
        )
    root = math.sqrt(disc)
    lam1, lam2 = tr / 2.0 - root, tr / 2.0 + root
    if not lam2 > 0.0:
        raise ValueError(
            f"the internal dynamics of s/l = {p.s / p.l} are stable (lam2 = {lam2}); the funnel design needs s/l > 2/3"
        )
    D = p.k / p.c * (lam1 - lam2)
    p2 = float((-P[0] + lam2 * p.k / p.c * P[1]) / D)
    return Linearization(p, Q, P, float(lam1), float(lam2), float(D), p2)
