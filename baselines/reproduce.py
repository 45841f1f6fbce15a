"""Reproduce the paper's case study (Berger & Lanza 2021, Sec. 5, Figs. 4-5) with controllers (23) and (24).

``--mode continuous`` (default) integrates the closed loop as the paper did: plant (5), new reference
(18)-(19) in closed form, high-gain observer and funnel law inside one right-hand side, with a stiff
scipy solver at rtol 1e-9, atol 1e-12. ``--mode sampled --dt DT`` runs the same controllers as policies
(:mod:`baselines.policies`) through FunnelArm-v0 at control period DT; there ``--controllers`` may also
name the comparison controllers ``naive`` and ``lqr`` (their missing ``max_ratio`` entries are null).
A continuous run stops (solve_ivp event) when some phi_i |e_i| reaches 1 or beta leaves B = {cos beta > 2/3};
a sampled run goes on to the horizon unless the env terminates (beta leaves B), the funnel policies with
saturated gains after a violation.

Solver: the fast path (default, ``--rhs fast``) evaluates the closed loop in plain Python floats and
integrates it with LSODA (scipy.integrate.solve_ivp, which switches between stiff BDF and non-stiff Adams
methods); ``--rhs numpy --method Radau`` is the straightforward way (numpy right-hand side, Radau,
finite-difference Jacobian), which ``benchmarks/bench_reproduce.py`` compares against.

Writes with ``--out DIR``: ``fig4a_e0.png`` (e0 within +-1/phi0), ``fig4b_angles.png`` (alpha, beta),
``fig4c_u.png`` (u), ``fig5_output.png`` (y, y_ref) and ``summary.json`` = ``{"lin": {...}, "hg": {...}}``
with ``max_abs_u, max_abs_beta, max_ratio`` ([max phi0|e0|, max phi1|e1|, max phi2|e2|]), ``rms_error,
max_abs_error, final_error`` (of y - y_ref; final is signed, at t_end), ``success`` (the whole horizon with
every phi_i|e_i| < 1 and beta in B), ``t_end``, ``first_violation_time`` (first time some phi_i|e_i| >= 1
or beta leaves B; null if none, also when the solver gave up first, which is printed), ``nfev``
(right-hand-side evaluations; sampled: 6 per Dormand-Prince step of the env) and ``wall_s``. The printed table
adds ``output_funnel_left``: the first time with |y - y_ref| >= 1/phi0, the output funnel of
FunnelArm-v0 (not in summary.json).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from baselines.funnel import (
    GAIN_CAP,
    PAPER_OBSERVER_GAINS,
    ScaledNewReference,
    funnel_law,
    funnel_law_scalar,
    observer_matrix,
)
from funnel_env.disturbances import SumOfSines
from funnel_env.dynamics import BETA_COS_BOUND, DP5_B, accelerations, output
from funnel_env.funnels import Funnel
from funnel_env.kernels import inlined
from funnel_env.normal_form import linearization
from funnel_env.params import ArmParams
from funnel_env.reference import TransitionReference
from funnel_env.scenarios import get_scenario

__all__ = ["ClosedLoop", "Run", "simulate_continuous", "simulate_sampled", "summarize_run", "output_funnel_exit"]

CONTROLLERS = ("lin", "hg")
"""The paper's controllers (23) and (24): continuous or sampled."""
SAMPLED_CONTROLLERS = ("lin", "hg", "naive", "lqr")
"""Also the comparison controllers (sampled only); their ``max_ratio`` entries that do not exist are null."""
POLICY_NAMES = {"lin": "funnel-lin", "hg": "funnel-hg", "naive": "funnel-naive", "lqr": "lqr"}
SUMMARY_KEYS = (
    "max_abs_u",
    "max_abs_beta",
    "max_ratio",
    "rms_error",
    "max_abs_error",
    "final_error",
    "success",
    "t_end",
    "first_violation_time",
    "nfev",
    "wall_s",
)


