"""A receding-horizon nonlinear MPC on the published nominal model (``make_policy("mpc", task)``).

At every control step the policy solves, for the measured state ``x`` and the time ``t``,

.. math::

    \\min_{u_0..u_{N-1},\\,s} \\sum_{j=1}^{N} w_{track} \\Big(\\frac{y_j - y_{ref}(t + j dt)}{0.01}\\Big)^2
      + w_{effort} \\sum_{j=0}^{N-1} (u_j/u_{max})^2
      + w_{terminal} \\Big(\\frac{\\Psi(x_N) - \\bar y_{ref}(t + N dt)}{0.01}\\Big)^2
      + \\rho \\sum_j (s^{\\phi}_j + s^{B}_j)

subject to the nominal model's step ``x_{j+1} = F(x_j, u_j + \\hat d)`` (the env's own Dormand-Prince
step of eq. (5), :mod:`baselines.symbolic`, with the task's nominal plant), ``|u_j| <= u_max`` and the
soft constraints ``phi0 |y_j - y_ref| <= 1 - funnel_margin + s^phi_j``,
``cos beta_j - 2/3 >= beta_margin - s^B_j``, ``s >= 0``. It applies ``u_0`` (zero-order hold) and
solves again at the next step. It knows only what the task publishes (nominal model, funnels,
``u_max``, ``dt``, the reference timing; the target from the observation) and the measured state.

Why the terminal cost
    The internal dynamics are unstable (lam2 = 5.27 1/s for the paper's arm, time constant 0.19 s).
    Over a short horizon a tracking cost cannot see the unstable mode growing, and the closed loop
    drives it away (a 0.4 s horizon without a terminal ingredient loses the paper episode). The
    paper's new output Psi(x) (22) is that mode up to the output, and its bounded reference ybar_ref
    (18)-(19) is the only value of it from which the reference can be followed for ever; the terminal
    cost pulls the predicted Psi(x_N) onto ybar_ref(t + N dt) and so keeps the unstable mode on the
    trajectory that stays bounded.

Offset-free prediction (``estimator=``)
    ``"adaptive"`` (the real-time solver's default): an extended Kalman filter on the plant's parameters
    ``k = l^2 m``, ``c``, ``d`` (eq. (5)) and a torque disturbance, updated at every control step from the
    measured state change (:func:`adaptive_estimator`). The parameters start at the nominal ones and stay
    in the box that the task publishes (``task.uncertainty``); the prediction uses the estimated plant and
    holds the estimated disturbance constant over the horizon. ``"disturbance"`` (the IPOPT solver's
    only one): the nominal plant, and ``d_hat`` the constant torque that, added to the last input,
    best explains the measured state change (least squares on the linearisation of the step in ``u``).
    With ``offset_free=False`` neither: the nominal plant and ``d = 0``.

Solvers (``solver=``)
    ``"rti"`` (default): Gauss-Newton SQP real-time iterations on HPIPM (:mod:`baselines.mpc_rt`), on a
    prediction grid fixed in time (``interval``, default 20 ms, the funnel MPC's 10 ms, whatever the
    control period ``dt``). It solves at the first control step at least ``period`` (default: ``interval``)
    after its last solve and applies the plan's torque of the current interval in between, so at ``dt`` =
    10 ms it solves every second step (``period=0``: at every step); the disturbance estimate is made every
    control step. Each
    solve takes ``iterations`` (default 1) SQP iterations from the previous plan shifted by the time since
    it; an episode's first solve iterates to convergence (at most :data:`COLD_ITERATIONS`). One stage's
    functions are generated as C by CasADi, compiled once per machine and cached on disk
    (:func:`baselines.mpc_rt.compiled`). ``"ipopt"``: IPOPT on the whole NLP to convergence at every step,
    on the grid of the control period (the reference; each solve starts from the previous solution and its
    multipliers shifted by one step).

Infeasibility and failures
    The funnel and B are soft constraints with an exact (L1) penalty ``rho``, so the problem is always
    feasible: when the funnel cannot be kept, the solver returns the plan that violates it least
    (weighted by ``rho``). (The real-time solver first solves each QP with the slacks at 0, and the QP
    with the slacks only when that one is infeasible: the same solution while the funnel can be kept.)
    If the solver nevertheless fails (an error, a non-finite point, its iteration limit), the step falls
    back to the previous plan shifted by one step (its next torque), or to 0 when there is none; the
    step's outcome is in :attr:`diagnostics` (``fallback``, ``status``) and the counts in
    :attr:`fallbacks` and :attr:`solves`. ``predict`` never raises on a solver failure.

CasADi (IPOPT, HPIPM) is the optional ``opt`` extra.
"""

from __future__ import annotations

import math
import re
from typing import Any

import numpy as np
from numpy.typing import NDArray

from baselines.base import Policy
from baselines.funnel import ScaledNewReference
from baselines.mpc_rt import DAMPING, NQ, NQN, RealTimeQP
from baselines.symbolic import N_STAGE_TIMES, casadi, keep_interrupts, step_function
from funnel_env.env import OBS_INDEX, TaskSpec
from funnel_env.kernels import BETA_COS_BOUND
from funnel_env.normal_form import linearization

__all__ = [
    "MPCPolicy",
    "FunnelMPCPolicy",
    "MPC_IPOPT",
    "MPC_WARM_IPOPT",
    "DEFAULT_HORIZON",
    "DEFAULT_INTERVAL",
    "FUNNEL_INTERVAL",
    "SOLVERS",
    "ESTIMATORS",
    "adaptive_estimator",
    "adaptive_prior",
]

