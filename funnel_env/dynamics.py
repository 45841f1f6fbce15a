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
    the four stages of (5) are written out. :func:`rk4_step_batch` is the same scheme for a batch, with
    the operations rearranged for numpy; the two agree to rounding (about 1e-15).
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


_ONE = np.array(1.0)
_C79 = np.array(7.0 / 9.0)
_NHALF = np.array(-0.5)
_NTH = np.array(-1.0 / 3.0)
_FTH = np.array(5.0 / 3.0)
_SQRT_COS_LIMIT = 1.2
"""Below this |beta| the batched integrator takes cos(beta) = sqrt(1 - sin(beta)**2) (cos > 0.36 there)."""
_EXACT_COS_BELOW_N = 512
"""Batches smaller than this call np.cos (fewer numpy calls); larger ones use the square root (faster)."""


class _Workspace:
    """Preallocated buffers of :func:`rk4_step_batch` for ``n`` arms, with their row views made once.

    Every numpy call of the step then writes into a buffer (``out=``) and no view is created per step.
    """

    def __init__(self, n: int) -> None:
        self.n = n
        X = self.X = np.empty((6, n))  # a, b, ad, bd, then the first stage's (add, bdd)
        S = self.S = np.empty((3, 5, n))  # stages 2-4: b, ad, bd, add, bdd
        self.tmp3 = np.empty((3, n))
        self.tmp4 = np.empty((4, n))
        self.sb, self.s2, self.cb, self.g, self.hs, self.T, self.A = np.empty((7, n))
        self.CD = np.empty((2, n))  # -c, -d
        self.PCD = np.empty((2, n))
        self.PCD0, self.PCD1 = self.PCD
        FF = np.empty((2, n))  # F1, F2
        MM = np.empty((3, n))  # 1/3, -m12, m22
        MM[0] = 1.0 / 3.0
        PP = np.empty((4, n))
        self.F1, self.F2, self.MM1, self.MM2 = FF[0], FF[1], MM[1], MM[2]
        self.prods = (MM[0:2], FF, PP[0:2], MM[1:3], PP[2:4], PP[0::2], PP[1::2])
        # per stage: b, ad, bd, the (b, bd) rows, then add, bdd and both as a (2, n) block
        self.stages = [(X[1], X[2], X[3], X[1:4:2], X[4], X[5], X[4:6])] + [
            (S[s, 0], S[s, 1], S[s, 2], S[s, 0:3:2], S[s, 3], S[s, 4], S[s, 3:5]) for s in range(3)
        ]
        # stage updates: derivative rows of (b, ad, bd) of the previous stage, target rows of the next
        self.updates = [(X[3:6], S[0, 0:3]), (S[0, 2:5], S[1, 0:3]), (S[1, 2:5], S[2, 0:3])]
        self.X13, self.X03, self.X25 = X[1:4], X[0:4], X[2:6]
        self.K2, self.K3, self.K4 = S[0, 1:5], S[1, 1:5], S[2, 1:5]


_WORKSPACES: dict[int, _Workspace] = {}


def _workspace(n: int) -> _Workspace:
    ws = _WORKSPACES.get(n)
    if ws is None:
        if len(_WORKSPACES) > 8:
            _WORKSPACES.clear()
        ws = _WORKSPACES[n] = _Workspace(n)
    return ws


def _acc_into(ws: _Workspace, stage: tuple, q: NDArray, consts: tuple, exact: bool) -> None:
    """(alpha_ddot, beta_ddot) of eq. (5) at one Runge-Kutta stage, written into the stage's rows.

    The same formulas as :func:`accelerations`, arranged for few numpy calls: with ``sb = sin b``,
    ``g = 36 / (k (16 - 9 cos**2 b)) = (4/k) / (7/9 + sb**2)``, ``F1 = k/2 sb bd (2 ad + bd) + q``,
    ``F2 = -c b - d bd - k/2 sb ad**2`` and ``m12 = 1/3 + cos(b)/2``, ``m22 = 5/3 + cos b``:
    ``alpha_ddot = g (F1/3 - m12 F2)``, ``beta_ddot = g (m22 F2 - m12 F1)``.
    """
    mul, add, sub = np.multiply, np.add, np.subtract
    b, ad, bd, b_bd, add_out, bdd_out, out = stage
    hk, g4, CD = consts
    sb, s2, cb, g, hs, T, A, F1, F2 = ws.sb, ws.s2, ws.cb, ws.g, ws.hs, ws.T, ws.A, ws.F1, ws.F2
    np.sin(b, sb)
    mul(sb, sb, s2)
    if exact:
        np.cos(b, cb)
    else:
        sub(_ONE, s2, cb)
        np.sqrt(cb, cb)
        np.absolute(b, T)
        if T.max() > _SQRT_COS_LIMIT:  # cos(b) may be negative (or b is not finite): take it exactly
            np.cos(b, cb)
    add(s2, _C79, g)
    np.divide(g4, g, g)
    mul(hk, sb, hs)
    add(ad, bd, T)
    add(T, ad, T)
    mul(T, bd, T)
    mul(T, hs, T)
    add(T, q, F1)
    mul(ad, ad, A)
    mul(A, hs, A)
    PCD, PCD0, PCD1 = ws.PCD, ws.PCD0, ws.PCD1
    mul(CD, b_bd, PCD)  # -c b, -d bd
    add(PCD0, PCD1, F2)
    sub(F2, A, F2)
    mul(cb, _NHALF, ws.MM1)
    add(ws.MM1, _NTH, ws.MM1)
    add(cb, _FTH, ws.MM2)
    MM01, FF, PP01, MM12, PP23, PPe, PPo = ws.prods
    mul(MM01, FF, PP01)  # F1/3, -m12 F2
    mul(MM12, FF, PP23)  # -m12 F1, m22 F2
    add(PPe, PPo, out)
    mul(add_out, g, add_out)
    mul(bdd_out, g, bdd_out)