@dataclass
class ClosedLoop:
    """The continuous-time closed loop of plant (5) and controller (23) (``"lin"``) or (24) (``"hg"``).

    State ``s = (alpha, beta, alpha', beta')`` for ``lin`` and ``(alpha, beta, alpha', beta', zeta1, zeta2,
    zeta3)`` for ``hg``, with ``zeta(0) = (Psi(x0), 0, 0)``. The plant uses ``plant``, the controller the
    ``nominal`` model. :meth:`signals` evaluates the controller on numpy arrays (batched over time),
    :meth:`rhs_numpy` is the straightforward right-hand side built on it, :meth:`rhs_fast` the same in plain
    floats; :meth:`event` is ``min(1 - max_i phi_i|e_i|, cos beta - 2/3)`` (zero where the run must stop).
    """

    controller: str
    plant: ArmParams
    nominal: ArmParams
    reference: TransitionReference
    disturbance: SumOfSines
    funnels: tuple[Funnel, Funnel, Funnel]
    observer_gains: tuple[float, float, float] = PAPER_OBSERVER_GAINS
    gain_cap: float = GAIN_CAP
    x0: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    lin: Any = field(init=False, repr=False)
    newref: ScaledNewReference = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if self.controller not in CONTROLLERS:
            raise ValueError(f"controller must be one of {CONTROLLERS}, got {self.controller!r}")
        if not (1.0 < float(self.gain_cap) < math.inf):
            raise ValueError(f"gain_cap must be a finite number > 1, got {self.gain_cap!r}")
        self.lin = linearization(self.nominal)
        self.newref = ScaledNewReference.from_linearization(self.reference, self.lin)
        self.A_obs, self.L_obs = observer_matrix(self.observer_gains)
        self.rhs_fast = self._make_fast_rhs()

    @classmethod
    def from_scenario(cls, controller: str, scenario: str = "paper", seed: int = 0, **kwargs: Any) -> ClosedLoop:
        """The closed loop of one episode of a scenario (drawn with ``numpy.random.default_rng(seed)``)."""
        sc = get_scenario(scenario)
        ep = sc.sample(np.random.default_rng(seed))
        return cls(controller, ep.plant, sc.nominal, ep.reference, ep.disturbance, sc.funnels, **kwargs)

    @property
    def dim(self) -> int:
        """Dimension of the closed-loop state."""
        return 4 if self.controller == "lin" else 7

    def initial_state(self) -> NDArray:
        """s(0): x0 and, for ``hg``, zeta(0) = (Psi(x0), 0, 0)."""
        x0 = np.array(self.x0, dtype=float)
        if self.controller == "lin":
            return x0
        return np.concatenate([x0, [float(self.lin.psi(x0)), 0.0, 0.0]])

    # -- numpy (batched over time) ---------------------------------------------------------------------
    def signals(self, t: NDArray, s: NDArray) -> tuple[NDArray, NDArray, dict[str, NDArray]]:
        """(u, Psi, diagnostics) of the controller at times ``t`` (shape (n,)) and states ``s`` (shape (n, dim))."""
        t = np.asarray(t, dtype=float)
        s = np.asarray(s, dtype=float)
        x = s[..., :4]
        if self.controller == "lin":
            psi, y1, y2 = self.lin.psi_derivatives(x)  # (22)
        else:
            psi, y1, y2 = self.lin.psi(x), s[..., 5], s[..., 6]  # (24): y_new^[1] = zeta2, y_new^[2] = zeta3
        r = self.reference
        yb, yb1, yb2 = self.newref.derivatives(t, r.y0, r.yf)
        f0, f1, f2 = self.funnels
        phi0, phi0_dot, _ = f0.derivatives(t)
        u, diag = funnel_law(psi - yb, y1 - yb1, y2 - yb2, (phi0, f1.phi(t), f2.phi(t)), phi0_dot, self.gain_cap)
        return u, psi, diag

    def rhs_numpy(self, t: float, s: NDArray) -> NDArray:
        """ds/dt, the straightforward way: numpy functions of funnel_env and :func:`~baselines.funnel.funnel_law`."""
        u, psi, _ = self.signals(np.asarray(t), s)
        acc = accelerations(self.plant, s[:4], u + self.disturbance(t))  # (5)
        out = [s[2:4], acc]
        if self.controller == "hg":
            out.append(self.A_obs @ s[4:7] + self.L_obs * psi)  # observer of (24)
        return np.concatenate(out)

    def event_numpy(self, t: float, s: NDArray) -> float:
        """The stop function on numpy arrays."""
        _, _, diag = self.signals(np.asarray(t), s)
        g = float(min(1.0 - np.max(diag["ratio"]), math.cos(s[1]) - BETA_COS_BOUND))
        return g if g == g else -1.0  # NaN: stop

    # -- plain floats ----------------------------------------------------------------------------------
    def _make_fast_rhs(self):  # noqa: ANN202 - returns a closure
        """Build (rhs, event, law) closures over plain floats (no numpy in the inner loop)."""
        p, lin = self.plant, self.lin
        k, c, dd = p.k, p.c, p.d
        nsig = self.nominal.sigma
        lam, p2, D = lin.lam2, lin.p2, lin.D
        w = lam * self.nominal.k / self.nominal.c
        f0, f1, f2 = self.funnels
        a0, b0, c0 = f0.a, f0.b, f0.c_f
        a1, b1, c1 = f1.a, f1.b, f1.c_f
        a2, b2, c2 = f2.a, f2.b, f2.c_f
        l1, l2, l3 = self.observer_gains
        cap = self.gain_cap
        dist = self.disturbance
        ref = self.reference
        y0, yf = ref.y0, ref.yf
        newref = self.newref.scalar
        hg = self.controller == "hg"
        cos, exp = math.cos, math.exp
        arm_accelerations = inlined("arm_accelerations")  # eq. (5), its call of the forces written out

        def law(t: float, s: NDArray) -> tuple[float, float, float, float, float, float]:
            if hg:
                a, b, ad, bd, z1, z2, z3 = s
            else:
                a, b, ad, bd = s
            cb = cos(b)
            hat = (-b + w * ((1.0 / 3.0 + 0.5 * cb) * ad + bd / 3.0)) / D  # unstable mode eta_hat2
            psi = hat - p2 * (a + nsig * b)  # Psi(x), (22)
            if hg:
                y1, y2 = z2, z3
            else:
                y1 = lam * hat  # (16)/(22)
                y2 = lam * y1 + lam * p2 * (ad + nsig * bd)
            yb, yb1, yb2 = newref(t, y0, yf)
            e0 = a0 * exp(-b0 * t)
            phi0 = 1.0 / (e0 + c0)
            u, r0, r1, r2 = funnel_law_scalar(
                psi - yb,
                y1 - yb1,
                y2 - yb2,
                phi0,
                1.0 / (a1 * exp(-b1 * t) + c1),
                1.0 / (a2 * exp(-b2 * t) + c2),
                b0 * e0 * phi0 * phi0,
                cap,
            )
            return u, psi, r0, r1, r2, cb

        def rhs(t: float, s: NDArray) -> list[float]:
            u, psi, _, _, _, _ = law(t, s)
            b, ad, bd = s[1], s[2], s[3]
            out = [ad, bd, *arm_accelerations(k, c, dd, b, ad, bd, u + dist(t))]  # (5)
            if hg:
                z1, z2, z3 = s[4], s[5], s[6]
                v = psi - z1
                out += [l1 * v + z2, l2 * v + z3, l3 * v]
            return out

        def event(t: float, s: NDArray) -> float:
            _, _, r0, r1, r2, cb = law(t, s)
            g = min(1.0 - max(r0, r1, r2), cb - BETA_COS_BOUND)
            return g if g == g else -1.0  # NaN: stop

        self.event_fast = event
        self.law_fast = law
        return rhs


