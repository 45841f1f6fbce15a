"""Equations of motion of the arm, eq. (5)-(6) of Berger & Lanza (2021), and their integration.

Every function of the model takes the state ``x = (alpha, beta, alpha_dot, beta_dot)`` as an array
whose *last* axis has length 4, so that it works on a single state or on a batch of shape ``(..., 4)``.
Two integrators share one scheme (``substeps`` fixed steps per control period of the fifth-order
Dormand-Prince method, the torque held): :func:`dopri5_step` for a single arm in plain Python floats
(fast for the scalar environment) and :func:`dopri5_step_batch` for ``N`` arms as numpy arrays (the
vector environment).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.integrate import RK45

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
    "DP5_A",
    "DP5_B",
    "DP5_C",
    "DISTURBANCES_PER_STEP",
    "stage_times",
    "stage_time_grid",
    "dopri5_step",
    "dopri5_step_batch",
    "BatchIntegrator",
    "BACKENDS",
    "batch_integrator",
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


# -- integration: Dormand-Prince 5(4) used as a fixed-step method ----------------------------------------
DP5_C: tuple[float, ...] = tuple(float(v) for v in RK45.C)
"""Stage times c_i of the Dormand-Prince tableau (as scipy's ``RK45``): 0, 1/5, 3/10, 4/5, 8/9, 1."""
DP5_A: tuple[tuple[float, ...], ...] = tuple(tuple(float(v) for v in row[:i]) for i, row in enumerate(RK45.A))
"""Stage coefficients a_ij (j < i) of the Dormand-Prince tableau."""
DP5_B: tuple[float, ...] = tuple(float(v) for v in RK45.B)
"""Weights b_i of the fifth-order solution (its seventh, FSAL stage only serves the error estimate)."""
DISTURBANCES_PER_STEP = len(DP5_C) - 1
"""New disturbance values per integrator step: the first stage reuses the previous step's last time."""


def stage_times(t: float, dt: float, substeps: int) -> list[float]:
    """The times at which one control period from ``t`` evaluates the disturbance, in stage order.

    ``1 + 5 substeps`` times: ``t``, then for substep ``i`` (``t_i = t + i h``, ``h = dt / substeps``)
    ``t_i + c_j h`` for the stage times ``c_j`` = 1/5, 3/10, 4/5, 8/9, 1 (the first stage of substep
    ``i + 1`` reuses ``t_i + h``). Tables of the disturbance use exactly these floating-point operations.
    """
    h = dt / substeps
    out = [t]
    for i in range(substeps):
        t0 = t + i * h
        out.extend(t0 + c * h for c in DP5_C[1:])
    return out


def stage_time_grid(n_steps: int, dt: float, substeps: int) -> NDArray:
    """:func:`stage_times` of the steps ``k = 0 .. n_steps - 1`` (``t = k dt``), shape (n_steps, 1 + 5 substeps).

    Vectorised with exactly the floating-point operations of :func:`stage_times` (``k dt``, ``+ i h``,
    ``+ c_j h``), so a table keyed or indexed by these times matches the integrator's calls bit for bit.
    """
    h = dt / substeps
    tk = np.arange(n_steps) * dt
    t0 = tk[:, None] + np.arange(substeps) * h  # (n_steps, substeps)
    stages = t0[:, :, None] + np.array(DP5_C[1:]) * h  # (n_steps, substeps, 5), stage order
    return np.concatenate([tk[:, None], stages.reshape(n_steps, -1)], axis=1)


_A2, _A3, _A4, _A5, _A6 = DP5_A[1:]
_B1, _B2, _B3, _B4, _B5, _B6 = DP5_B
if _B2 != 0.0:  # the fifth-order weights of Dormand-Prince skip the second stage
    raise ImportError(f"unexpected Dormand-Prince weight b_2 = {_B2}")


def dopri5_substep(
    k: float,
    c: float,
    dd: float,
    a: float,
    b: float,
    ad: float,
    bd: float,
    q1: float,
    q2: float,
    q3: float,
    q4: float,
    q5: float,
    q6: float,
    h: float,
) -> tuple[float, float, float, float]:
    """One fixed Dormand-Prince step of length ``h`` of one arm, in plain floats.

    ``k = l**2 m``, ``c``, ``dd`` are the plant's constants and ``q1 .. q6`` the total torques u + d at
    the six stage times ``t + c_j h``. Plain arithmetic and ``math`` only, so that the same function
    also compiles with numba for the ``"numba"`` batch backend (:mod:`funnel_env.fast`).
    """
    hk = 0.5 * k
    g36 = 36.0 / k
    th = 1.0 / 3.0
    fth = 5.0 / 3.0
    sin, cos = math.sin, math.cos
    a21 = _A2[0]
    a31, a32 = _A3
    a41, a42, a43 = _A4
    a51, a52, a53, a54 = _A5
    a61, a62, a63, a64, a65 = _A6
    # stage j: (b_j, ad_j, bd_j) and the accelerations (e_j, f_j) of (5) there, as in accelerations()
    sb, cb = sin(b), cos(b)
    g = g36 / (16.0 - 9.0 * cb * cb)
    F1 = hk * bd * (2.0 * ad + bd) * sb + q1
    F2 = -c * b - dd * bd - hk * ad * ad * sb
    m12 = th + 0.5 * cb
    e1, f1 = g * (F1 / 3.0 - m12 * F2), g * (-m12 * F1 + (fth + cb) * F2)

    b2, ad2, bd2 = b + h * (a21 * bd), ad + h * (a21 * e1), bd + h * (a21 * f1)
    sb, cb = sin(b2), cos(b2)
    g = g36 / (16.0 - 9.0 * cb * cb)
    F1 = hk * bd2 * (2.0 * ad2 + bd2) * sb + q2
    F2 = -c * b2 - dd * bd2 - hk * ad2 * ad2 * sb
    m12 = th + 0.5 * cb
    e2, f2 = g * (F1 / 3.0 - m12 * F2), g * (-m12 * F1 + (fth + cb) * F2)

    b3 = b + h * (a31 * bd + a32 * bd2)
    ad3 = ad + h * (a31 * e1 + a32 * e2)
    bd3 = bd + h * (a31 * f1 + a32 * f2)
    sb, cb = sin(b3), cos(b3)
    g = g36 / (16.0 - 9.0 * cb * cb)
    F1 = hk * bd3 * (2.0 * ad3 + bd3) * sb + q3
    F2 = -c * b3 - dd * bd3 - hk * ad3 * ad3 * sb
    m12 = th + 0.5 * cb
    e3, f3 = g * (F1 / 3.0 - m12 * F2), g * (-m12 * F1 + (fth + cb) * F2)

    b4 = b + h * (a41 * bd + a42 * bd2 + a43 * bd3)
    ad4 = ad + h * (a41 * e1 + a42 * e2 + a43 * e3)
    bd4 = bd + h * (a41 * f1 + a42 * f2 + a43 * f3)
    sb, cb = sin(b4), cos(b4)
    g = g36 / (16.0 - 9.0 * cb * cb)
    F1 = hk * bd4 * (2.0 * ad4 + bd4) * sb + q4
    F2 = -c * b4 - dd * bd4 - hk * ad4 * ad4 * sb
    m12 = th + 0.5 * cb
    e4, f4 = g * (F1 / 3.0 - m12 * F2), g * (-m12 * F1 + (fth + cb) * F2)

    b5 = b + h * (a51 * bd + a52 * bd2 + a53 * bd3 + a54 * bd4)
    ad5 = ad + h * (a51 * e1 + a52 * e2 + a53 * e3 + a54 * e4)
    bd5 = bd + h * (a51 * f1 + a52 * f2 + a53 * f3 + a54 * f4)
    sb, cb = sin(b5), cos(b5)
    g = g36 / (16.0 - 9.0 * cb * cb)
    F1 = hk * bd5 * (2.0 * ad5 + bd5) * sb + q5
    F2 = -c * b5 - dd * bd5 - hk * ad5 * ad5 * sb
    m12 = th + 0.5 * cb
    e5, f5 = g * (F1 / 3.0 - m12 * F2), g * (-m12 * F1 + (fth + cb) * F2)

    b6 = b + h * (a61 * bd + a62 * bd2 + a63 * bd3 + a64 * bd4 + a65 * bd5)
    ad6 = ad + h * (a61 * e1 + a62 * e2 + a63 * e3 + a64 * e4 + a65 * e5)
    bd6 = bd + h * (a61 * f1 + a62 * f2 + a63 * f3 + a64 * f4 + a65 * f5)
    sb, cb = sin(b6), cos(b6)
    g = g36 / (16.0 - 9.0 * cb * cb)
    F1 = hk * bd6 * (2.0 * ad6 + bd6) * sb + q6
    F2 = -c * b6 - dd * bd6 - hk * ad6 * ad6 * sb
    m12 = th + 0.5 * cb
    e6, f6 = g * (F1 / 3.0 - m12 * F2), g * (-m12 * F1 + (fth + cb) * F2)

    # the fifth-order solution (b_2 = 0)
    a = a + h * (_B1 * ad + _B3 * ad3 + _B4 * ad4 + _B5 * ad5 + _B6 * ad6)
    b = b + h * (_B1 * bd + _B3 * bd3 + _B4 * bd4 + _B5 * bd5 + _B6 * bd6)
    ad = ad + h * (_B1 * e1 + _B3 * e3 + _B4 * e4 + _B5 * e5 + _B6 * e6)
    bd = bd + h * (_B1 * f1 + _B3 * f3 + _B4 * f4 + _B5 * f5 + _B6 * f6)
    return a, b, ad, bd


def dopri5_step(
    p: ArmParams,
    x: tuple[float, float, float, float],
    u: float,
    disturbance: Callable[[float], float],
    t: float,
    dt: float,
    substeps: int,
) -> tuple[float, float, float, float]:
    """Advance one arm by ``dt`` with the torque ``u`` held and ``disturbance(t)`` evaluated continuously.

    ``substeps`` fixed steps of the fifth-order Dormand-Prince method (:func:`dopri5_substep`: 6
    evaluations of (5) per step, the tableau of scipy's ``RK45``), in plain Python floats;
    ``disturbance`` is called at :func:`stage_times`. At the default ``h = 0.01`` the state stays within
    1e-10 of a tight DOP853 solution over the paper episode (two classical Runge-Kutta steps of 0.005 s,
    8 evaluations, are within 6e-9). :func:`dopri5_step_batch` is the same scheme for a batch.
    """
    k, c, dd = p.k, p.c, p.d
    a, b, ad, bd = x
    h = dt / substeps
    _, c2, c3, c4, c5, _ = DP5_C
    q6 = u + disturbance(t)
    for i in range(substeps):
        t0 = t + i * h
        q1 = q6
        q2 = u + disturbance(t0 + c2 * h)
        q3 = u + disturbance(t0 + c3 * h)
        q4 = u + disturbance(t0 + c4 * h)
        q5 = u + disturbance(t0 + c5 * h)
        q6 = u + disturbance(t0 + 1.0 * h)
        a, b, ad, bd = dopri5_substep(k, c, dd, a, b, ad, bd, q1, q2, q3, q4, q5, q6, h)
    return a, b, ad, bd


_ONE = np.array(1.0)
_C79 = np.array(7.0 / 9.0)
_NHALF = np.array(-0.5)
_NTH = np.array(-1.0 / 3.0)
_FTH = np.array(5.0 / 3.0)
_SQRT_COS_LIMIT = 1.2
"""Below this |beta| the numpy kernel takes cos(beta) = sqrt(1 - sin(beta)**2) (cos > 0.36 there)."""
_EXACT_COS_BELOW_N = 512
"""Batches smaller than this call np.cos (fewer numpy calls); larger ones use the square root (faster)."""


@functools.lru_cache(maxsize=16)
def _coefficients(h: float) -> tuple[tuple[NDArray, ...], NDArray]:
    """(1, h a_j1, ..., h a_j,j-1) for stages j = 2..6 and (1, h b_1, ..., h b_6), as float arrays."""
    stage = tuple(np.array((1.0,) + tuple(h * a for a in row)) for row in DP5_A[1:])
    return stage, np.array((1.0,) + tuple(h * b for b in DP5_B))


class BatchIntegrator:
    """Dormand-Prince steps of ``n`` arms with per-arm plants, on buffers allocated once (numpy).

    :func:`dopri5_step_batch` is the functional form; the vector environment keeps one of these and
    calls :meth:`set_plants` only when an episode draws a new plant. ``K[0]`` holds the state
    (alpha, beta, alpha_dot, beta_dot) at the start of a step and ``K[j]`` (j = 1..6) its derivative at
    stage j, so that every stage state, and the new state, is one ``np.dot`` of the coefficients
    (1, h a_j1, ...) with the first rows of ``K`` viewed as ``(7, 4 n)``.

    Parameters
    ----------
    n : int
        Number of arms, >= 1.
    """

    name = "numpy"
    """The backend's name in :data:`BACKENDS`."""

    def __init__(self, n: int) -> None:
        self.n = n
        K = self.K = np.zeros((7, 4, n))
        self._Kf = K.reshape(7, 4 * n)
        Z = np.empty((4, n))  # the state of stages 2-6
        self._Zf = Z.reshape(4 * n)
        self._tmp = np.empty(4 * n)
        self._hk, self._g4 = np.ones((2, n))  # k/2, 4/k
        self._CD = np.ones((2, n))  # -c, -d
        self._exact = n < _EXACT_COS_BELOW_N
        # scratch rows, the (F1, F2) pair, the rows (1/3, -m12, m22) and their products
        sb, s2, cb, g, hs, T, A = np.empty((7, n))
        FF, MM, PP, PCD = np.empty((2, n)), np.empty((3, n)), np.empty((4, n)), np.empty((2, n))
        MM[0] = 1.0 / 3.0
        self._scratch = (sb, s2, cb, g, hs, T, A, FF[0], FF[1], MM[1], MM[2], PCD, PCD[0], PCD[1])
        self._prods = (MM[0:2], FF, PP[0:2], MM[1:3], PP[2:4], PP[0], PP[1], PP[2], PP[3])
        # per stage j: its state rows (b, ad, bd, the (b, bd) pair and (ad, bd)), where its
        # derivative goes ((alpha_dot, beta_dot) copied, then alpha_ddot and beta_ddot)
        self._stages = [(K[0, 1], K[0, 2], K[0, 3], K[0, 1:4:2], K[0, 2:4], K[1, 0:2], K[1, 2], K[1, 3])] + [
            (Z[1], Z[2], Z[3], Z[1:4:2], Z[2:4], K[j, 0:2], K[j, 2], K[j, 3]) for j in range(2, 7)
        ]

    def set_plants(self, k: ArrayLike, c: ArrayLike, d: ArrayLike, idx: ArrayLike | None = None) -> None:
        """Set l**2 m, c and d of every arm (or of the arms ``idx``); scalars broadcast."""
        sel = slice(None) if idx is None else np.asarray(idx)
        k = np.asarray(k, dtype=float)
        self._hk[sel] = 0.5 * k
        self._g4[sel] = 4.0 / k
        self._CD[0, sel] = np.negative(c)
        self._CD[1, sel] = np.negative(d)

    def step(self, x: NDArray, u: NDArray, D: NDArray, h: float, substeps: int, out: NDArray) -> NDArray:
        """Advance the states ``x`` (shape (4, n)) by ``substeps`` steps of ``h`` into ``out`` (shape (4, n)).

        ``u`` (shape (n,)) is the held torque and ``D`` the disturbance at the :func:`stage_times`, shape
        ``(1 + 5 substeps, n)``. ``out`` must be C-contiguous (the new state is written through a flat view).
        """
        if out.shape != (4, self.n) or not out.flags.c_contiguous:
            raise ValueError(f"out must be a C-contiguous array of shape (4, {self.n}), got shape {out.shape}")
        K0, Kf, Zf, tmp, st = self.K[0], self._Kf, self._Zf, self._tmp, self._stages
        K0[...] = x
        Q = np.add(D, u)  # the total torques
        coef, final = _coefficients(h)
        dot = np.dot
        for i in range(substeps):
            r = DISTURBANCES_PER_STEP * i
            self._acc_into(st[0], Q[r])
            for j in range(1, 6):
                dot(coef[j - 1], Kf[: j + 1], Zf)
                self._acc_into(st[j], Q[r + j])
            if i + 1 < substeps:
                dot(final, Kf, tmp)
                K0[...] = tmp.reshape(4, self.n)
            else:
                dot(final, Kf, out.reshape(4 * self.n))
        return out

    def _acc_into(self, stage: tuple, q: NDArray) -> None:
        """The derivative of the stage state, written into ``K[j]``: the accelerations of eq. (5).

        The same formulas as :func:`accelerations`, arranged for few numpy calls: with ``sb = sin b``,
        ``g = 36 / (k (16 - 9 cos**2 b)) = (4/k) / (7/9 + sb**2)``, ``F1 = k/2 sb bd (2 ad + bd) + q``,
        ``F2 = -c b - d bd - k/2 sb ad**2`` and ``m12 = 1/3 + cos(b)/2``, ``m22 = 5/3 + cos b``:
        ``alpha_ddot = g (F1/3 - m12 F2)``, ``beta_ddot = g (m22 F2 - m12 F1)``.
        """
        mul, add, sub = np.multiply, np.add, np.subtract
        b, ad, bd, b_bd, vel, vel_out, add_out, bdd_out = stage
        sb, s2, cb, g, hs, T, A, F1, F2, MM1, MM2, PCD, PCD0, PCD1 = self._scratch
        np.copyto(vel_out, vel)  # (alpha_dot, beta_dot): the derivative of (alpha, beta)
        np.sin(b, sb)
        mul(sb, sb, s2)
        if self._exact:
            np.cos(b, cb)
        else:
            sub(_ONE, s2, cb)
            np.sqrt(cb, cb)
            np.absolute(b, T)
            if T.max() > _SQRT_COS_LIMIT:  # cos(b) may be negative (or b is not finite): take it exactly
                np.cos(b, cb)
        add(s2, _C79, g)
        np.divide(self._g4, g, g)
        mul(self._hk, sb, hs)
        add(ad, bd, T)
        add(T, ad, T)
        mul(T, bd, T)
        mul(T, hs, T)
        add(T, q, F1)
        mul(ad, ad, A)
        mul(A, hs, A)
        mul(self._CD, b_bd, PCD)  # -c b, -d bd
        add(PCD0, PCD1, F2)
        sub(F2, A, F2)
        mul(cb, _NHALF, MM1)
        add(MM1, _NTH, MM1)
        add(cb, _FTH, MM2)
        MM01, FF, PP01, MM12, PP23, P0, P1, P2, P3 = self._prods
        mul(MM01, FF, PP01)  # F1/3, -m12 F2
        mul(MM12, FF, PP23)  # -m12 F1, m22 F2
        add(P0, P1, add_out)
        add(P2, P3, bdd_out)
        mul(add_out, g, add_out)
        mul(bdd_out, g, bdd_out)


_INTEGRATORS: dict[tuple[int, str], Any] = {}


def dopri5_step_batch(
    k: NDArray | float,
    c: NDArray | float,
    d: NDArray | float,
    x: NDArray,
    u: NDArray,
    disturbance: Callable[[NDArray], NDArray] | NDArray,
    t: NDArray | None,
    dt: float,
    substeps: int,
    backend: str = "numpy",
) -> NDArray:
    """Advance ``N`` arms by ``dt``: the batched twin of :func:`dopri5_step`.

    The same scheme (``substeps`` fixed Dormand-Prince steps, torque held) as :func:`dopri5_step`, on a
    :class:`BatchIntegrator` (each stage combination one ``np.dot``); the operations are reordered, so
    the two agree to rounding (about 1e-15), not bit for bit.

    Parameters
    ----------
    k, c, d : float or ndarray of shape (N,)
        Per-arm inertia scale l**2 m, spring constant and damping (arrays allow randomised plants).
    x : ndarray, shape (N, 4)
        States; a new array is returned.
    u : ndarray, shape (N,)
        Held torques.
    disturbance : callable or ndarray
        Either a map from the times, shape (N,), to the disturbance torques, shape (N,), or the
        disturbance torques already evaluated at the :func:`stage_times`, shape ``(1 + 5 substeps, N)``.
    t : ndarray of shape (N,), or None
        Start time of each arm's step (only used when ``disturbance`` is callable).
    dt : float
        Control period.
    substeps : int
        Integrator steps per control period.
    backend : {"numpy", "numba", "auto"}
        See :func:`batch_integrator`.

    Returns
    -------
    ndarray, shape (N, 4)
        The states at ``t + dt`` (the transpose of a C-contiguous ``(4, N)`` array).
    """
    x = np.asarray(x, dtype=float)
    n = x.shape[0]
    h = dt / substeps
    rows = 1 + DISTURBANCES_PER_STEP * substeps
    if callable(disturbance):
        t = np.broadcast_to(np.asarray(t, dtype=float), (n,))
        Q = np.empty((rows, n))
        for r, tr in enumerate(stage_times(t, dt, substeps)):
            Q[r] = disturbance(tr)
    else:
        Q = np.array(disturbance, dtype=float)
        if Q.shape != (rows, n):
            raise ValueError(f"disturbance array must have shape {(rows, n)}, got {Q.shape}")
    key = (n, backend)
    integ = _INTEGRATORS.get(key)
    if integ is None:
        if len(_INTEGRATORS) > 8:
            _INTEGRATORS.clear()
        integ = _INTEGRATORS[key] = batch_integrator(n, backend)
    integ.set_plants(k, c, d)
    u = np.broadcast_to(np.asarray(u, dtype=float), (n,))
    out = np.empty((4, n))
    return integ.step(np.ascontiguousarray(x.T), u, Q, h, substeps, out).T


BACKENDS: tuple[str, ...] = ("auto", "numpy", "numba")
"""Backends of the batched integrator: numba's compiled :func:`dopri5_substep` if installed, or numpy."""


def batch_integrator(n: int, backend: str = "auto") -> Any:
    """A batched Dormand-Prince integrator for ``n`` arms: ``set_plants(k, c, d, idx)``, ``step(...)``.

    Parameters
    ----------
    n : int
        Number of arms.
    backend : {"auto", "numpy", "numba"}
        ``"numba"`` compiles :func:`dopri5_substep` itself, the function of the single environment,
        over a loop on the arms (:mod:`funnel_env.fast`; needs ``pip install 'funnel-arm[fast]'``);
        ``"numpy"`` is :class:`BatchIntegrator`; ``"auto"`` takes numba when it is installed. Both agree
        with :func:`dopri5_step` to rounding.

    Raises
    ------
    ValueError
        If ``backend`` is not one of :data:`BACKENDS`, or is ``"numba"`` and numba is not installed.
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {list(BACKENDS)}, got {backend!r}")
    if backend != "numpy":
        try:
            from funnel_env.fast import NumbaBatchIntegrator
        except ImportError as exc:
            if backend == "numba":
                raise ValueError(
                    f"backend='numba' needs the numba package ({exc}); pip install 'funnel-arm[fast]' or use "
                    "backend='numpy'"
                ) from None
        else:
            return NumbaBatchIntegrator(n)
    return BatchIntegrator(n)