_X = slice(OBS_INDEX["alpha"], OBS_INDEX["beta_dot"] + 1)
_T = OBS_INDEX["t"]

DEFAULT_HORIZON = 0.4
"""Default prediction horizon in s (rounded to a multiple of the control period)."""

DEFAULT_INTERVAL = 0.02
"""The real-time MPC's prediction interval and sampling period in s, whatever the control period: 20 intervals
of 20 ms over the 0.4 s horizon (40 of 10 ms track 1 % closer to the oracle at two to four times the CPU time)."""

FUNNEL_INTERVAL = 0.01
"""The funnel MPC's prediction interval in s: its cost is a sum over the stages, and on a 20 ms grid it tracks
about 20 % worse."""

ESTIMATORS = {
    "adaptive": "an extended Kalman filter on k, c, d (in the published box) and a torque disturbance",
    "disturbance": "the nominal plant and the constant torque that explains the last step",
}
"""The MPC's offset-free estimators (``estimator=``)."""

EKF_STATE_STD = (1e-6, 1e-6, 1e-4, 1e-4)
"""The adaptive estimator's measurement noise: the standard deviation of a step's unexplained state change
(rad, rad, rad/s, rad/s); the state is measured exactly, this is the model's (the disturbance changing within a
step, the linearisation)."""

EKF_DISTURBANCE_STEP = 0.05
"""The adaptive estimator's random walk of the disturbance: its standard deviation per control step, N m."""

EKF_PARAMETER_STEP = 1e-4
"""The adaptive estimator's random walk of k, c, d per control step, relative to the nominal values."""

EKF_DISTURBANCE_MAX = 1.0
"""The adaptive estimator keeps its disturbance in [-EKF_DISTURBANCE_MAX u_max, EKF_DISTURBANCE_MAX u_max]: under
measurement noise an unbounded estimate follows the noise (at 0.01 rad of noise on the angles the MPC then
loses every episode; bounded, it keeps them)."""

EKF_PRIOR = (0.1, 1.0)
"""The adaptive estimator's prior standard deviations: of k, c, d relative to the nominal values, and of the
disturbance in N m."""

SOLVERS = {
    "rti": "Gauss-Newton SQP real-time iterations on HPIPM, the stage functions compiled to C (default)",
    "ipopt": "IPOPT on the whole NLP, solved to convergence at every step (the reference)",
}
"""The MPC's solvers (``solver=``)."""

FUNNEL_DAMPING = 3e-4
"""The funnel MPC's ``damping``: its cost is much flatter than the MPC's (near the reference
``1/(1 - phi0^2 e^2)`` grows like ``(e/width)^2``, the MPC's like ``(e/0.01)^2``), so a damping that suits the
MPC can dominate its Hessian and slow its iterations down (on ``long``: RMS error 0.0050 rad at 1e-2,
0.0022 at 3e-4)."""

COLD_ITERATIONS = 30
"""SQP iterations at most for an episode's first solve (no previous plan), until the step is below COLD_TOL."""

COLD_TOL = 1e-8

ERROR_SCALE = 0.01
"""Errors in the cost are measured in units of 0.01 rad."""

MPC_IPOPT: dict[str, Any] = {"tol": 1e-6, "max_iter": 100, "acceptable_tol": 1e-4, "acceptable_iter": 5}
"""IPOPT options of the MPC (any option may be added or changed through ``solver_options``)."""

MPC_WARM_IPOPT: dict[str, Any] = {
    "warm_start_init_point": "yes",
    "warm_start_bound_push": 1e-6,
    "warm_start_mult_bound_push": 1e-6,
    "warm_start_slack_bound_push": 1e-6,
    "mu_init": 1e-5,
}
"""IPOPT options added for the warm-started solves (from the previous plan and its multipliers, shifted)."""

_GOOD = ("Solve_Succeeded", "Solved_To_Acceptable_Level")


def _check_interval(v: Any) -> float:
    try:
        f = float(v)
    except (TypeError, ValueError):
        raise ValueError(f"interval must be a number in [0.001, 0.1] s, got {v!r}") from None
    if not (math.isfinite(f) and 0.001 <= f <= 0.1):
        raise ValueError(f"interval must be a number in [0.001, 0.1] s, got {v!r}")
    return f


def adaptive_estimator(task: TaskSpec, substeps: int) -> Any:
    """One step of the adaptive estimator: the CasADi ``Function`` ``(x_prev, u_prev, z, P, x) -> (z, P)``.

    ``z = (k, c, d, d_u)``: the plant's parameters of eq. (5) and a torque disturbance, ``P`` (4 x 4, as 16
    numbers column by column) their covariance. The measurement is the state ``x`` after one control
    period from ``x_prev`` under the torque ``u_prev + d_u`` (:func:`~baselines.symbolic.step_function`,
    linearised at ``z``); the update is the extended Kalman filter's with the noises of
    :data:`EKF_STATE_STD`, :data:`EKF_DISTURBANCE_STEP` and :data:`EKF_PARAMETER_STEP`; ``k, c, d`` are then
    clipped to the box of ``task.uncertainty`` (``k``'s range from those of ``l`` and ``m``) and ``d_u`` to
    :data:`EKF_DISTURBANCE_MAX` times ``u_max``.
    """
    ca = casadi()
    p, un = task.params, task.uncertainty
    nominal = np.array([p.k, p.c, p.d])
    lo = nominal * np.array([un.l[0] ** 2 * un.m[0], un.c[0], un.d[0]])
    hi = nominal * np.array([un.l[1] ** 2 * un.m[1], un.c[1], un.d[1]])
    F = step_function(task.dt, substeps)
    x_prev, u_prev, x = ca.SX.sym("x_prev", 4), ca.SX.sym("u_prev"), ca.SX.sym("x", 4)
    z, P = ca.SX.sym("z", 4), ca.SX.sym("P", 4, 4)
    x_pred = F(x_prev, u_prev + z[3], ca.repmat(0.0, 1 + N_STAGE_TIMES * substeps, 1), z[:3])
    H = ca.jacobian(x_pred, z)
    noise = ca.diag(ca.DM(list((EKF_PARAMETER_STEP * nominal) ** 2) + [EKF_DISTURBANCE_STEP**2]))
    Pp = P + noise
    S = H @ Pp @ H.T + ca.diag(ca.DM(np.square(EKF_STATE_STD)))
    K = ca.solve(S, H @ Pp).T
    z_new = z + K @ (x - x_pred)
    dmax = EKF_DISTURBANCE_MAX * task.u_max
    z_new = ca.vertcat(ca.fmin(ca.fmax(z_new[:3], lo), hi), ca.fmin(ca.fmax(z_new[3], -dmax), dmax))
    P_new = (ca.DM.eye(4) - K @ H) @ Pp
    return ca.Function("adaptive_step", [x_prev, u_prev, z, ca.vec(P), x], [z_new, ca.vec(P_new)])