@dataclass
class Run:
    """One simulated run on a time grid (continuous: the dense output at the grid; sampled: the control steps)."""

    controller: str
    mode: str
    horizon: float
    t: NDArray
    x: NDArray
    u: NDArray
    ratio: NDArray
    e0: NDArray
    width0: NDArray
    y: NDArray
    y_ref: NDArray
    t_end: float
    stopped: bool
    nfev: int
    wall_s: float
    extra: dict[str, Any] = field(default_factory=dict)


def simulate_continuous(
    loop: ClosedLoop,
    horizon: float,
    method: str = "LSODA",
    fast: bool = True,
    rtol: float = 1e-9,
    atol: float = 1e-12,
    grid_step: float = 1e-3,
) -> Run:
    """Integrate the closed loop over ``[0, horizon]`` with ``scipy.integrate.solve_ivp``.

    Stops at the event (some phi_i|e_i| = 1 or beta leaves B). The result is recorded on the grid
    ``0, grid_step, ...`` (dense output of the solver) plus the final time.
    """
    from scipy.integrate import solve_ivp

    if not (math.isfinite(horizon) and horizon > 0):
        raise ValueError(f"horizon must be a finite number > 0, got {horizon!r}")
    rhs = loop.rhs_fast if fast else loop.rhs_numpy
    ev = loop.event_fast if fast else loop.event_numpy

    def event(t: float, s: NDArray) -> float:
        return ev(t, s)

    event.terminal = True  # type: ignore[attr-defined]
    event.direction = -1  # type: ignore[attr-defined]
    n = int(math.floor(horizon / grid_step + 1e-9))
    grid = np.arange(n + 1) * grid_step
    t0 = time.perf_counter()
    sol = solve_ivp(
        rhs, (0.0, horizon), loop.initial_state(), method=method, rtol=rtol, atol=atol, events=event, dense_output=True
    )
    wall = time.perf_counter() - t0
    t_end = float(sol.t[-1])
    stopped = sol.status != 0  # 1: the event fired, -1: the solver gave up (reported in extra["message"])
    tg = grid[grid < t_end - 1e-12]
    tg = np.append(tg, t_end)
    s = sol.sol(tg).T
    s[-1] = sol.y[:, -1]
    run = _record(loop, "continuous", horizon, tg, s, t_end, stopped, int(sol.nfev), wall)
    run.extra.update(njev=int(sol.njev), status=int(sol.status), message=str(sol.message))
    return run


