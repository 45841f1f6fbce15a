"""Equations of motion of the arm, eq. (5)-(6) of Berger & Lanza (2021), and their integration.

Every function of the model takes the state ``x = (alpha, beta, alpha_dot, beta_dot)`` as an array
whose *last* axis has length 4, so that it works on a single state or on a batch of shape ``(..., 4)``.
Two integrators share one scheme (classical Runge-Kutta with ``substeps`` steps per control period and
the torque held): :func:`rk4_step` for a single arm in plain Python floats (fast for the scalar
environment) and :func:`rk4_step_batch` for ``N`` arms as numpy arrays (the vector environment).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from funnel_env.params import ArmParams

__all__ = [
    "mass_matrix",
    "forces",
    "accelerations",
    "state_derivative",
    "energy",
    "output",
    "output_rate",
    "hf_gain",
    "in_B",
    "beta_margin",
    "BETA_COS_BOUND",
    "rk4_step",
    "rk4_step_batch",
]

BETA_COS_BOUND = 2.0 / 3.0
"""The set B = {beta : cos(beta) > 2/3} on which the relative degree 2 holds (Sec. 3)."""


def _split(x: ArrayLike) -> tuple[NDArray, NDArray, NDArray, NDArray]:
    x = np.asarray(x, dtype=float)
    if x.shape[-1:] != (4,):
        raise ValueError(f"state x must have last axis of length 4, got shape {x.shape}")
    return x[..., 0], x[..., 1], x[..., 2], x[..., 3]


def mass_matrix(p: ArmParams, x: ArrayLike) -> NDArray:
    """Mass matrix M(beta) of eq. (5), shape ``(..., 2, 2)``.

    M = l**2 m [[5/3 + cos b, 1/3 + cos b / 2], [1/3 + cos b / 2, 1/3]].
    """
    _, b, _, _ = _split(x)
    cb = np.cos(b)
    m12 = p.k * (1.0 / 3.0 + 0.5 * cb)
    out = np.empty(b.shape + (2, 2))
    out[..., 0, 0] = p.k * (5.0 / 3.0 + cb)
    out[..., 0, 1] = m12
    out[..., 1, 0] = m12
    out[..., 1, 1] = p.k / 3.0
    return out


def forces(p: ArmParams, x: ArrayLike) -> NDArray:
    """Generalised forces (f1, f2) of eq. (5) without the input, shape ``(..., 2)``.

    f1 = k/2 beta_dot (2 alpha_dot + beta_dot) sin beta,
    f2 = -c beta - d beta_dot - k/2 alpha_dot**2 sin beta.
    """
    _, b, ad, bd = _split(x)
    sb = np.sin(b)
    f1 = 0.5 * p.k * bd * (2.0 * ad + bd) * sb
    f2 = -p.c * b - p.d * bd - 0.5 * p.k * ad * ad * sb
    return np.stack([f1, f2], axis=-1)


def accelerations(p: ArmParams, x: ArrayLike, torque: ArrayLike) -> NDArray:
    """(alpha_ddot, beta_ddot) solving eq. (5), M q_ddot = f + (1, 0)^T (u + d), shape ``(..., 2)``.

    ``torque`` is the total torque u + d(t) on the first link, broadcast against ``x[..., 0]``.
    Uses det M = k**2 (16 - 9 cos**2 b) / 36.
    """
    _, b, ad, bd = _split(x)
    sb, cb = np.sin(b), np.cos(b)
    g = 36.0 / (p.k * (16.0 - 9.0 * cb * cb))
    F1 = 0.5 * p.k * bd * (2.0 * ad + bd) * sb + np.asarray(torque, dtype=float)
    F2 = -p.c * b - p.d * bd - 0.5 * p.k * ad * ad * sb
    m12 = 1.0 / 3.0 + 0.5 * cb
    add = g * (F1 / 3.0 - m12 * F2)
    bdd = g * (-m12 * F1 + (5.0 / 3.0 + cb) * F2)
    return np.stack([add, bdd], axis=-1)


def state_derivative(p: ArmParams, x: ArrayLike, torque: ArrayLike) -> NDArray:
    """First-order form x_dot = f(x) + g(x) (u + d) of (5) (Sec. 3), shape ``(..., 4)``."""
    x = np.asarray(x, dtype=float)
    acc = accelerations(p, x, torque)
    return np.concatenate([x[..., 2:4], acc], axis=-1)


def energy(p: ArmParams, x: ArrayLike) -> NDArray:
    """Total energy: kinetic 1/2 q_dot^T M q_dot plus spring 1/2 c beta**2 (no gravity).

    Along solutions of (5), dE/dt = (u + d) alpha_dot - d_damp beta_dot**2.
    """
    _, b, ad, bd = _split(x)
    cb = np.cos(b)
    kin = 0.5 * p.k * ((5.0 / 3.0 + cb) * ad * ad + 2.0 * (1.0 / 3.0 + 0.5 * cb) * ad * bd + bd * bd / 3.0)
    return kin + 0.5 * p.c * b * b


def output(p: ArmParams, x: ArrayLike) -> NDArray:
    """Output y = alpha + s/(s+l) beta, eq. (6)."""
    a, b, _, _ = _split(x)
    return a + p.sigma * b


def output_rate(p: ArmParams, x: ArrayLike) -> NDArray:
    """Output rate y_dot = alpha_dot + s/(s+l) beta_dot."""
    _, _, ad, bd = _split(x)
    return ad + p.sigma * bd


def hf_gain(p: ArmParams, x: ArrayLike) -> NDArray:
    """High-frequency gain Gamma(x) = [1, s/(s+l)] M^{-1} (1, 0)^T (Sec. 3).

    For s = l: Gamma = 3 (2 - 3 cos b) / (k (16 - 9 cos**2 b)), negative exactly on B.
    """
    _, b, _, _ = _split(x)
    cb = np.cos(b)
    return 36.0 / (p.k * (16.0 - 9.0 * cb * cb)) * (1.0 / 3.0 - p.sigma * (1.0 / 3.0 + 0.5 * cb))


def beta_margin(x: ArrayLike) -> NDArray:
    """cos(beta) - 2/3: positive exactly when beta lies in B."""
    _, b, _, _ = _split(x)
    return np.cos(b) - BETA_COS_BOUND


def in_B(x: ArrayLike) -> NDArray:
    """Whether beta lies in B = {cos beta > 2/3} (Sec. 3)."""
    return beta_margin(x) > 0.0


def rk4_step(
    p: ArmParams,
    x: tuple[float, float, float, float],
    u: float,
    disturbance: Callable[[float], float],
    t: float,
    dt: float,
    substeps: int,
) -> tuple[float, float, float, float]:
    """Advance one arm by ``dt`` with the torque ``u`` held and ``disturbance(t)`` evaluated continuously.

    Classical Runge-Kutta with ``substeps`` equal steps, in plain Python floats (no numpy overhead):
    the four stages of (5) are written out, with the same operations in the same order as
    :func:`rk4_step_batch`, which therefore gives the same numbers for one arm.
    """
    k, c, dd = p.k, p.c, p.d
    hk = 0.5 * k
    g36 = 36.0 / k
    th = 1.0 / 3.0
    fth = 5.0 / 3.0
    a, b, ad, bd = x
    h = dt / substeps
    hh = 0.5 * h
    h6 = h / 6.0
    sin, cos = math.sin, math.cos
    q1 = u + disturbance(t)
    for i in range(substeps):
        t0 = t + i * h
        q0 = q1
        qm = u + disturbance(t0 + hh)
        q1 = u + disturbance(t0 + h)
        # stage 1
        sb, cb = sin(b), cos(b)
        g = g36 / (16.0 - 9.0 * cb * cb)
        F1 = hk * bd * (2.0 * ad + bd) * sb + q0
        F2 = -c * b - dd * bd - hk * ad * ad * sb
        m12 = th + 0.5 * cb
        k1a, k1b = g * (F1 / 3.0 - m12 * F2), g * (-m12 * F1 + (fth + cb) * F2)
        # stage 2
        b2, ad2, bd2 = b + hh * bd, ad + hh * k1a, bd + hh * k1b
        sb, cb = sin(b2), cos(b2)
        g = g36 / (16.0 - 9.0 * cb * cb)
        F1 = hk * bd2 * (2.0 * ad2 + bd2) * sb + qm
        F2 = -c * b2 - dd * bd2 - hk * ad2 * ad2 * sb
        m12 = th + 0.5 * cb
        k2a, k2b = g * (F1 / 3.0 - m12 * F2), g * (-m12 * F1 + (fth + cb) * F2)
        # stage 3
        b3, ad3, bd3 = b + hh * bd2, ad + hh * k2a, bd + hh * k2b
        sb, cb = sin(b3), cos(b3)
        g = g36 / (16.0 - 9.0 * cb * cb)
        F1 = hk * bd3 * (2.0 * ad3 + bd3) * sb + qm
        F2 = -c * b3 - dd * bd3 - hk * ad3 * ad3 * sb
        m12 = th + 0.5 * cb
        k3a, k3b = g * (F1 / 3.0 - m12 * F2), g * (-m12 * F1 + (fth + cb) * F2)
        # stage 4
        b4, ad4, bd4 = b + h * bd3, ad + h * k3a, bd + h * k3b
        sb, cb = sin(b4), cos(b4)
        g = g36 / (16.0 - 9.0 * cb * cb)
        F1 = hk * bd4 * (2.0 * ad4 + bd4) * sb + q1
        F2 = -c * b4 - dd * bd4 - hk * ad4 * ad4 * sb
        m12 = th + 0.5 * cb
        k4a, k4b = g * (F1 / 3.0 - m12 * F2), g * (-m12 * F1 + (fth + cb) * F2)
        a = a + h6 * (ad + 2.0 * ad2 + 2.0 * ad3 + ad4)
        b = b + h6 * (bd + 2.0 * bd2 + 2.0 * bd3 + bd4)
        ad = ad + h6 * (k1a + 2.0 * k2a + 2.0 * k3a + k4a)
        bd = bd + h6 * (k1b + 2.0 * k2b + 2.0 * k3b + k4b)
    return a, b, ad, bd


def _acc_batch(
    hk: NDArray | float,
    g36: NDArray | float,
    c: NDArray | float,
    dd: NDArray | float,
    b: NDArray,
    ad: NDArray,
    bd: NDArray,
    tq: NDArray,
) -> tuple[NDArray, NDArray]:
    sb = np.sin(b)
    cb = np.cos(b)
    g = g36 / (16.0 - 9.0 * cb * cb)
    F1 = hk * bd * (2.0 * ad + bd) * sb + tq
    F2 = -c * b - dd * bd - hk * ad * ad * sb
    m12 = 1.0 / 3.0 + 0.5 * cb
    return g * (F1 / 3.0 - m12 * F2), g * (-m12 * F1 + (5.0 / 3.0 + cb) * F2)


def rk4_step_batch(
    k: NDArray | float,
    c: NDArray | float,
    d: NDArray | float,
    x: NDArray,
    u: NDArray,
    disturbance: Callable[[NDArray], NDArray],
    t: NDArray,
    dt: float,
    substeps: int,
) -> NDArray:
    """Advance ``N`` arms by ``dt``: the batched twin of :func:`rk4_step`.

    Parameters
    ----------
    k, c, d : float or ndarray of shape (N,)
        Per-arm inertia scale l**2 m, spring constant and damping (arrays allow randomised plants).
    x : ndarray, shape (N, 4)
        States; a new array is returned.
    u : ndarray, shape (N,)
        Held torques.
    disturbance : callable
        Maps the times, shape (N,), to the disturbance torques, shape (N,).
    t : ndarray, shape (N,)
        Start time of each arm's step.
    dt : float
        Control period.
    substeps : int
        Runge-Kutta steps per control period.
    """
    a, b, ad, bd = x[:, 0], x[:, 1], x[:, 2], x[:, 3]
    hk = 0.5 * k
    g36 = 36.0 / k
    h = dt / substeps
    hh = 0.5 * h
    h6 = h / 6.0
    q1 = u + disturbance(t)
    for i in range(substeps):
        t0 = t + i * h
        q0 = q1
        qm = u + disturbance(t0 + hh)
        q1 = u + disturbance(t0 + h)
        k1a, k1b = _acc_batch(hk, g36, c, d, b, ad, bd, q0)
        b2, ad2, bd2 = b + hh * bd, ad + hh * k1a, bd + hh * k1b
        k2a, k2b = _acc_batch(hk, g36, c, d, b2, ad2, bd2, qm)
        b3, ad3, bd3 = b + hh * bd2, ad + hh * k2a, bd + hh * k2b
        k3a, k3b = _acc_batch(hk, g36, c, d, b3, ad3, bd3, qm)
        b4, ad4, bd4 = b + h * bd3, ad + h * k3a, bd + h * k3b
        k4a, k4b = _acc_batch(hk, g36, c, d, b4, ad4, bd4, q1)
        a = a + h6 * (ad + 2.0 * ad2 + 2.0 * ad3 + ad4)
        b = b + h6 * (bd + 2.0 * bd2 + 2.0 * bd3 + bd4)
        ad = ad + h6 * (k1a + 2.0 * k2a + 2.0 * k3a + k4a)
        bd = bd + h6 * (k1b + 2.0 * k2b + 2.0 * k3b + k4b)
    return np.stack([a, b, ad, bd], axis=1)
