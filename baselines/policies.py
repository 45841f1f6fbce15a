"""The scripted policies: funnel controllers (23) and (24) of Berger & Lanza (2021) and two comparisons.

=================  ==================  ===============================================================
name               class               law
=================  ==================  ===============================================================
``funnel-lin``     FunnelLinPolicy     (23): derivatives of y_new from the linearisation (22)
``funnel-hg``      FunnelHGPolicy      (24): derivatives of y_new from the high-gain observer
``funnel-naive``   FunnelNaivePolicy   Berger, Le & Reis (2018), relative degree 2, on y itself
``lqr``            LQRPolicy           LQR on the linearisation of (5) at 0, reference feed-forward
=================  ==================  ===============================================================

All use the nominal model published by the task, never the episode's plant, and read the plant only
through the observation. The funnel policies saturate their gains at a violation (see
:mod:`baselines.funnel`) and report it in :attr:`~baselines.base.Policy.diagnostics`.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import solve_continuous_are

from baselines.base import Policy
from baselines.funnel import (
    GAIN_CAP,
    PAPER_OBSERVER_GAINS,
    ScaledNewReference,
    funnel_law,
    naive_law,
    observer_discretization,
)
from funnel_env.env import OBS_INDEX, TaskSpec
from funnel_env.kernels import arm_accelerations, array_twin
from funnel_env.normal_form import linearization
from funnel_env.params import ArmParams

__all__ = ["FunnelLinPolicy", "FunnelHGPolicy", "FunnelNaivePolicy", "LQRPolicy", "linear_model"]

_X = slice(OBS_INDEX["alpha"], OBS_INDEX["beta_dot"] + 1)
_T = OBS_INDEX["t"]
_Y0 = OBS_INDEX["ref_y0"]
_YF = OBS_INDEX["ref_yf"]


def _check_cap(gain_cap: float) -> float:
    g = float(gain_cap)
    if not (1.0 < g < math.inf):
        raise ValueError(f"gain_cap must be a finite number > 1, got {gain_cap!r}")
    return g


class _FunnelNewOutput(Policy):
    """Shared part of (23) and (24): new output Psi (22), new reference (18)-(19), funnels, law (21)."""

    e1_funnel_scale = 1.0  # the width of the e1 funnel times this (FunnelLinPolicy's parameter)

    def __init__(self, task: TaskSpec, gain_cap: float = GAIN_CAP) -> None:
        self.gain_cap = _check_cap(gain_cap)
        self.lin = linearization(self.check_task(task).params)
        self.newref = ScaledNewReference.from_linearization(task.scenario.reference, self.lin)
        super().__init__(task)

    def _allocate(self, n_envs: int) -> None:
        self._y0 = np.zeros(n_envs)
        self._yf = np.zeros(n_envs)

    def _start_episodes(self, idx: NDArray[np.intp], obs: NDArray) -> None:
        for i in idx:
            ref = self.task.reference_from_obs(obs[i])
            self._y0[i], self._yf[i] = ref.y0, ref.yf

    def _derivatives(self, obs: NDArray, psi: NDArray) -> tuple[NDArray, NDArray]:
        """(y_new^[1], y_new^[2]) for each sub-environment."""
        raise NotImplementedError

    def _torque(self, obs: NDArray) -> NDArray:
        t = obs[:, _T]
        x = obs[:, _X]
        psi = self.lin.psi(x)  # y_new = Psi(x), (22)
        y1, y2 = self._derivatives(obs, psi)
        yb, yb1, yb2 = self.newref.derivatives(t, self._y0, self._yf)  # (18)-(19) in closed form
        f0, f1, f2 = self.task.funnels
        phi0, phi0_dot, _ = f0.derivatives(t)
        phi1 = f1.phi(t) if self.e1_funnel_scale == 1.0 else f1.phi(t) / self.e1_funnel_scale
        u, diag = funnel_law(psi - yb, y1 - yb1, y2 - yb2, (phi0, phi1, f2.phi(t)), phi0_dot, self.gain_cap)
        diag["u"] = u
        self.diagnostics = diag
        return u


class FunnelLinPolicy(_FunnelNewOutput):
    """Controller (23): the funnel law on the new output with derivatives from the linearisation (22).

    ``y_new = Psi(x)``, ``y_new^[1] = lam2 (Psi + p2 y)``, ``y_new^[2] = lam2^2 (Psi + p2 y) + lam2 p2 y_dot``,
    ``e0 = Psi - ybar_ref`` and the law of :func:`baselines.funnel.funnel_law`. Memoryless apart from
    the episode's reference (rebuilt from ``ref_y0``, ``ref_yf`` of the first observation).

    Parameters
    ----------
    task : TaskSpec
    gain_cap : float
        Cap of the funnel gains (:data:`baselines.funnel.GAIN_CAP`), finite and > 1.
    e1_funnel_scale : float
        The width of the e1 funnel (``1 / phi1``) times this, in (0, 1]; default 1 (the paper's). 1/4 is the
        robust filter's backup ``funnel-lin-tight`` (:data:`baselines.safety.filters.BACKUPS`).
    """

    name = "funnel-lin"

    def __init__(self, task: TaskSpec, gain_cap: float = GAIN_CAP, e1_funnel_scale: float = 1.0) -> None:
        s = float(e1_funnel_scale) if isinstance(e1_funnel_scale, (int, float, np.floating)) else math.nan
        if not 0.0 < s <= 1.0:
            raise ValueError(f"e1_funnel_scale must be a finite number in (0, 1], got {e1_funnel_scale!r}")
        self.e1_funnel_scale = s
        super().__init__(task, gain_cap)

    def _derivatives(self, obs: NDArray, psi: NDArray) -> tuple[NDArray, NDArray]:
        _, y1, y2 = self.lin.psi_derivatives(obs[:, _X])
        return y1, y2


class FunnelHGPolicy(_FunnelNewOutput):
    """Controller (24): the funnel law with y_new^[1] = zeta2, y_new^[2] = zeta3 from a high-gain observer.

    The observer ``zeta' = A zeta + L Psi(x)`` (:func:`baselines.funnel.observer_matrix`, gains
    ``l = (1e2, 1e5, 1e6)``) is driven by ``Psi(x)`` sampled at each control step and held over the step
    (zero-order hold); it is advanced *exactly* over each step, ``zeta_k = Ad zeta_{k-1} + Bd Psi_{k-1}``
    with ``(Ad, Bd)`` from the matrix exponential (:func:`baselines.funnel.observer_discretization`), and
    the step length is the time difference of consecutive observations. At an episode start
    ``zeta(0) = (Psi(x0), 0, 0)`` (the paper leaves zeta(0) open).

    Parameters
    ----------
    task : TaskSpec
    gain_cap : float
        Cap of the funnel gains.
    observer_gains : tuple of float
        (l1, l2, l3).
    """

    name = "funnel-hg"

    def __init__(
        self,
        task: TaskSpec,
        gain_cap: float = GAIN_CAP,
        observer_gains: tuple[float, float, float] = PAPER_OBSERVER_GAINS,
    ) -> None:
        if len(observer_gains) != 3 or not all(float(g) > 0.0 for g in observer_gains):
            raise ValueError(f"observer_gains must be three numbers > 0, got {observer_gains!r}")
        l1, l2, l3 = (float(g) for g in observer_gains)
        self.observer_gains = (l1, l2, l3)
        self._disc: dict[float, tuple[NDArray, NDArray]] = {}
        super().__init__(task, gain_cap)

    def _allocate(self, n_envs: int) -> None:
        super()._allocate(n_envs)
        self.zeta = np.zeros((n_envs, 3))
        self._psi_prev = np.zeros(n_envs)

    def _start_episodes(self, idx: NDArray[np.intp], obs: NDArray) -> None:
        super()._start_episodes(idx, obs)
        psi0 = self.lin.psi(obs[idx][:, _X])
        self.zeta[idx] = 0.0
        self.zeta[idx, 0] = psi0  # zeta(0) = (Psi(x0), 0, 0)
        self._psi_prev[idx] = psi0
        self._t_prev[idx] = obs[idx, _T]  # no observer step at the first observation

    def discretization(self, h: float) -> tuple[NDArray, NDArray]:
        """(Ad, Bd) of the observer over a step of length ``h`` (cached)."""
        key = round(float(h), 12)
        if key not in self._disc:
            self._disc[key] = observer_discretization(key, self.observer_gains)
        return self._disc[key]

    def _derivatives(self, obs: NDArray, psi: NDArray) -> tuple[NDArray, NDArray]:
        h = obs[:, _T] - self._t_prev
        keys = np.round(h, 12)
        for key in np.unique(keys):
            sel = keys == key
            Ad, Bd = self.discretization(float(key))
            self.zeta[sel] = self.zeta[sel] @ Ad.T + self._psi_prev[sel, None] * Bd
        self._psi_prev = psi.copy()
        return self.zeta[:, 1].copy(), self.zeta[:, 2].copy()

    def _torque(self, obs: NDArray) -> NDArray:
        u = super()._torque(obs)
        self.diagnostics["zeta"] = self.zeta.copy()
        return u


class FunnelNaivePolicy(Policy):
    """The relative-degree-2 funnel controller of Berger, Le & Reis (2018) applied to the original output y.

    ``e0 = y - y_ref``, ``e1 = e0' + k0 e0``, ``u = + k1 e1`` (sign from Gamma < 0 on B), funnels phi0 and
    phi1 of the task. It ignores the unstable internal dynamics: keeping ``y`` close to ``y_ref`` is what
    makes ``beta`` run away (README, section "baselines"). Gains saturate as in the funnel policies.
    """

    name = "funnel-naive"

    def __init__(self, task: TaskSpec, gain_cap: float = GAIN_CAP) -> None:
        self.gain_cap = _check_cap(gain_cap)
        super().__init__(task)

    def _torque(self, obs: NDArray) -> NDArray:
        t = obs[:, _T]
        f0, f1, _ = self.task.funnels
        phi0, phi0_dot, _ = f0.derivatives(t)
        e = obs[:, OBS_INDEX["error"]]
        ed = obs[:, OBS_INDEX["error_dot"]]
        u, diag = naive_law(e, ed, phi0, phi0_dot, f1.phi(t), self.gain_cap)
        diag["u"] = u
        self.diagnostics = diag
        return u


def linear_model(p: ArmParams) -> tuple[NDArray, NDArray, NDArray]:
    """(A, B, C) of the linearisation of (5), (6) at x = 0, u = 0.

    The Jacobians of the model's kernel :func:`~funnel_env.kernels.arm_accelerations` (eq. (5)) by the
    complex step ``Im f(x + i h e_j) / h`` (exact to rounding for this analytic function), and
    ``y = alpha + sigma beta``. For the paper's arm ``M(0) = k [[8/3, 5/6], [5/6, 1/3]]`` and
    ``A[2:, 1:4:2] = M(0)^{-1} [[0, 0], [-c, -d]]``.
    """
    acc = array_twin(arm_accelerations)  # numpy's sin and cos, which take complex arguments
    h = 1e-30
    A = np.zeros((4, 4))
    A[0, 2] = A[1, 3] = 1.0
    for j, (b, ad, bd) in ((1, (1j * h, 0.0, 0.0)), (2, (0.0, 1j * h, 0.0)), (3, (0.0, 0.0, 1j * h))):
        A[2:, j] = np.imag(acc(p.k, p.c, p.d, np.complex128(b), np.complex128(ad), np.complex128(bd), 0.0)) / h
    B = np.zeros((4, 1))
    B[2:, 0] = np.imag(acc(p.k, p.c, p.d, np.complex128(0.0), np.complex128(0.0), np.complex128(0.0), 1j * h)) / h
    C = np.array([[1.0, p.sigma, 0.0, 0.0]])
    return A, B, C


class LQRPolicy(Policy):
    """LQR state feedback on the linearisation of (5) at 0, tracking ``x_ref = (y_ref, 0, y_ref', 0)``.

    ``u = -K (x - x_ref)`` with ``K`` from the continuous algebraic Riccati equation for
    ``Q = q_y C^T C + diag(q_x)``, ``R = r`` (scipy.linalg.solve_continuous_are). The reference state is the
    quasi-static one (passive link straight, beta = 0), the natural feed-forward for a practitioner who
    treats the arm as rigid. Default weights ``q_y = 1e7, q_x = 0, r = 1``: tuned on the paper scenario at
    dt = 0.01 over q_y in {1, 10, ..., 1e10} and velocity weights in {0, 0.1, 1, 10}; the max funnel ratio
    falls as q_y grows, and 1e7 is the largest q_y whose torque stays below u_max = 5 N m (max |u| 1.59).

    Parameters
    ----------
    task : TaskSpec
    q_y : float
        Weight of the output error (y - y_ref)^2, > 0.
    q_x : tuple of 4 floats
        Extra diagonal weights on (alpha, beta, alpha', beta') errors, >= 0.
    r : float
        Weight of u^2, > 0.
    """

    name = "lqr"

    def __init__(
        self,
        task: TaskSpec,
        q_y: float = 1.0e7,
        q_x: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0),
        r: float = 1.0,
    ) -> None:
        if not float(q_y) > 0.0:
            raise ValueError(f"q_y must be > 0, got {q_y!r}")
        if not float(r) > 0.0:
            raise ValueError(f"r must be > 0, got {r!r}")
        if len(q_x) != 4 or not all(float(q) >= 0.0 for q in q_x):
            raise ValueError(f"q_x must be four numbers >= 0, got {q_x!r}")
        A, B, C = linear_model(self.check_task(task).params)
        Q = float(q_y) * C.T @ C + np.diag([float(q) for q in q_x])
        R = np.array([[float(r)]])
        P = solve_continuous_are(A, B, Q, R)
        self.K = np.linalg.solve(R, B.T @ P)[0]
        super().__init__(task)

    def _torque(self, obs: NDArray) -> NDArray:
        x = obs[:, _X]
        xr = np.zeros_like(x)
        xr[:, 0] = obs[:, OBS_INDEX["y_ref"]]
        xr[:, 2] = obs[:, OBS_INDEX["y_ref_dot"]]
        u = -(x - xr) @ self.K
        self.diagnostics = {"u": u, "error": obs[:, OBS_INDEX["error"]]}
        return u