def _record(
    loop: ClosedLoop, mode: str, horizon: float, t: NDArray, s: NDArray, t_end: float, stopped: bool, nfev: int, wall
) -> Run:
    u, _, diag = loop.signals(t, s)
    x = s[:, :4]
    return Run(
        loop.controller,
        mode,
        horizon,
        t,
        x,
        u,
        diag["ratio"],
        diag["e0"],
        loop.funnels[0].width(t),
        output(loop.plant, x),
        loop.reference(t),
        t_end,
        stopped,
        nfev,
        wall,
        {"zeta": s[:, 4:7]} if loop.controller == "hg" else {},
    )


def simulate_sampled(
    controller: str,
    scenario: str = "paper",
    horizon: float | None = None,
    dt: float = 1e-3,
    seed: int = 0,
    u_max: float = 5.0,
    gain_cap: float = GAIN_CAP,
) -> Run:
    """Run the policy of ``controller`` (:data:`POLICY_NAMES`) through FunnelArm-v0 at control period ``dt``.

    The episode ends at the horizon or when the env terminates (beta leaves B); the funnel policies keep
    acting after a violation (saturated gains, :mod:`baselines.funnel`). The diagnostics at the last
    observation come from one more (unused) call of the policy.
    """
    from baselines import make_policy
    from funnel_env.env import OBS_INDEX, FunnelArmEnv

    if controller not in SAMPLED_CONTROLLERS:
        raise ValueError(f"controller must be one of {SAMPLED_CONTROLLERS}, got {controller!r}")
    env = FunnelArmEnv(scenario, dt=dt, horizon=horizon, u_max=u_max)
    kwargs = {"gain_cap": gain_cap} if controller != "lqr" else {}
    pol = make_policy(POLICY_NAMES[controller], env.task, **kwargs)
    t0 = time.perf_counter()
    obs, _ = env.reset(seed=seed)
    rows, us, ratios, e0s = [], [], [], []
    done = False
    while True:
        a = pol.act(obs)
        rows.append(obs)
        us.append(float(np.clip(pol.diagnostics["u"][0], -u_max, u_max)))
        d = pol.diagnostics
        r3 = np.full(3, np.nan)  # phi_i |e_i| where the controller has e_i; lqr: the output's phi0 |y - y_ref|
        r = d["ratio"][0] if "ratio" in d else np.abs(obs[OBS_INDEX["funnel_ratio"]])[None]
        r3[: len(r)] = r
        ratios.append(r3)
        e0s.append(float(d["e0"][0]) if "e0" in d else float(obs[OBS_INDEX["error"]]))
        if done:
            break
        obs, _, term, trunc, _ = env.step(a)
        done = term or trunc
    wall = time.perf_counter() - t0
    o = np.array(rows)
    t = o[:, 0]
    sc = env.scenario
    ref = env.episode.reference
    return Run(
        controller,
        "sampled",
        env.horizon,
        t,
        o[:, 1:5],
        np.array(us),
        np.array(ratios),
        np.array(e0s),
        sc.funnels[0].width(t),
        o[:, 5],
        ref(t),
        float(t[-1]),
        bool(t[-1] < env.horizon - 1e-9),
        len(DP5_B) * env.substeps * (len(t) - 1),
        wall,
        {"dt": dt},
    )


def summarize_run(run: Run) -> dict[str, Any]:
    """The summary figures of one run (the keys of the module docstring)."""
    err = run.y - run.y_ref
    inside = (run.ratio < 1.0) | np.isnan(run.ratio)  # NaN: an error the controller does not have
    bad = ~(np.all(inside, axis=1) & (np.cos(run.x[:, 1]) > BETA_COS_BOUND))
    first = float(run.t[np.argmax(bad)]) if bad.any() else None
    if run.stopped and first is None and run.extra.get("status", 1) == 1:
        first = run.t_end  # the stop event (or the env's termination) at the end of the record
    done = run.t_end >= run.horizon - 1e-9
    return {
        "max_abs_u": float(np.max(np.abs(run.u))),
        "max_abs_beta": float(np.max(np.abs(run.x[:, 1]))),
        "max_ratio": [None if np.all(np.isnan(col)) else float(np.nanmax(col)) for col in run.ratio.T],
        "rms_error": float(np.sqrt(np.mean(err * err))),
        "max_abs_error": float(np.max(np.abs(err))),
        "final_error": float(err[-1]),
        "success": bool(done and first is None),
        "t_end": float(run.t_end),
        "first_violation_time": first,
        "nfev": int(run.nfev),
        "wall_s": float(run.wall_s),
    }


def output_funnel_exit(run: Run) -> float | None:
    """First recorded time with |y - y_ref| >= 1/phi0 (the output funnel of the env), None if never."""
    out = ~(np.abs(run.y - run.y_ref) < run.width0)
    return float(run.t[np.argmax(out)]) if out.any() else None