def rk4_step_batch(
    k: NDArray | float,
    c: NDArray | float,
    d: NDArray | float,
    x: NDArray,
    u: NDArray,
    disturbance: Callable[[NDArray], NDArray] | NDArray,
    t: NDArray,
    dt: float,
    substeps: int,
) -> NDArray:
    """Advance ``N`` arms by ``dt``: the batched twin of :func:`rk4_step`.

    The same classical Runge-Kutta scheme (``substeps`` steps, torque held) as :func:`rk4_step`, with
    the accelerations of eq. (5) arranged for few numpy calls on preallocated buffers; the operations are
    reordered, so the two agree to rounding (about 1e-15), not bit for bit.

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
        disturbance torques already evaluated at the stage times, shape ``(1 + 2 substeps, N)``: row 0 at
        ``t``, rows ``1 + 2 i`` and ``2 + 2 i`` at ``t + i h + h/2`` and ``t + i h + h`` (``h = dt/substeps``).
    t : ndarray, shape (N,)
        Start time of each arm's step (only used when ``disturbance`` is callable).
    dt : float
        Control period.
    substeps : int
        Runge-Kutta steps per control period.

    Returns
    -------
    ndarray, shape (N, 4)
        The states at ``t + dt`` (the transpose of a C-contiguous ``(4, N)`` array).
    """
    x = np.asarray(x, dtype=float)
    n = x.shape[0]
    u = np.asarray(u, dtype=float)
    h = dt / substeps
    hh = 0.5 * h
    if callable(disturbance):
        t = np.broadcast_to(np.asarray(t, dtype=float), (n,))
        Q = np.empty((1 + 2 * substeps, n))
        Q[0] = disturbance(t)
        for i in range(substeps):
            t0 = t + i * h
            Q[1 + 2 * i] = disturbance(t0 + hh)
            Q[2 + 2 * i] = disturbance(t0 + h)
    else:
        Q = np.array(disturbance, dtype=float)
        if Q.shape != (1 + 2 * substeps, n):
            raise ValueError(f"disturbance array must have shape {(1 + 2 * substeps, n)}, got {Q.shape}")
    np.add(Q, u, Q)
    ws = _workspace(n)
    X03, X13, X25, tmp3, tmp4 = ws.X03, ws.X13, ws.X25, ws.tmp3, ws.tmp4
    X03[...] = x.T
    k = np.asarray(k, dtype=float)
    CD = ws.CD
    np.negative(c, out=CD[0])
    np.negative(d, out=CD[1])
    consts = (0.5 * k, 4.0 / k, CD)
    exact = n < _EXACT_COS_BELOW_N
    coef = (np.array(hh), np.array(hh), np.array(h))
    ch6 = np.array(h / 6.0)
    mul, add = np.multiply, np.add
    st, up = ws.stages, ws.updates
    for i in range(substeps):
        qs = (Q[2 * i], Q[1 + 2 * i], Q[1 + 2 * i], Q[2 + 2 * i])
        _acc_into(ws, st[0], qs[0], consts, exact)
        for s in range(3):
            deriv, target = up[s]
            mul(deriv, coef[s], tmp3)
            add(X13, tmp3, target)
            _acc_into(ws, st[s + 1], qs[s + 1], consts, exact)
        add(ws.K2, ws.K3, tmp4)
        add(tmp4, tmp4, tmp4)
        add(tmp4, X25, tmp4)
        add(tmp4, ws.K4, tmp4)
        mul(tmp4, ch6, tmp4)
        add(X03, tmp4, X03)
    return X03.copy().T
