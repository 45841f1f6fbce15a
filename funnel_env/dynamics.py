"""The arm's model on arrays, eq. (5)-(6) of Berger & Lanza (2021), and its integration.

The equations themselves are stated once, in plain floats, in :mod:`funnel_env.kernels`; the array
functions here are those kernels re-bound to numpy (:func:`~funnel_env.kernels.array_twin`: the same
code), so they take the state ``x = (alpha, beta, alpha_dot, beta_dot)`` as an array whose *last* axis
has length 4 and work on a single state or on a batch of shape ``(..., 4)``.

Integration: ``substeps`` fixed steps per control period of the fifth-order Dormand-Prince method with
the torque held. :func:`dopri5_step` advances one arm in plain Python floats (the scalar environment);
:class:`BatchIntegrator` advances ``N`` arms as numpy arrays (the ``"numpy"`` backend of the vector
environment; :mod:`funnel_env.backends` chooses between it and the compiled ``"numba"`` backend).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from funnel_env import kernels
from funnel_env.kernels import BETA_COS_BOUND, DISTURBANCES_PER_STEP, DP5_A, DP5_B, DP5_C, dopri5_substep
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
    "dopri5_substep",
    "dopri5_step",
    "BatchIntegrator",
]

_mass_matrix_entries = kernels.array_twin(kernels.mass_matrix_entries)
_generalized_forces = kernels.array_twin(kernels.generalized_forces)
_arm_accelerations = kernels.array_twin(kernels.arm_accelerations)
_substep = kernels.inlined("dopri5_substep")  # the kernel with its calls written out: bit for bit, faster


def _split(x: ArrayLike) -> tuple[NDArray, NDArray, NDArray, NDArray]:
    x = np.asarray(x, dtype=float)
    if x.shape[-1:] != (4,):
        raise ValueError(f"state x must have last axis of length 4, got shape {x.shape}")
    return x[..., 0], x[..., 1], x[..., 2], x[..., 3]


def mass_matrix(p: ArmParams, x: ArrayLike) -> NDArray:
    """Mass matrix M(beta) of eq. (5), shape ``(..., 2, 2)`` (:func:`~funnel_env.kernels.mass_matrix_entries`)."""
    _, b, _, _ = _split(x)
    m11, m12, m22 = _mass_matrix_entries(p.k, b)
    out = np.empty(b.shape + (2, 2))
    out[..., 0, 0] = m11
    out[..., 0, 1] = m12
    out[..., 1, 0] = m12
    out[..., 1, 1] = m22
    return out


def forces(p: ArmParams, x: ArrayLike) -> NDArray:
    """Generalised forces (f1, f2) of eq. (5) without the input, shape ``(..., 2)``.

    :func:`~funnel_env.kernels.generalized_forces`: ``f1 = k/2 beta_dot (2 alpha_dot + beta_dot) sin beta``,
    ``f2 = -c beta - d beta_dot - k/2 alpha_dot**2 sin beta``.
    """
    _, b, ad, bd = _split(x)
    return np.stack(np.broadcast_arrays(*_generalized_forces(p.k, p.c, p.d, b, ad, bd)), axis=-1)


def accelerations(p: ArmParams, x: ArrayLike, torque: ArrayLike) -> NDArray:
    """(alpha_ddot, beta_ddot) solving eq. (5), M q_ddot = f + (1, 0)^T (u + d), shape ``(..., 2)``.

    ``torque`` is the total torque u + d(t) on the first link, broadcast against ``x[..., 0]``
    (:func:`~funnel_env.kernels.arm_accelerations`).
    """
    _, b, ad, bd = _split(x)
    acc = _arm_accelerations(p.k, p.c, p.d, b, ad, bd, np.asarray(torque, dtype=float))
    return np.stack(np.broadcast_arrays(*acc), axis=-1)


def state_derivative(p: ArmParams, x: ArrayLike, torque: ArrayLike) -> NDArray:
    """First-order form x_dot = f(x) + g(x) (u + d) of (5) (Sec. 3), shape ``(..., 4)``."""
    x = np.asarray(x, dtype=float)
    acc = accelerations(p, x, torque)
    return np.concatenate(np.broadcast_arrays(x[..., 2:4], acc), axis=-1)


def energy(p: ArmParams, x: ArrayLike) -> NDArray:
    """Total energy: kinetic 1/2 q_dot^T M q_dot plus spring 1/2 c beta**2 (no gravity).

    Along solutions of (5), dE/dt = (u + d) alpha_dot - d_damp beta_dot**2.
    """
    _, b, ad, bd = _split(x)
    m11, m12, m22 = _mass_matrix_entries(p.k, b)
    return 0.5 * (m11 * ad * ad + 2.0 * m12 * ad * bd + m22 * bd * bd) + 0.5 * p.c * b * b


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
    m11, m12, m22 = _mass_matrix_entries(p.k, b)
    return (m22 - p.sigma * m12) / (m11 * m22 - m12 * m12)


def beta_margin(x: ArrayLike) -> NDArray:
    """cos(beta) - 2/3: positive exactly when beta lies in B."""
    _, b, _, _ = _split(x)
    return np.cos(b) - BETA_COS_BOUND


def in_B(x: ArrayLike) -> NDArray:
    """Whether beta lies in B = {cos beta > 2/3} (Sec. 3)."""
    return beta_margin(x) > 0.0


# -- integration: Dormand-Prince 5(4) used as a fixed-step method (tableau in funnel_env.kernels) ------
def stage_times(t: float | NDArray[np.float64], dt: float, substeps: int) -> list[Any]:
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
    8 evaluations, are within 6e-9). :func:`funnel_env.backends.dopri5_step_batch` is the same scheme for a batch.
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
        a, b, ad, bd = _substep(k, c, dd, a, b, ad, bd, q1, q2, q3, q4, q5, q6, h)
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

    :func:`funnel_env.backends.dopri5_step_batch` is the functional form; the vector environment keeps one of these and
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
    """The backend's name in :data:`funnel_env.backends.BACKENDS`."""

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