def adaptive_prior(task: TaskSpec) -> tuple[NDArray, NDArray]:
    """The adaptive estimator's start ``(z, P)``: the nominal parameters, no disturbance, :data:`EKF_PRIOR`."""
    p = task.params
    nominal = np.array([p.k, p.c, p.d])
    rel, dist = EKF_PRIOR
    return np.r_[nominal, 0.0], np.diag(np.r_[(rel * nominal) ** 2, dist**2])


def _check_period(v: Any) -> float:
    try:
        f = float(v)
    except (TypeError, ValueError):
        raise ValueError(f"period must be a number in [0, 1] s, got {v!r}") from None
    if isinstance(v, bool) or not 0.0 <= f <= 1.0:
        raise ValueError(f"period must be a number in [0, 1] s, got {v!r}")
    return f


def _check_weight(name: str, v: Any, positive: bool = False) -> float:
    try:
        f = float(v)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number >= 0, got {v!r}") from None
    if not math.isfinite(f) or f < 0.0 or (positive and f == 0.0):
        raise ValueError(f"{name} must be a finite number {'> 0' if positive else '>= 0'}, got {v!r}")
    return f


class MPCPolicy(Policy):
    """Nonlinear MPC with a terminal cost on the unstable mode, soft constraints and warm starts.

    Parameters
    ----------
    task : TaskSpec
        What the environment publishes (``env.unwrapped.task``).
    horizon : float, optional
        Prediction horizon in s, a positive multiple of the prediction interval (N = horizon/interval
        intervals) and at most the episode's horizon; default the multiple nearest to
        :data:`DEFAULT_HORIZON` (0.4 s, about two time constants of the unstable internal mode).
    w_track : float
        Weight of the squared tracking error (in units of 0.01 rad), > 0.
    w_effort : float
        Weight of ``(u/u_max)**2``, >= 0.
    w_terminal : float
        Weight of the squared terminal error ``Psi(x_N) - ybar_ref`` (units of 0.01), >= 0.
    penalty : float
        The exact penalty ``rho`` on the slacks of the funnel ratio and of the B margin, >= 0.
    funnel_margin : float
        The funnel constraint is ``phi0 |e| <= 1 - funnel_margin``, in [0, 1).
    beta_margin : float
        The B constraint is ``cos beta - 2/3 >= beta_margin``, in [0, 1/3).
    offset_free : bool
        Estimate the disturbance (and, with ``estimator="adaptive"``, the plant) from the measured states
        (the module docstring); False: the nominal plant and no disturbance.
    estimator : str, optional
        ``"adaptive"`` or ``"disturbance"`` (:data:`ESTIMATORS`); default ``"adaptive"`` for the real-time
        solver, ``"disturbance"`` (the only one) for IPOPT.
    solver_options : dict, optional
        With ``solver="ipopt"``: IPOPT options added to :data:`MPC_IPOPT`; with ``"rti"``: HPIPM options
        (``mode``, ``iter_max``, ``mu0``, ...; default ``mode="speed"``, ``iter_max=100``). An unknown
        option raises ``ValueError`` when the policy is built.
    solver : str
        ``"rti"`` (default) or ``"ipopt"`` (:data:`SOLVERS`, the module docstring).
    interval : float, optional
        The real-time solver's prediction interval in s, in [0.001, 0.1] (default :data:`DEFAULT_INTERVAL`,
        0.02; the funnel MPC's :data:`FUNNEL_INTERVAL`, 0.01); the IPOPT solver predicts on ``dt``.
    period : float, optional
        The real-time solver's sampling period in s, in [0, 1]: it solves at the first control step at
        least ``period`` after its last solve and applies its plan's torque in between (default the
        ``interval``; 0: a solve at every control step). The IPOPT solver solves at every control step.
    iterations : int
        The real-time solver's SQP iterations per control step, in [1, 50] (default 1).
    compile : bool
        Compile the real-time solver's functions to C (default True; without a C compiler they run
        uncompiled, with one warning).
    damping : float
        Added to the Gauss-Newton Hessian's torque entries, >= 0 (:data:`baselines.mpc_rt.DAMPING`).

    Raises
    ------
    ValueError
        An unknown solver, a horizon that is not a positive multiple of the interval or longer than the
        episode, a negative weight, solver options that are not a dict or unknown to the solver;
        :class:`~funnel_env.extras.MissingExtraError` if CasADi is not installed.
    """

    name = "mpc"
    cost = "track"
    default_interval = DEFAULT_INTERVAL

    def __init__(
        self,
        task: TaskSpec,
        horizon: float | None = None,
        w_track: float = 1.0,
        w_effort: float = 1e-3,
        w_terminal: float = 10.0,
        penalty: float = 1e4,
        funnel_margin: float = 0.05,
        beta_margin: float = 0.01,
        offset_free: bool = True,
        estimator: str | None = None,
        solver_options: dict[str, Any] | None = None,
        solver: str = "rti",
        interval: float | None = None,
        period: float | None = None,
        iterations: int = 1,
        compile: bool = True,
        damping: float = DAMPING,
    ) -> None:
        task = self.check_task(task)
        if not isinstance(solver, str) or solver not in SOLVERS:
            raise ValueError(f"solver must be one of {list(SOLVERS)}, got {solver!r}")
        self.solver_name = solver
        if estimator is None:
            estimator = "disturbance" if solver == "ipopt" else "adaptive"
        if not isinstance(estimator, str) or estimator not in ESTIMATORS:
            raise ValueError(f"estimator must be one of {list(ESTIMATORS)}, got {estimator!r}")
        if solver == "ipopt" and estimator != "disturbance":
            raise ValueError(
                f"estimator: the IPOPT MPC predicts with the nominal plant ('disturbance'), got {estimator!r}"
            )
        self.estimator = estimator
        if solver == "ipopt":  # today's reference solve: the grid is the control period
            if interval is not None and abs(float(interval) - task.dt) > 1e-12:
                raise ValueError(
                    f"interval: the IPOPT MPC predicts on the control period dt = {task.dt} s, got {interval!r}"
                )
            if period is not None:
                raise ValueError(f"period: the IPOPT MPC solves at every control step, got {period!r}")
            grid = task.dt
        else:
            grid = self.default_interval if interval is None else _check_interval(interval)
        self.interval = grid
        self.period = grid if period is None else _check_period(period)
        if horizon is None:  # the multiple of the grid nearest to DEFAULT_HORIZON
            horizon = min(max(1, round(DEFAULT_HORIZON / grid)) * grid, math.floor(task.horizon / grid) * grid)
            horizon = max(horizon, grid)
        what = f"horizon must be a multiple of the prediction interval {grid} s in (0, {task.horizon}] (the episode's)"
        try:
            hz = float(horizon)
        except (TypeError, ValueError):
            raise ValueError(f"{what}, got {horizon!r}") from None
        n = round(hz / grid) if math.isfinite(hz) else 0
        if not (hz > 0.0 and n >= 1 and abs(n * grid - hz) <= 1e-9 * max(1.0, hz)):
            raise ValueError(f"{what}, got {horizon!r}")
        if hz > task.horizon * (1 + 1e-9):
            raise ValueError(f"{what}, got {horizon!r}")
        self.horizon, self.n_pred = n * grid, n
        self.w_track = _check_weight("w_track", w_track, positive=True)
        self.w_effort = _check_weight("w_effort", w_effort)
        self.w_terminal = _check_weight("w_terminal", w_terminal)
        self.penalty = _check_weight("penalty", penalty)
        self.damping = _check_weight("damping", damping)
        fm, bm = float(funnel_margin), float(beta_margin)
        if not 0.0 <= fm < 1.0:
            raise ValueError(f"funnel_margin must lie in [0, 1), got {funnel_margin!r}")
        if not 0.0 <= bm < 1.0 / 3.0:
            raise ValueError(f"beta_margin must lie in [0, 1/3), got {beta_margin!r}")
        if not isinstance(offset_free, (bool, np.bool_)):
            raise ValueError(f"offset_free must be True or False, got {offset_free!r}")
        if isinstance(iterations, bool) or not isinstance(iterations, (int, np.integer)) or not 1 <= iterations <= 50:
            raise ValueError(f"iterations must be an integer in [1, 50], got {iterations!r}")
        if not isinstance(compile, (bool, np.bool_)):
            raise ValueError(f"compile must be True or False, got {compile!r}")
        if solver_options is not None and not isinstance(solver_options, dict):
            raise ValueError(f"solver_options must be a dict of {solver.upper()} options, got {solver_options!r}")
        self.funnel_margin, self.beta_margin, self.offset_free = fm, bm, bool(offset_free)
        self.iterations, self.compile = int(iterations), bool(compile)
        self.solver_options = dict(solver_options or {})
        self.lin = linearization(task.params)
        self.newref = ScaledNewReference.from_linearization(task.scenario.reference, self.lin)
        self.substeps = max(1, math.ceil(task.dt / 0.01 - 1e-12))
        self.last_iterations = 0
        if solver == "ipopt":
            self._build(task)
        else:
            self._build_rti(task)
        self.fallbacks = 0
        self.solves = 0
        super().__init__(task)

    # -- the NLP -----------------------------------------------------------------------------------------
    def _build(self, task: TaskSpec) -> None:
        ca = casadi()
        n, dt, S = self.n_pred, task.dt, self.substeps
        p = task.params
        F = step_function(dt, S)
        self._F = F
        nd = 1 + N_STAGE_TIMES * S
        U = ca.SX.sym("u", n)
        X = ca.SX.sym("x", 4, n)
        Sf = ca.SX.sym("s_funnel", n)
        Sb = ca.SX.sym("s_beta", n)
        P_x0 = ca.SX.sym("x0", 4)
        P_d = ca.SX.sym("d_hat")
        P_yref = ca.SX.sym("yref", n)
        P_w = ca.SX.sym("width", n)
        P_ybar = ca.SX.sym("ybar")
        pk = [p.k, p.c, p.d]
        lin = self.lin
        cost, g, lbg, ubg = 0, [], [], []
        xk = P_x0
        dist = ca.repmat(P_d, nd, 1)
        for j in range(n):
            xn = F(xk, U[j], dist, pk)
            g.append(X[:, j] - xn)
            lbg += [0.0] * 4
            ubg += [0.0] * 4
            xk = X[:, j]
            e = xk[0] + p.sigma * xk[1] - P_yref[j]
            cost += self.w_track * (e / ERROR_SCALE) ** 2 + self.w_effort * (U[j] / task.u_max) ** 2
            lim = (1.0 - self.funnel_margin) * P_w[j]
            g.append(ca.vertcat(e - lim * (1.0 + 0.0) - Sf[j] * P_w[j], e + lim + Sf[j] * P_w[j]))
            lbg += [-ca.inf, 0.0]
            ubg += [0.0, ca.inf]
            g.append(ca.cos(xk[1]) - BETA_COS_BOUND - self.beta_margin + Sb[j])
            lbg.append(0.0)
            ubg.append(ca.inf)
            cost += self.penalty * (Sf[j] + Sb[j])
        # Psi (22): the unstable mode minus p2 y, at the end of the horizon
        a, b, ad, bd = xk[0], xk[1], xk[2], xk[3]
        eta2 = (1.0 / 3.0 + 0.5 * ca.cos(b)) * ad + bd / 3.0
        psi = (-b + lin.lam2 * p.k / p.c * eta2) / lin.D - lin.p2 * (a + p.sigma * b)
        cost += self.w_terminal * ((psi - P_ybar) / ERROR_SCALE) ** 2
        w = ca.vertcat(U, ca.vec(X), Sf, Sb)
        par = ca.vertcat(P_x0, P_d, P_yref, P_w, P_ybar)
        opts = {**MPC_IPOPT, "print_level": 0, "sb": "yes", **self.solver_options}
        try:
            nlp = {"x": w, "f": cost, "g": ca.vertcat(*g), "p": par}
            common = {"print_time": False, "error_on_fail": False}
            self.solver = ca.nlpsol("mpc", "ipopt", nlp, {"ipopt": opts, **common})
            self._solver_warm = ca.nlpsol("mpc_warm", "ipopt", nlp, {"ipopt": {**opts, **MPC_WARM_IPOPT}, **common})
            self._probe_options()
        except RuntimeError as exc:
            raise ValueError(f"solver_options: IPOPT refused an option ({_first_line(exc)})") from None
        self._lbg, self._ubg = np.array(lbg, float), np.array(ubg, float)
        inf = np.inf
        self._lbx = np.concatenate([np.full(n, -task.u_max), np.full(4 * n, -inf), np.zeros(2 * n)])
        self._ubx = np.concatenate([np.full(n, task.u_max), np.full(4 * n, inf), np.full(2 * n, inf)])
        self._nw = 7 * n
        self._build_estimator(task)

    def _build_estimator(self, task: TaskSpec) -> None:
        """The estimator's functions: :func:`adaptive_estimator`, or d x_next / d u of the nominal step over
        the control period (the disturbance estimate), each evaluated through a buffer on numpy arrays."""
        if self.estimator == "adaptive":
            f = adaptive_estimator(task, self.substeps)
            self._ekf = {
                "x_prev": np.zeros(4),
                "u_prev": np.zeros(1),
                "z": np.zeros(4),
                "P": np.zeros(16),
                "x": np.zeros(4),
                "z_new": np.zeros(4),
                "P_new": np.zeros(16),
            }
            self._ekf_buf, self._ekf_eval = f.buffer()
            self._ekf_views = {k: memoryview(v) for k, v in self._ekf.items()}  # type: ignore[arg-type]
            for j, k in enumerate(("x_prev", "u_prev", "z", "P", "x")):
                self._ekf_buf.set_arg(j, self._ekf_views[k])
            self._ekf_buf.set_res(0, self._ekf_views["z_new"])
            self._ekf_buf.set_res(1, self._ekf_views["P_new"])
            self._prior = adaptive_prior(task)
            return
        ca = casadi()
        p, S = task.params, self.substeps
        F = step_function(task.dt, S)
        xs, us = ca.SX.sym("x", 4), ca.SX.sym("u")
        xn = F(xs, us, ca.repmat(0.0, 1 + N_STAGE_TIMES * S, 1), [p.k, p.c, p.d])
        self._step_jac = ca.Function("step_jac", [xs, us], [xn, ca.jacobian(xn, us)])
        # evaluated through a function buffer (numpy in and out, no conversions: a tenth of the time)
        self._sj = {"x": np.zeros(4), "u": np.zeros(1), "xn": np.zeros(4), "jac": np.zeros(4)}
        self._sj_buf, self._sj_eval = self._step_jac.buffer()
        self._sj_views = [memoryview(self._sj[k]) for k in ("x", "u", "xn", "jac")]  # type: ignore[arg-type]  # ndarray has the buffer protocol
        self._sj_buf.set_arg(0, self._sj_views[0])
        self._sj_buf.set_arg(1, self._sj_views[1])
        self._sj_buf.set_res(0, self._sj_views[2])
        self._sj_buf.set_res(1, self._sj_views[3])

    def _build_rti(self, task: TaskSpec) -> None:
        """The real-time solver (:class:`baselines.mpc_rt.RealTimeQP`) and the constant parts of its data."""
        for key in self.solver_options:
            if not isinstance(key, str):
                raise ValueError(f"solver_options: option names must be strings, got {key!r}")
        n, p, lin = self.n_pred, task.params, self.lin
        try:
            self._rt = RealTimeQP(
                n, self.interval, self.cost, self.solver_options, compile=self.compile, damping=self.damping
            )
        except RuntimeError as exc:
            raise ValueError(f"solver_options: HPIPM refused an option ({_first_line(exc)})") from None
        self.build = self._rt.build
        self._layout = self._rt.layout()
        nw = self._rt.nw
        self._lbw, self._ubw = np.full(nw, -np.inf), np.full(nw, np.inf)
        self._lbw[self._layout["u"]], self._ubw[self._layout["u"]] = -task.u_max, task.u_max
        for key in ("s_funnel", "s_beta"):
            self._lbw[self._layout[key]] = 0.0
        # the QP's cost is half the NLP's (0.5 |r|^2): half the penalty
        self._lin_cost = np.array([0.0, 0.5 * self.penalty, 0.5 * self.penalty])
        q = np.zeros((n, NQ))  # one row per stage
        q[:, 0], q[:, 1], q[:, 2], q[:, 3] = p.k, p.c, p.d, p.sigma
        q[:, 6] = math.sqrt(self.w_track)
        q[0, 6] = 0.0  # the first state is the measured one: no cost on it
        q[:, 7] = math.sqrt(self.w_effort) / task.u_max
        q[:, 10] = 1.0 - self.funnel_margin
        q[:, 11] = BETA_COS_BOUND + self.beta_margin
        self._Q = q
        qn = np.zeros(NQN)
        qn[:9] = [
            p.sigma,
            0.0,
            math.sqrt(self.w_track),
            lin.lam2 * p.k / p.c,
            lin.D,
            lin.p2,
            0.0,
            math.sqrt(self.w_terminal),
            1.0,
        ]
        self._qN = qn
        inf = np.inf
        if self.cost == "track":
            lbh, ubh = [-inf, 0.0, 0.0], [0.0, inf, inf]
        else:  # the funnel MPC keeps the funnel by its cost: only B is a (soft) constraint
            lbh, ubh = [-inf, -inf, 0.0], [inf, inf, inf]
        self._lbh = np.tile(np.array(lbh), (n, 1))
        self._ubh = np.tile(np.array(ubh), (n, 1))
        self._shift_index: dict[int, NDArray] = {}
        self._build_estimator(task)

    def _probe_options(self) -> None:
        """Solve a trivial instance once so that IPOPT checks the options now (an unknown one raises)."""
        for key in self.solver_options:
            if not isinstance(key, str):
                raise ValueError(f"solver_options: option names must be strings, got {key!r}")
        n = self.n_pred
        par = np.concatenate([np.zeros(5), np.zeros(n), np.ones(n), [0.0]])
        self.solver(x0=np.zeros(7 * n), p=par, lbg=self._lbg_probe(), ubg=self._ubg_probe())
        status = self.solver.stats().get("return_status", "")
        if status in ("Invalid_Option", "Invalid_Problem_Definition"):
            raise RuntimeError(f"IPOPT status {status}")

    def _lbg_probe(self) -> NDArray:
        n = self.n_pred
        return np.tile(np.array([0, 0, 0, 0, -np.inf, 0, 0], float), n)

    def _ubg_probe(self) -> NDArray:
        n = self.n_pred
        return np.tile(np.array([0, 0, 0, 0, 0, np.inf, np.inf], float), n)

    # -- state ---------------------------------------------------------------------------------------------
    def _allocate(self, n_envs: int) -> None:
        self._y0 = np.zeros(n_envs)
        self._yf = np.zeros(n_envs)
        self._w_prev: list[NDArray | None] = [None] * n_envs
        self._lam_prev: list[tuple[NDArray, NDArray] | None] = [None] * n_envs
        self._x_prev = np.full((n_envs, 4), np.nan)
        self._u_prev = np.zeros(n_envs)
        self._d_hat = np.zeros(n_envs)
        self._t_plan = np.full(n_envs, np.nan)
        if self.estimator == "adaptive":
            self._z = np.tile(self._prior[0], (n_envs, 1))
            self._P = np.tile(self._prior[1].ravel(order="F"), (n_envs, 1))

    def _start_episodes(self, idx: NDArray[np.intp], obs: NDArray) -> None:
        for i in idx:
            ref = self.task.reference_from_obs(obs[i])
            self._y0[i], self._yf[i] = ref.y0, ref.yf
            self._w_prev[i] = None
            self._lam_prev[i] = None
            self._x_prev[i] = np.nan
            self._u_prev[i] = 0.0
            self._d_hat[i] = 0.0
            self._t_plan[i] = np.nan
            if self.estimator == "adaptive":
                self._z[i], self._P[i] = self._prior[0], self._prior[1].ravel(order="F")

    def _estimate_disturbance(self, i: int, x: NDArray) -> float:
        """The disturbance estimate for env ``i`` at the measured state ``x``: the adaptive estimator's (which
        also updates the plant's estimate, ``self._z[i, :3]``), or the constant torque that best explains the
        last step's state change (least squares, linearised)."""
        if not self.offset_free or not np.all(np.isfinite(self._x_prev[i])):
            return 0.0
        if self.estimator == "adaptive":
            e = self._ekf
            e["x_prev"][:], e["u_prev"][0], e["z"][:], e["P"][:], e["x"][:] = (
                self._x_prev[i],
                self._u_prev[i],
                self._z[i],
                self._P[i],
                x,
            )
            self._ekf_eval()
            if np.all(np.isfinite(e["z_new"])) and np.all(np.isfinite(e["P_new"])):
                self._z[i], self._P[i] = e["z_new"], e["P_new"]
            return float(self._z[i, 3])
        sj = self._sj
        sj["x"][:] = self._x_prev[i]
        sj["u"][0] = self._u_prev[i]
        self._sj_eval()
        xn, jac = sj["xn"], sj["jac"]
        den = float(jac @ jac)
        d = float(jac @ (x - xn)) / den if den > 0.0 else 0.0
        return d if math.isfinite(d) else 0.0

    def _torque(self, obs: NDArray) -> NDArray:
        if self.solver_name != "ipopt":
            return self._torque_rti(obs)
        task = self.task
        n, dt = self.n_pred, task.dt
        out = np.zeros(obs.shape[0])
        fallback = np.zeros(obs.shape[0], dtype=bool)
        status: list[str] = []
        f0 = task.funnels[0]
        for i in range(obs.shape[0]):
            t = float(obs[i, _T])
            x = obs[i, _X].astype(float)
            d_hat = self._estimate_disturbance(i, x)
            self._d_hat[i] = d_hat
            ref = task.reference_from_obs(obs[i])
            tj = t + dt * np.arange(1, n + 1)
            yref = ref(tj)
            width = f0.width(tj)
            ybar = self.newref.scalar(t + n * dt, self._y0[i], self._yf[i])[0]
            par = np.concatenate([x, [d_hat], yref, width, [ybar]])
            w0 = self._warm_start(i, x)
            lam = self._lam_prev[i]
            w, lam_new, ok, st = self._solve(
                w0, par, None if lam is None else (self._shift(lam[0]), self._shift_g(lam[1]))
            )
            u = float(w[0]) if ok else 0.0
            if ok:
                self._w_prev[i] = w
                self._lam_prev[i] = lam_new
            else:
                self._lam_prev[i] = None
                fallback[i] = True
                self.fallbacks += 1
                prev = self._w_prev[i]
                u = float(prev[1]) if prev is not None else 0.0
                self._w_prev[i] = None if prev is None else self._shift(prev)
            out[i] = self._applied(i, x, u, st, status)
        self.diagnostics = {"fallback": fallback, "d_hat": self._d_hat.copy(), "status": np.array(status)}
        return out

    def _applied(self, i: int, x: NDArray, u: float, status_text: str, status: list[str], solved: bool = True) -> float:
        """Count the solve (if ``solved``), remember its status, and return the torque applied to env ``i`` (``u``
        clipped to ``u_max``), kept with the state ``x`` for the next step's disturbance estimate."""
        self.solves += int(solved)
        status.append(status_text)
        applied = float(np.clip(u, -self.task.u_max, self.task.u_max))
        self._x_prev[i] = x
        self._u_prev[i] = applied
        return applied

    def _torque_rti(self, obs: NDArray) -> NDArray:
        """The real-time solver's torques: SQP iterations from the previous plan shifted by the control period."""
        task, rt = self.task, self._rt
        n, h = self.n_pred, self.interval
        lay = self._layout
        out = np.zeros(obs.shape[0])
        fallback = np.zeros(obs.shape[0], dtype=bool)
        status: list[str] = []
        f0 = task.funnels[0]
        Q, qN = self._Q, self._qN  # (their per-step columns are all set below)
        lbw, ubw, x0 = self._lbw, self._ubw, lay["x"][0]
        steps = h * np.arange(n + 1)
        for i in range(obs.shape[0]):
            t = float(obs[i, _T])
            x = obs[i, _X].astype(float)
            d_hat = self._estimate_disturbance(i, x)
            self._d_hat[i] = d_hat
            prev = self._w_prev[i]
            since = t - self._t_plan[i]  # NaN before the episode's first solve
            if prev is not None and since < self.period - 1e-9:  # between two solves: the plan's torque
                k = min(int(since / h + 1e-9), n - 1)
                out[i] = self._applied(i, x, float(prev[lay["u"][k]]), "held", status, solved=False)
                continue
            shift = max(0, int(since / h + 0.5)) if prev is not None else 0  # intervals since the last plan
            if self.estimator == "adaptive":
                Q[:, 0:3] = self._z[i, :3]  # the estimated plant's k, c, d
            ref = task.reference_from_obs(obs[i])
            tj = t + steps
            yref, width = ref(tj), f0.width(tj)
            Q[:, 4], Q[:, 5], Q[:, 8], Q[:, 9], Q[:, 12] = d_hat, yref[:-1], yref[1:], width[1:], width[:-1]
            qN[1], qN[6], qN[8] = yref[-1], self.newref.scalar(t + n * h, self._y0[i], self._yf[i])[0], width[-1]
            cold = prev is None
            w = self._rti_start(x) if prev is None else self._rti_shift(prev, shift)
            w[x0] = x
            lbw[x0], ubw[x0] = x, x
            ok, st, it = True, "", 0
            max_it = COLD_ITERATIONS if cold else self.iterations
            try:
                with keep_interrupts():
                    for k in range(1, max_it + 1):
                        it = k
                        dw, ok, st = rt.step(w, Q, qN, self._lin_cost, self._lbh, self._ubh, lbw, ubw)
                        if not ok:
                            break
                        w = w + dw
                        if cold and np.max(np.abs(dw)) < COLD_TOL:
                            break
            except RuntimeError as exc:  # an evaluation error: never crash an episode
                ok, st = False, f"error: {_first_line(exc)}"
            self.last_iterations = it
            ok = ok and bool(np.all(np.isfinite(w)))
            self._t_plan[i] = t
            if ok:
                self._w_prev[i] = w
                u = float(w[lay["u"][0]])
            else:
                fallback[i] = True
                self.fallbacks += 1
                k = min(shift, n - 1)
                u = float(prev[lay["u"][k]]) if prev is not None else 0.0
                self._w_prev[i] = None if prev is None else self._rti_shift(prev, shift)
            out[i] = self._applied(i, x, u, st, status)
        self.diagnostics = {"fallback": fallback, "d_hat": self._d_hat.copy(), "status": np.array(status)}
        if self.estimator == "adaptive":
            self.diagnostics["plant"] = self._z[:, :3].copy()
        return out

    def _rti_start(self, x: NDArray) -> NDArray:
        """A cold start: every state the measured one, no torque, no slack."""
        w = np.zeros(self._rt.nw)
        w[self._layout["x"].ravel()] = np.tile(x, self.n_pred + 1)
        return w

    def _rti_shift(self, w: NDArray, k: int) -> NDArray:
        """The stage-ordered plan ``w`` moved ``k`` intervals on (its last stage repeated)."""
        if k <= 0:
            return w.copy()
        idx = self._shift_index.get(k)
        if idx is None:
            n, nz = self.n_pred, 4 + 3
            stage = np.minimum(np.arange(n + 1) + k, n)  # the stage each stage's values come from
            idx = np.concatenate(
                [
                    np.concatenate(
                        [
                            nz * min(s, n - 1) + np.arange(4) if s < n else nz * n + np.arange(4),
                            nz * min(s, n - 1) + 4 + np.arange(3),
                        ]
                    )
                    for s in stage[:-1]
                ]
                + [nz * n + np.arange(4)]
            )
            self._shift_index[k] = idx
        return w[idx]

    def _shift(self, w: NDArray) -> NDArray:
        """The plan ``w`` moved one step on (the last step repeated)."""
        n = self.n_pred
        U, X, Sf, Sb = w[:n], w[n : 5 * n].reshape(n, 4), w[5 * n : 6 * n], w[6 * n :]
        sh = lambda a: np.concatenate([a[1:], a[-1:]])  # noqa: E731
        return np.concatenate([sh(U), sh(X).ravel(), sh(Sf), sh(Sb)])

    def _shift_g(self, lam_g: NDArray) -> NDArray:
        """The constraint multipliers moved one step on (7 constraints per step)."""
        b = lam_g.reshape(self.n_pred, 7)
        return np.concatenate([b[1:], b[-1:]]).ravel()

    def _warm_start(self, i: int, x: NDArray) -> NDArray:
        prev = self._w_prev[i]
        if prev is not None:
            return self._shift(prev)
        n = self.n_pred
        return np.concatenate([np.zeros(n), np.tile(x, n), np.zeros(2 * n)])

    def _solve(
        self, w0: NDArray, par: NDArray, lam: tuple[NDArray, NDArray] | None
    ) -> tuple[NDArray, tuple[NDArray, NDArray] | None, bool, str]:
        """One IPOPT solve from ``w0`` (and the multipliers ``lam``): (solution, multipliers, usable, status).

        Never raises: an error inside the solver is a failed solve.
        """
        bounds = {"lbx": self._lbx, "ubx": self._ubx, "lbg": self._lbg, "ubg": self._ubg}
        solver = self.solver if lam is None else self._solver_warm
        try:
            with keep_interrupts():  # a Ctrl-C inside IPOPT stops the episode (CasADi would swallow it)
                if lam is None:
                    sol = solver(x0=w0, p=par, **bounds)
                else:
                    sol = solver(x0=w0, p=par, lam_x0=lam[0], lam_g0=lam[1], **bounds)
            st = str(solver.stats().get("return_status", "unknown"))
            self.last_iterations = int(solver.stats().get("iter_count", -1))
            w = np.asarray(sol["x"]).ravel()
            lam_new = (np.asarray(sol["lam_x"]).ravel(), np.asarray(sol["lam_g"]).ravel())
        except RuntimeError as exc:  # an evaluation error inside the solver: never crash an episode
            return w0, None, False, f"error: {_first_line(exc)}"
        ok = bool(np.all(np.isfinite(w))) and st in _GOOD
        return w, lam_new, ok, st


