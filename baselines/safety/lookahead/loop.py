"""The nominal closed loop of controller (23) of one task, and the look-ahead over it (:class:`NominalLoop`)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from baselines.funnel import GAIN_CAP, ScaledNewReference, funnel_law_scalar
from baselines.safety.lookahead import compiled, numpy_backend
from baselines.safety.lookahead.kernels import (
    _BMIN,
    _C,
    _CAP,
    _D,
    _DEN,
    _H,
    _K,
    _KC,
    _LAM,
    _MARGIN,
    _NSUB,
    _P0,
    _P2,
    _PHI0,
    _PHI0D,
    _PHI1,
    _PHI2,
    _SIG,
    _UMAX,
    _WIDTH,
    _YB,
    _YB1,
    _YB2,
    lookahead_row,
)
from funnel_env.dynamics import dopri5_substep
from funnel_env.env import TaskSpec, default_substeps
from funnel_env.normal_form import linearization
from funnel_env.params import ArmParams
from funnel_env.reference import TransitionReference

__all__ = ["LookaheadResult", "NominalLoop"]


@dataclass(frozen=True)
class LookaheadResult:
    """What :meth:`NominalLoop.lookahead` found, one entry per row.

    Attributes
    ----------
    u23 : ndarray (N,)
        Controller (23)'s torque at the current observation (clipped to u_max): the fallback.
    ratios : ndarray (N, 5)
        At the current observation: phi0|e0|, phi1|e1|, phi2|e2| of (23), the output funnel ratio, cos(beta) - 2/3.
    code : ndarray of int (N,)
        The check of the candidate torque (:data:`REASONS`); 0 = accepted.
    k_fail : ndarray of int (N,)
        Sample index of the predicted violation (-1 if none).
    code_fallback : ndarray of int (N,)
        The check of (23)'s own torque where the candidate failed (0 also where it was not run).
    k_fail_fallback : ndarray of int (N,)
        Sample index of (23)'s torque's predicted violation (-1 if none or not run).
    model_fallback : ndarray of int (N,)
        Where (23)'s torque failed and its models were checked from model 0 on: the model that failed
        (:meth:`NominalLoop.search` then need not check it again); else -1.
    """

    u23: NDArray
    ratios: NDArray
    code: NDArray
    k_fail: NDArray
    code_fallback: NDArray
    k_fail_fallback: NDArray
    model_fallback: NDArray


class NominalLoop:
    """The closed loop nominal plant + controller (23) of one task, tabulated on its ``dt`` grid.

    Parameters
    ----------
    task : TaskSpec
        ``env.unwrapped.task`` (nominal model, reference timing, funnels, dt, horizon, u_max).
    substeps : int, optional
        Integrator steps per control period; default the env's (``ceil(dt / 0.01)``).
    margin : float
        Bound on every funnel ratio, in (0, 1].
    beta_min : float
        Cushion of B: ``cos(beta) - 2/3 > beta_min``, in [0, 1/3).
    disturbance_bound : float
        0 (the disturbance is taken as zero) or D > 0 (constant disturbances 0, +D, -D are all tried).
    gain_cap : float
        (23)'s gain cap (:data:`~baselines.funnel.GAIN_CAP`, as :class:`~baselines.policies.FunnelLinPolicy`).
    backend : {"auto", "numba", "numpy"}
    lockstep : bool
        The numba backend's rows in lockstep (default) or row by row (the same results; ``docs/filter-internals.md``).
    threads : int, optional
        Threads of the numba backend (a split of the rows); default ``FUNNEL_ARM_FILTER_THREADS``, else 1.
    e1_funnel_scale : float
        The width of (23)'s funnel of ``e1`` (``1 / phi1``) times this, in (0, 1]: (23) at higher gains on
        ``e1`` (a backup of :class:`~baselines.safety.RobustFilter`); default 1, (23) itself.
    internal : bool
        Check (23)'s own funnels of e0, e1, e2 on the nominal model too (default True); False: on every model only
        the output funnel and B (with ``margin`` and ``beta_min`` on the nominal model).
    nominal_last : bool
        Check the nominal model last instead of first (default False). Whether a torque passes does not change
        (it passes only if every model passes); where it fails, the model, reason and time reported may (the
        first failing model in this order) and so do ``model_fallback`` and the search's ``known``. For a check
        read only as pass or fail (the further backups of :class:`~baselines.safety.RobustFilter`): where a torque
        fails there, a model of the set fails more often than the nominal one, and is found sooner.

    Raises
    ------
    ValueError
        Naming the parameter that is out of range.
    """

    def __init__(
        self,
        task: TaskSpec,
        substeps: int | None = None,
        margin: float = 0.99,
        beta_min: float = 0.02,
        disturbance_bound: float = 0.0,
        gain_cap: float = GAIN_CAP,
        backend: str = "auto",
        plants: Sequence[ArmParams] | None = None,
        vertex_dists_only: bool = False,
        set_margins: tuple[float, float] = (1.0, 0.0),
        lockstep: bool = True,
        threads: int | None = None,
        e1_funnel_scale: float = 1.0,
        internal: bool = True,
        nominal_last: bool = False,
    ) -> None:
        if not isinstance(task, TaskSpec):
            raise ValueError(f"task must be a funnel_env TaskSpec (env.unwrapped.task), got {type(task).__name__}")
        if substeps is None:
            substeps = default_substeps(task.dt)
        if isinstance(substeps, bool) or not isinstance(substeps, (int, np.integer)) or substeps < 1:
            raise ValueError(f"substeps must be an integer >= 1, got {substeps!r}")
        margin = _in_range("margin", margin, 0.0, 1.0, lo_open=True)
        beta_min = _in_range("beta_min", beta_min, 0.0, 1.0 / 3.0, hi_open=True)
        disturbance_bound = _in_range("disturbance_bound", disturbance_bound, 0.0, math.inf, hi_open=True)
        self.e1_funnel_scale = _in_range("e1_funnel_scale", e1_funnel_scale, 0.0, 1.0, lo_open=True)
        if not isinstance(internal, (bool, np.bool_)):
            raise ValueError(f"internal must be True or False, got {internal!r}")
        if not isinstance(nominal_last, (bool, np.bool_)):
            raise ValueError(f"nominal_last must be True or False, got {nominal_last!r}")
        gain_cap = float(gain_cap)
        if not 1.0 < gain_cap < math.inf:
            raise ValueError(f"gain_cap must be a finite number > 1, got {gain_cap!r}")
        self.task = task
        self.dt = float(task.dt)
        self.substeps = int(substeps)
        self.n_steps = round(task.horizon / task.dt)
        self.margin, self.beta_min, self.disturbance_bound = margin, beta_min, disturbance_bound
        self.backend = compiled.resolve_backend(backend)
        self.lockstep = bool(lockstep)
        self.threads = compiled.resolve_threads(threads)
        p = task.params
        self.lin = lin = linearization(p)
        self.newref = ScaledNewReference.from_linearization(task.scenario.reference, lin)
        cst = np.zeros(14)
        cst[[_K, _C, _D, _SIG]] = p.k, p.c, p.d, p.sigma
        cst[[_LAM, _P2, _DEN, _KC]] = lin.lam2, lin.p2, lin.D, p.k / p.c
        cst[[_CAP, _UMAX, _H, _NSUB]] = gain_cap, task.u_max, self.dt / self.substeps, self.substeps
        cst[[_MARGIN, _BMIN]] = margin, beta_min
        self.constants = cst
        dists = [0.0] if disturbance_bound == 0.0 else [0.0, disturbance_bound, -disturbance_bound]
        if plants is None:
            plants = [p]
        if not plants or not all(isinstance(q, ArmParams) for q in plants):
            raise ValueError(f"plants must be a non-empty sequence of ArmParams (the models checked), got {plants!r}")
        if any(q.sigma != p.sigma for q in plants):
            raise ValueError("plants must share the nominal output weight s / (s + l) (scale s with l)")
        rows = [(p.k, p.c, p.d, 0.0, 1.0 if internal else 0.0, margin, beta_min)]  # the nominal model, d = 0, first
        pd = [dd for dd in dists if dd != 0.0] if vertex_dists_only and len(dists) > 1 else dists
        # the set's models: (23)'s internal funnels too, or (robust) only the output funnel and B, with their cushions
        extra = (0.0, *set_margins) if vertex_dists_only else (1.0, margin, beta_min)
        for q in plants:
            for dd in pd:
                if not any(r[:4] == (q.k, q.c, q.d, dd) for r in rows):
                    rows.append((q.k, q.c, q.d, dd, *extra))
        self.models = np.array(rows, dtype=float)
        """The models the look-ahead checks, one row ``(l**2 m, c, d, constant disturbance, internal)`` each;
        row 0 is the nominal model with d = 0. ``internal`` 1: every check ((23)'s funnels, the output funnel, B);
        0: only the output funnel and B (the benchmark's constraints), not (23)'s internal funnels e0, e1, e2;
        then the model's own ``margin`` and ``beta_min``. With ``nominal_last`` the nominal model is the last row."""
        self.dists = np.array(dists)
        self.table = self._tabulate()
        if self.models.shape[0] > 2:
            self.models = self.models[self._worst_first()]
        self.nominal_last = bool(nominal_last)
        if self.nominal_last:
            self.models = np.roll(self.models, -1, axis=0)

    def _worst_first(self) -> NDArray:
        """The order of the models in which a row checks them: the nominal model, then those on which (23), from
        rest on the scenario's nominal reference, fails earliest, then the others (a fixed order, so that the
        reported reason and violation time of a rejection do not depend on history)."""
        r = self.task.scenario.reference
        k_fail = [
            self.lookahead_python(0, np.zeros(4), 0.0, r.y0, r.yf, self.n_steps - 1, m)[1]
            for m in range(1, self.models.shape[0])
        ]
        key = [(kf < 0, kf, m) for m, kf in enumerate(k_fail, start=1)]
        return np.array([0] + [m for _, _, m in sorted(key)])

    def _tabulate(self) -> NDArray:
        """Funnels, reference polynomial and unit new reference at ``t_k = k dt``, ``k = 0 .. n_steps + 1``."""
        t = np.arange(self.n_steps + 2) * self.dt  # the env's times k * dt
        f0, f1, f2 = self.task.funnels
        T = np.empty((9, t.size))
        T[_PHI0], T[_PHI0D], _ = f0.derivatives(t)
        T[_PHI1], T[_PHI2], T[_WIDTH] = f1.phi(t), f2.phi(t), f0.width(t)
        if self.e1_funnel_scale != 1.0:  # (23) at higher gains on e1: its e1 funnel narrower
            T[_PHI1] /= self.e1_funnel_scale
        r = self.task.scenario.reference
        T[_P0] = TransitionReference(0.0, 1.0, r.t0, r.tf)(t)  # y_ref = y0 + (yf - y0) p0
        T[_YB], T[_YB1], T[_YB2] = self.newref.derivatives(t, 0.0, 1.0)  # ybar_ref of the unit transition
        return T

    # -- time ---------------------------------------------------------------------------------------
    def step_index(self, t: NDArray) -> NDArray:
        """The sample index ``k`` of each time ``t = k dt``.

        Raises
        ------
        ValueError
            Naming ``dt`` if a time is not on this kernel's grid ``k dt``, or ``horizon`` if it lies beyond.
        """
        t = np.asarray(t, dtype=float)
        with np.errstate(all="ignore"):
            kf = t / self.dt
            k = np.rint(kf)
            if t.size and np.abs(kf - k).max() <= 1e-6 and k.min() >= 0 and k.max() <= self.n_steps:
                return k.astype(np.int64)  # on the grid, in the horizon (NaN fails the first test)
        if not np.all(np.isfinite(t)):
            raise ValueError(f"t: observation times must be finite, got {t[~np.isfinite(t)][:3].tolist()}")
        bad = (t < -0.5 * self.dt) | (t > (self.n_steps + 0.5) * self.dt)
        if bad.any():
            raise ValueError(
                f"horizon: observation times must lie in [0, {self.n_steps * self.dt}] (the filter's task), got "
                f"{t[bad][:3].tolist()}"
            )
        kf = t / self.dt
        k = np.rint(kf)
        if not np.all(np.abs(kf - k) <= 1e-6):
            raise ValueError(
                f"dt: observation times {t[np.abs(kf - k) > 1e-6][:3].tolist()} are not multiples of the filter's "
                f"dt = {self.dt}; build the filter for the env's dt (its kernel is tabulated on the grid k dt)"
            )
        if np.any(k < 0) or np.any(k > self.n_steps):
            raise ValueError(
                f"horizon: observation times must lie in [0, {self.n_steps * self.dt}] (the filter's task), got "
                f"{t[(k < 0) | (k > self.n_steps)][:3].tolist()}"
            )
        return k.astype(np.int64)

    def windows(self, k: NDArray, window: int | None) -> NDArray:
        """Steps of (23) after the candidate's step: ``min(window, n_steps - k - 1)``, at least 0."""
        rest = self.n_steps - k - 1
        if window is not None:
            rest = np.minimum(rest, window)
        return np.maximum(rest, 0).astype(np.int64)

    # -- the look-ahead -----------------------------------------------------------------------------
    def lookahead(
        self,
        k: NDArray,
        x: NDArray,
        u: NDArray,
        y0: NDArray,
        yf: NDArray,
        n_look: NDArray,
        verify_fallback: bool = True,
    ) -> LookaheadResult:
        """Check the torques ``u`` (N m), held over step ``k`` from the states ``x`` (N, 4), then (23) acting.

        Parameters
        ----------
        k : ndarray of int (N,)
        x : ndarray (N, 4)
        u : ndarray (N,)
            Candidate torques (held over step k).
        y0, yf : ndarray (N,)
            The episodes' reference ends.
        n_look : ndarray of int (N,)
            Steps of (23) after the candidate's step (:meth:`windows`).
        verify_fallback : bool
            Also check (23)'s own torque where the candidate fails.
        """
        n = k.shape[0]
        k = np.ascontiguousarray(k, dtype=np.int64)
        x = np.ascontiguousarray(x, dtype=float)
        u = np.ascontiguousarray(np.clip(u, -self.task.u_max, self.task.u_max), dtype=float)
        y0 = np.ascontiguousarray(y0, dtype=float)
        dy = np.ascontiguousarray(np.asarray(yf, dtype=float) - y0)
        n_look = np.ascontiguousarray(n_look, dtype=np.int64)
        if self.backend == "numba" and self.lockstep:
            U23, R, out = np.empty(n), np.empty((n, 5)), np.empty((n, 6), np.int64)
            none = np.zeros(1, np.int64)
            self._run_lock(
                0,
                k,
                x,
                np.ascontiguousarray(u[:, None]),
                none[:, None],
                y0,
                dy,
                n_look,
                bool(verify_fallback),
                U23,
                R,
                out,
                none,
                none,
            )
            return LookaheadResult(U23, R, out[:, 0], out[:, 1], out[:, 2], out[:, 3], out[:, 4])
        if self.backend == "numba":
            rows = compiled._build_numba()
            U23, R = np.empty(n), np.empty((n, 5))
            code, kfail, code_fb, kfb, mfb = (np.empty(n, np.int64) for _ in range(5))
            rows(
                k,
                x,
                u,
                y0,
                dy,
                n_look,
                self.models,
                np.zeros(n, np.int64),
                self.table,
                self.constants,
                bool(verify_fallback),
                U23,
                R,
                code,
                kfail,
                code_fb,
                kfb,
                mfb,
            )
            return LookaheadResult(U23, R, code, kfail, code_fb, kfb, mfb)
        return LookaheadResult(*numpy_backend.lookahead(self, k, x, u, y0, dy, n_look, verify_fallback))

    def law(self, k: NDArray, x: NDArray, y0: NDArray, yf: NDArray) -> tuple[NDArray, NDArray]:
        """(23)'s torque and ratios at the states ``x`` (N, 4), sample ``k``: the ``u23`` and ``ratios`` that
        :meth:`lookahead` reports for them (the same floats), without its simulation."""
        n = k.shape[0]
        k = np.ascontiguousarray(k, dtype=np.int64)
        x = np.ascontiguousarray(x, dtype=float)
        y0 = np.ascontiguousarray(y0, dtype=float)
        dy = np.ascontiguousarray(np.asarray(yf, dtype=float) - y0)
        if self.backend == "numba":
            compiled._build_numba()
            U23, R = np.empty(n), np.empty((n, 5))
            compiled._NUMBA["law"](k, x, y0, dy, self.table, self.constants, U23, R)
            return U23, R
        return numpy_backend.law(self, k, x, y0, dy)

    def search(
        self,
        k: NDArray,
        x: NDArray,
        grid: NDArray,
        y0: NDArray,
        yf: NDArray,
        n_look: NDArray,
        known: tuple[NDArray, NDArray] | None = None,
    ) -> tuple[NDArray, NDArray]:
        """For each row, the candidate of ``grid`` (M, C) picked by the filter's search: ``(index (M,), passed (M,))``.

        The passing candidate closest to ``grid[:, 0]`` (the first on a tie), else the one whose predicted
        first violation comes latest (the first on a tie). The numba backend checks the candidates from the
        closest on and stops at the first that passes (the same pick); numpy checks them all. ``known``:
        ``(k_fail, model)`` of :class:`LookaheadResult` (``k_fail_fallback``, ``model_fallback``) where
        ``grid[:, 0]`` is (23)'s torque already checked: rows with ``model >= 0`` do not check it again (numba).
        """
        m, c = grid.shape
        k = np.ascontiguousarray(k, dtype=np.int64)
        y0 = np.ascontiguousarray(y0, dtype=float)
        dy = np.ascontiguousarray(np.asarray(yf, dtype=float) - y0)
        n_look = np.ascontiguousarray(n_look, dtype=np.int64)
        grid = np.ascontiguousarray(np.clip(grid, -self.task.u_max, self.task.u_max), dtype=float)
        if self.backend == "numba":
            compiled._build_numba()
            order = np.ascontiguousarray(np.argsort(np.abs(grid - grid[:, :1]), axis=1, kind="stable"))
            pick, ok = np.empty(m, np.int64), np.zeros(m, bool)
            kk, km = (
                (np.full(m, -1, np.int64), np.full(m, -1, np.int64))
                if known is None
                else (np.ascontiguousarray(known[0], dtype=np.int64), np.ascontiguousarray(known[1], dtype=np.int64))
            )
            if self.lockstep:
                out = np.empty((m, 6), np.int64)
                self._run_lock(
                    1,
                    k,
                    np.ascontiguousarray(x, dtype=float),
                    grid,
                    order,
                    y0,
                    dy,
                    n_look,
                    True,
                    np.empty(1),
                    np.empty((1, 5)),
                    out,
                    kk,
                    km,
                )
                return out[:, 0].copy(), out[:, 1] != 0
            compiled._NUMBA["search"](
                k,
                np.ascontiguousarray(x, dtype=float),
                grid,
                order,
                y0,
                dy,
                n_look,
                self.models,
                np.zeros(m, np.int64),
                self.table,
                self.constants,
                pick,
                ok,
                kk,
                km,
            )
            return pick, ok
        rep = np.repeat(np.arange(m), c)
        flat = numpy_backend.lookahead(self, k[rep], x[rep], grid.reshape(-1), y0[rep], dy[rep], n_look[rep], False)
        r = LookaheadResult(*flat)
        passed = (r.code == 0).reshape(m, c)
        dist = np.where(passed, np.abs(grid - grid[:, :1]), np.inf)
        pick = np.where(passed.any(axis=1), np.argmin(dist, axis=1), np.argmax(r.k_fail.reshape(m, c), axis=1))
        return pick, passed[np.arange(m), pick]

    def _run_lock(
        self,
        mode: int,
        K: NDArray,
        X: NDArray,
        C: NDArray,
        order: NDArray,
        Y0: NDArray,
        DY: NDArray,
        NL: NDArray,
        vf: bool,
        *out: NDArray,
    ) -> None:
        """The lockstep kernel (:func:`_lockstep`) on all rows, in this thread or, with :attr:`threads` > 1 and
        at least 32 rows per thread, over blocks of rows in numba's threads."""
        args = (mode, K, X, C, order, Y0, DY, NL, self.models, self.table, self.constants, vf, *out)
        if self.threads > 1 and K.shape[0] >= compiled._MIN_ROWS_PER_THREAD * self.threads:
            import numba

            par = compiled._build_parallel()
            numba.set_num_threads(self.threads)
            old = numba.set_parallel_chunksize(1)  # the threads take the blocks one by one: rows differ in cost
            try:
                par(*args, max(1, -(-K.shape[0] // (4 * self.threads))))  # 4 blocks per thread
            finally:
                numba.set_parallel_chunksize(old)
        else:
            compiled._build_numba()
            compiled._NUMBA["lock"](*args)

    def lookahead_python(
        self, k: int, x: NDArray, u: float, y0: float, yf: float, n_look: int, model: int = 0
    ) -> tuple[int, int]:
        """One row, one model (:attr:`models` [model]) in plain Python (:func:`lookahead_row`, which the numba
        kernel compiles): ``(code, k_fail)``."""
        return lookahead_row(
            int(k),
            float(x[0]),
            float(x[1]),
            float(x[2]),
            float(x[3]),
            float(u),
            float(y0),
            float(yf) - float(y0),
            int(n_look),
            self.models[model],
            self.table,
            self.constants,
            funnel_law_scalar,
            dopri5_substep,
        )

    def law_numpy(self, k: NDArray, x: NDArray, y0: NDArray, dy: NDArray) -> tuple[NDArray, NDArray]:
        """(23) at samples ``k`` for the states ``x`` (N, 4), as arrays: ``(u, ratios (N, 5))``
        (:func:`baselines.safety.lookahead.numpy_backend.law`)."""
        return numpy_backend.law(self, k, x, y0, dy)


def _in_range(name: str, v: Any, lo: float, hi: float, lo_open: bool = False, hi_open: bool = False) -> float:
    try:
        f = float(v)
    except (TypeError, ValueError):
        f = math.nan
    ok = math.isfinite(f) and (f > lo if lo_open else f >= lo) and (f < hi if hi_open else f <= hi)
    if not ok:
        rng = f"{'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"
        raise ValueError(f"{name} must be a finite number in {rng}, got {v!r}")
    return f
