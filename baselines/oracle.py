"""The oracle: the best torque sequence for one episode, computed with perfect knowledge of it.

For one episode (scenario, seed, control period ``dt``, horizon) the oracle solves the whole-horizon
optimal-control problem

.. math::

    \\min_{u_0..u_{N-1}} \\; \\frac{1}{N}\\sum_{k=1}^{N} (y_k - y_{ref,k})^2
        + \\varepsilon \\frac{1}{N}\\sum_{k=0}^{N-1} (u_k/u_{max})^2

subject to ``x_{k+1} = F(x_k, u_k)`` (the env's own Dormand-Prince step of eq. (5) with the
torque held over ``dt`` and the episode's true disturbance at the integrator's stage times,
:mod:`baselines.symbolic`), ``x_0`` the env's start state, ``|u_k| <= u_max``, the output funnel
``phi0(t_k) |y_k - y_ref,k| <= 1 - funnel_margin`` and ``cos beta_k - 2/3 >= beta_margin`` at every
control sample ``k = 1..N``. The objective is the benchmark's tracking metric (the square of the RMS
error over the control samples, :func:`funnel_env.metrics.summarize`) plus the effort regulariser
``effort_weight = 1e-8`` (below 0.2 % of the objective at the optimum on every shipped episode), which
only makes the problem well conditioned. It is solved by IPOPT through CasADi (multiple shooting: the
states are variables and the step equations constraints), starting from the trajectory of controller
(23) on the episode.

The oracle knows the episode: the true plant (in ``mismatch``), the true disturbance and the target
(in ``random``), drawn by the scenario from the seed exactly as ``FunnelArm-v0`` draws them. It is not
a feedback controller and cannot be realised; it is the lower bound on the tracking error that the
benchmark measures every controller against. Its torque sequence, replayed open loop through
``FunnelArm-v0`` with the same seed, reproduces the reported trajectory (tested).

CasADi is the optional ``opt`` extra (``pip install "funnel-arm[opt]"``).
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from baselines.symbolic import N_STAGE_TIMES, casadi, keep_interrupts, step_function
from funnel_env.dynamics import stage_time_grid
from funnel_env.kernels import BETA_COS_BOUND
from funnel_env.metrics import METRIC_KEYS, summarize

__all__ = ["OracleResult", "OracleProblem", "episode_data", "solve_oracle", "DEFAULT_IPOPT", "ORACLE_KEYS"]

ERROR_SCALE = 0.01
"""The objective is divided by this squared (rad**2) so that IPOPT sees numbers of order one."""

DEFAULT_IPOPT: dict[str, Any] = {"tol": 1e-10, "constr_viol_tol": 1e-10, "max_iter": 1000}
"""IPOPT options of the oracle (any IPOPT option may be added through ``ipopt``)."""

ORACLE_KEYS = (
    "scenario",
    "seed",
    "dt",
    "horizon",
    "status",
    "converged",
    "iterations",
    "solve_time",
    "max_defect",
) + METRIC_KEYS
"""The columns of ``oracle.csv`` (one row per episode): the solve, then every metric of
:func:`funnel_env.metrics.summarize` (``success`` also requires that IPOPT converged)."""


@dataclass
class OracleResult:
    """The oracle's solution of one episode.

    Attributes
    ----------
    scenario, seed, dt, horizon
        The episode.
    status : str
        IPOPT's return status (``Solve_Succeeded`` when it converged).
    converged : bool
        Whether IPOPT reported success (``Solve_Succeeded`` or ``Solved_To_Acceptable_Level``).
    iterations : int
    solve_time : float
        Wall time of the solve in s (without building the problem).
    u : ndarray, shape (N,)
        The torque sequence (N m), one per control period.
    x : ndarray, shape (N + 1, 4)
        The states at the control samples, from ``x0``.
    metrics : dict
        :func:`funnel_env.metrics.summarize` of the trajectory (``success``, ``rms_error``, ...), plus
        ``max_defect``, the largest violation of a step equation.
    """

    scenario: str
    seed: int
    dt: float
    horizon: float
    status: str
    converged: bool
    iterations: int
    solve_time: float
    u: NDArray
    x: NDArray
    metrics: dict[str, Any] = field(default_factory=dict)

    def row(self) -> dict[str, Any]:
        """The ``oracle.csv`` row (:data:`ORACLE_KEYS`)."""
        base = {
            "scenario": self.scenario,
            "seed": self.seed,
            "dt": self.dt,
            "horizon": self.horizon,
            "status": self.status,
            "converged": self.converged,
            "iterations": self.iterations,
            "solve_time": self.solve_time,
        }
        return {k: base.get(k, self.metrics.get(k)) for k in ORACLE_KEYS}


@dataclass(frozen=True)
class EpisodeData:
    """What the oracle knows of one episode (from the scenario's draw for its seed)."""

    plant: Any
    x0: tuple[float, float, float, float]
    dist: NDArray  # (N, 1 + 5 substeps): the disturbance at the integrator's stage times
    y_ref: NDArray  # (N + 1,): at t_k = k dt
    width: NDArray  # (N + 1,): 1/phi0(t_k)
    u_max: float
    dt: float
    horizon: float
    substeps: int


def _env(scenario: str, dt: float, horizon: float | None, **env_kwargs: Any) -> Any:
    from funnel_env.env import FunnelArmEnv

    kw: dict[str, Any] = {"dt": dt, **env_kwargs}
    if horizon is not None:
        kw["horizon"] = horizon
    return FunnelArmEnv(scenario, **kw)


def episode_data(env: Any, seed: int, options: dict[str, Any] | None = None) -> EpisodeData:
    """Reset ``env`` (a ``FunnelArmEnv``) with ``seed`` (and its reset ``options``) and read what the episode is.

    The reference and the funnel width are computed at ``t_k = k dt`` with the same operations as the
    env's observation; the disturbance at :func:`funnel_env.dynamics.stage_time_grid`.
    """
    env.reset(seed=int(seed), options=options)
    ep = env.episode
    n = env.n_steps
    dist = np.asarray(ep.disturbance.evaluate(stage_time_grid(n, env.dt, env.substeps)), dtype=float)
    f0 = env.scenario.funnels[0]
    t = [k * env.dt for k in range(n + 1)]
    y_ref = np.array([ep.reference.scalar(tk)[0] for tk in t])
    width = np.array([f0.a * math.exp(-f0.b * tk) + f0.c_f for tk in t])
    return EpisodeData(ep.plant, tuple(env.x0), dist, y_ref, width, env.u_max, env.dt, env.horizon, env.substeps)


class OracleProblem:
    """The oracle's NLP for ``n_steps`` control periods of ``dt`` (built once, solved for many episodes).

    The episode enters as parameters (plant constants, start state, disturbance, reference, funnel),
    so one problem serves every seed of a scenario. Expressions are CasADi SX; the solver is
    ``nlpsol("ipopt")`` with exact second derivatives.

    Parameters
    ----------
    n_steps : int
    dt : float
    substeps : int
    funnel_margin : float
        The constraint is ``phi0 |e| <= 1 - funnel_margin``, in [0, 1).
    beta_margin : float
        The constraint is ``cos beta - 2/3 >= beta_margin``, in [0, 1/3).
    effort_weight : float
        ``epsilon`` of the regulariser ``epsilon mean (u/u_max)**2``, >= 0.
    ipopt : dict, optional
        IPOPT options added to :data:`DEFAULT_IPOPT`.
    """

    def __init__(
        self,
        n_steps: int,
        dt: float,
        substeps: int,
        funnel_margin: float = 0.02,
        beta_margin: float = 1e-3,
        effort_weight: float = 1e-8,
        ipopt: dict[str, Any] | None = None,
    ) -> None:
        if not 0.0 <= funnel_margin < 1.0:
            raise ValueError(f"funnel_margin must lie in [0, 1), got {funnel_margin!r}")
        if not 0.0 <= beta_margin < 1.0 / 3.0:
            raise ValueError(f"beta_margin must lie in [0, 1/3), got {beta_margin!r}")
        if not (effort_weight >= 0.0 and math.isfinite(effort_weight)):
            raise ValueError(f"effort_weight must be a finite number >= 0, got {effort_weight!r}")
        ca = casadi()
        self.n_steps, self.dt, self.substeps = n_steps, dt, substeps
        self.funnel_margin, self.beta_margin = funnel_margin, beta_margin
        n, nd = n_steps, 1 + N_STAGE_TIMES * substeps
        F = step_function(dt, substeps)
        U = ca.SX.sym("u", n)
        X = ca.SX.sym("x", 4, n)  # x_1 .. x_N
        P_plant = ca.SX.sym("plant", 4)  # k, c, d, sigma
        P_x0 = ca.SX.sym("x0", 4)
        P_dist = ca.SX.sym("dist", nd, n)
        P_yref = ca.SX.sym("yref", n)
        P_umax = ca.SX.sym("umax")
        p3 = P_plant[:3]
        sigma = P_plant[3]
        defects, errors, cosb = [], [], []
        xk = P_x0
        for k in range(n):
            xn = F(xk, U[k], P_dist[:, k], p3)
            defects.append(X[:, k] - xn)
            xk = X[:, k]
            errors.append(xk[0] + sigma * xk[1] - P_yref[k])
            cosb.append(ca.cos(xk[1]))
        e = ca.vertcat(*errors)
        un = U / P_umax
        f = ca.sumsqr(e) / (n * ERROR_SCALE**2) + effort_weight * ca.sumsqr(un) / (n * ERROR_SCALE**2)
        self._n_def = 4 * n
        g = ca.vertcat(ca.vertcat(*defects), e, ca.vertcat(*cosb))
        w = ca.vertcat(U, ca.vec(X))
        p = ca.vertcat(P_plant, P_x0, ca.vec(P_dist), P_yref, P_umax)
        opts = {**DEFAULT_IPOPT, "print_level": 0, "sb": "yes", **(ipopt or {})}
        self.solver = ca.nlpsol(
            "oracle", "ipopt", {"x": w, "f": f, "g": g, "p": p}, {"ipopt": opts, "print_time": False}
        )
        self._F = F

    def solve(self, data: EpisodeData, u_init: NDArray | None = None, x_init: NDArray | None = None) -> dict[str, Any]:
        """Solve for one episode; ``u_init`` (N,), ``x_init`` (N + 1, 4) are the initial guess."""
        n = self.n_steps
        pl = data.plant
        u0 = np.zeros(n) if u_init is None else np.clip(np.asarray(u_init, float), -data.u_max, data.u_max)
        if x_init is None:
            x_init = self.rollout(data, u0)
        w0 = np.concatenate([u0, np.asarray(x_init, float)[1:].T.ravel(order="F")])
        p = np.concatenate(
            [[pl.k, pl.c, pl.d, pl.sigma], data.x0, data.dist.T.ravel(order="F"), data.y_ref[1:], [data.u_max]]
        )
        lim = (1.0 - self.funnel_margin) * data.width[1:]
        lbg = np.concatenate([np.zeros(self._n_def), -lim, np.full(n, BETA_COS_BOUND + self.beta_margin)])
        ubg = np.concatenate([np.zeros(self._n_def), lim, np.full(n, np.inf)])
        lbx = np.concatenate([np.full(n, -data.u_max), np.full(4 * n, -np.inf)])
        ubx = np.concatenate([np.full(n, data.u_max), np.full(4 * n, np.inf)])
        t0 = time.perf_counter()
        with keep_interrupts():  # a Ctrl-C inside IPOPT stops the solve's caller (CasADi would swallow it)
            sol = self.solver(x0=w0, p=p, lbg=lbg, ubg=ubg, lbx=lbx, ubx=ubx)
        seconds = time.perf_counter() - t0
        stats = self.solver.stats()
        w = np.asarray(sol["x"]).ravel()
        u = w[:n]
        x = np.vstack([np.asarray(data.x0, float)[None, :], w[n:].reshape(n, 4)])
        defect = float(np.max(np.abs(np.asarray(sol["g"]).ravel()[: self._n_def]))) if n else 0.0
        return {
            "u": u,
            "x": x,
            "status": str(stats.get("return_status", "unknown")),
            "converged": bool(stats.get("success", False)),
            "iterations": int(stats.get("iter_count", -1)),
            "solve_time": seconds,
            "max_defect": defect,
        }

    def rollout(self, data: EpisodeData, u: NDArray) -> NDArray:
        """The states (N + 1, 4) that the torques ``u`` produce (the symbolic step evaluated numerically)."""
        pl = data.plant
        p3 = [pl.k, pl.c, pl.d]
        xs = [np.asarray(data.x0, float)]
        for k in range(self.n_steps):
            xs.append(np.asarray(self._F(xs[-1], float(u[k]), data.dist[k], p3)).ravel())
        return np.vstack(xs)


@functools.lru_cache(maxsize=4)
def _problem(
    n_steps: int,
    dt: float,
    substeps: int,
    funnel_margin: float,
    beta_margin: float,
    effort_weight: float,
    ipopt: tuple[tuple[str, Any], ...],
) -> OracleProblem:
    return OracleProblem(n_steps, dt, substeps, funnel_margin, beta_margin, effort_weight, dict(ipopt))


def _initial_guess(env: Any, seed: int, options: dict[str, Any] | None = None) -> tuple[NDArray, NDArray]:
    """Controller (23)'s torques and states on the episode (the starting point of IPOPT)."""
    from baselines.policies import FunnelLinPolicy

    obs, _ = env.reset(seed=int(seed), options=options)
    pi = FunnelLinPolicy(env.task)
    us, xs = [], [env.state]
    for _ in range(env.n_steps):
        u = float(np.clip(pi.act(obs)[0], -env.u_max, env.u_max))
        obs, _, term, _, _ = env.step(np.array([u]))
        us.append(u)
        xs.append(env.state)
        if term or not np.all(np.isfinite(env.state)):
            break
    n = env.n_steps
    if len(us) < n:  # (23) left B: hold the last state and no torque after it
        us += [0.0] * (n - len(us))
        xs += [xs[-1]] * (n + 1 - len(xs))
    return np.array(us), np.vstack(xs)


def trajectory_metrics(data: EpisodeData, u: NDArray, x: NDArray) -> dict[str, Any]:
    """:func:`funnel_env.metrics.summarize` of the trajectory ``x`` (N + 1, 4) under ``u`` (N,)."""
    n = len(u)
    e = x[1:, 0] + data.plant.sigma * x[1:, 1] - data.y_ref[1:]
    t = np.arange(1, n + 1) * data.dt
    ratio = np.abs(e) / data.width[1:]
    margin = np.cos(x[1:, 1]) - BETA_COS_BOUND
    return summarize(t, e, ratio, margin, u, data.dt, data.horizon)


def solve_oracle(
    scenario: str,
    seed: int,
    dt: float = 0.01,
    horizon: float | None = None,
    *,
    funnel_margin: float = 0.02,
    beta_margin: float = 1e-3,
    effort_weight: float = 1e-8,
    ipopt: dict[str, Any] | None = None,
    plant_factors: Any = None,
    **env_kwargs: Any,
) -> OracleResult:
    """Solve the oracle's problem for the episode of ``scenario`` with ``seed``.

    Parameters
    ----------
    scenario : str
        A scenario name (:data:`funnel_env.scenarios.SCENARIOS`).
    seed : int
        The episode's seed (as in ``env.reset(seed=seed)``).
    dt : float
        Control period in s.
    horizon : float, optional
        The scenario's by default.
    funnel_margin, beta_margin, effort_weight, ipopt
        See :class:`OracleProblem`.
    plant_factors : sequence of 3 floats, optional
        The episode's plant ``m, c, d = plant_factors x nominal`` instead of the drawn one (a plant of the
        scenario's published set: the env's reset option ``plant_factors``); the rest of the episode is
        drawn from ``seed`` as without it.
    **env_kwargs
        Further ``FunnelArm-v0`` arguments (``u_max``, ``substeps``, ``x0``).

    Returns
    -------
    OracleResult
        Its metrics are computed from the solver's states; ``success`` also requires that IPOPT
        converged.
    """
    env = _env(scenario, dt, horizon, **env_kwargs)
    options = None if plant_factors is None else {"plant_factors": plant_factors}
    data = episode_data(env, seed, options)
    prob = _problem(
        env.n_steps,
        env.dt,
        env.substeps,
        float(funnel_margin),
        float(beta_margin),
        float(effort_weight),
        tuple(sorted((ipopt or {}).items())),
    )
    u0, x0 = _initial_guess(env, seed, options)
    out = prob.solve(data, u0, x0)
    metrics = trajectory_metrics(data, out["u"], out["x"])
    metrics["success"] = bool(metrics["success"] and out["converged"])
    metrics["max_defect"] = out["max_defect"]
    return OracleResult(
        scenario,
        int(seed),
        env.dt,
        env.horizon,
        out["status"],
        out["converged"],
        out["iterations"],
        out["solve_time"],
        out["u"],
        out["x"],
        metrics,
    )