def _first_line(exc: BaseException) -> str:
    """The last line of CasADi's message without its source location."""
    text = str(exc).strip().splitlines()
    return re.sub(r"^.*?\.(?:cpp|hpp):\d+:\s*", "", text[-1]) if text else type(exc).__name__


class FunnelMPCPolicy(MPCPolicy):
    """Funnel MPC (Berger, Dennstaedt, Ilchmann, Worthmann): the funnel kept by the stage cost alone.

    The stage cost is ``w_track / (1 - phi0(t_j)^2 e_j^2) + w_effort (u_j/u_max)^2`` (phi0 the output funnel),
    which grows without bound at the funnel's boundary, so no funnel constraint is needed; the terminal
    cost on the unstable mode (Psi(x_N) - ybar_ref, as in :class:`MPCPolicy`) and the soft B constraint
    are kept. Only the real-time solver (``solver="rti"``) is available. Beyond ``phi0^2 e^2 = 0.9`` (an
    iterate outside the funnel) the cost's residual goes on linearly, so that a solver iterate outside the
    funnel has a finite cost. Other parameters: :class:`MPCPolicy`.
    """

    name = "mpc-funnel"
    cost = "funnel"
    default_interval = FUNNEL_INTERVAL

    def __init__(self, task: TaskSpec, solver: str = "rti", damping: float = FUNNEL_DAMPING, **kwargs: Any) -> None:
        if solver != "rti":
            raise ValueError(f"solver must be one of ['rti'] for the funnel MPC, got {solver!r}")
        super().__init__(task, solver=solver, damping=damping, **kwargs)
