"""The nominal closed loop of controller (23) as a batched look-ahead kernel (numba, numpy fallback).

The predictive safety filter (:class:`baselines.safety.PredictiveFilter`) asks, for every sub-environment:
*if the torque* ``u`` *is held over the next control step, and controller (23) acts from then on, do all
funnels and B hold on the nominal model until the end of the window?* This module answers it.

What the prediction knows
-------------------------
Only what the task publishes (:class:`~funnel_env.env.TaskSpec`) and the observation:

* the **nominal** plant ``task.params`` (never the episode's plant: in ``mismatch`` the true m, c, d differ),
* the reference timing and the funnels of the scenario, the control period ``dt``, the horizon and ``u_max``,
* from the observation: the state (alpha, beta, alpha_dot, beta_dot), the time ``t`` and the episode's
  reference ends ``ref_y0``, ``ref_yf``.

The disturbance d(t) of the episode is **not** known. The look-ahead takes it as zero, or, with
``disturbance_bound = D > 0``, runs the window three times, with the constant disturbances 0, +D and -D,
and requires all three to pass (a heuristic stress test, not a bound over all signals |d| <= D).

Models
------
The look-ahead runs over a set of **models** (:attr:`NominalLoop.models`), each a plant ``(l**2 m, c, d)``
with a constant disturbance; controller (23) in the loop always uses the nominal model (it is the
controller that will act). Row 0 is the nominal plant with d = 0; ``plants`` (e.g. the vertices of the
task's published uncertainty set, :attr:`funnel_env.env.TaskSpec.uncertainty`) and the disturbances above
add the others. A candidate passes only if every model passes; per row the models are checked one after
the other and the first failure ends the row (early rejection). With ``vertex_dists_only`` (the robust
filter) the added models check only the benchmark's constraints (output funnel and B) with their own
``set_margins``.

The loop is that of the environment: eq. (5) integrated with ``substeps`` fixed Dormand-Prince steps per
control period (:func:`funnel_env.dynamics.dopri5_substep`, the env's own step), the torque of (23)
sampled at ``t_k = k dt`` and held (zero-order hold), clipped to ``[-u_max, u_max]``. Controller (23) is
evaluated as :class:`baselines.policies.FunnelLinPolicy` does (``funnel_law_scalar``, the same law), with
the time-dependent parts (funnels, the new reference (18)-(19) of the unit transition, the reference
polynomial) tabulated once on the grid ``k dt``: so a kernel belongs to one ``dt``.

The check at every sample ``t_j`` of the window (the state the torque leads to, and each state (23) reaches
from it) is::

    phi_i(t_j) |e_i(t_j)| < margin  for i = 0, 1, 2   ((23)'s internal errors, e0 = Psi - ybar_ref)
    phi0(t_j) |y - y_ref|  < margin                    (the benchmark's output funnel)
    cos(beta) - 2/3        > beta_min                   (beta in B, with a cushion)

Between samples nothing is checked (at the default dt = 0.01 one integrator step lies between them).

Backends: ``"numba"`` compiles the plain-float functions below (each row stops at its first violation);
``"numpy"`` runs the same check as arrays over the rows (numpy :class:`~funnel_env.dynamics.BatchIntegrator`
and :func:`~baselines.funnel.funnel_law`), for when numba is absent; ``"auto"`` takes numba when it imports.

The numba backend runs the rows **in lockstep** (``NominalLoop.lockstep``, the default): every row's
current simulation takes one control step together with the others, stage by stage of the Dormand-Prince
step (:func:`_lanes_step`), then (23) is evaluated and checked at the sample for all of them; a row whose
simulation ends takes its next one (the next model, (23)'s fallback, the next search candidate) and a row
that is decided leaves the active set. Each row runs the same simulations in the same order as the
row-by-row kernel (``lockstep = False``: :func:`lookahead_row` row after row), with the same floating-point
operations, so the results are the same bit for bit (tested); side by side, independent rows let the
processor overlap their sines, cosines and divisions, which one row alone, a chain of dependent
operations, cannot. The integrator's sines and cosines (libm's, as in the env's step) bound what this
buys: they are most of a step's time.

Threads: ``NominalLoop.threads`` (default 1, or the environment variable ``FUNNEL_ARM_FILTER_THREADS``)
> 1 splits the rows into blocks that numba's threads (``parallel=True``) take one by one, each block in
lockstep; the results do not depend on the split (each row's simulations are its own). Threads pay only
where cores are idle: on a machine whose cores are busy with other work (training runs) they gain nothing.

The numba kernels are compiled on the first use on a machine (several seconds of CPU; the threaded kernel a
few more at its first use) and kept in numba's cache on disk (:mod:`funnel_env.jitcache`: a generated module
that holds the source of the kernels and of the single-arm step they integrate with, named by its hash, so
that a change to any of them compiles afresh); a later process loads them in a fraction of a second.
``FUNNEL_ARM_CACHE_DIR`` moves the cache (``off`` switches it off: then every process compiles).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from baselines.funnel import GAIN_CAP, ScaledNewReference, funnel_law, funnel_law_scalar
from funnel_env.dynamics import BETA_COS_BOUND, BatchIntegrator, dopri5_substep
from funnel_env.env import TaskSpec, default_substeps
from funnel_env.kernels import (  # the Dormand-Prince coefficients as scalars, as the env's step has them
    _A21,
    _A31,
    _A32,
    _A41,
    _A42,
    _A43,
    _A51,
    _A52,
    _A53,
    _A54,
    _A61,
    _A62,
    _A63,
    _A64,
    _A65,
    _B1,
    _B3,
    _B4,
    _B5,
    _B6,
)
from funnel_env.normal_form import linearization
from funnel_env.params import ArmParams
from funnel_env.reference import TransitionReference

__all__ = [
    "REASONS",
    "LOOKAHEAD_BACKENDS",
    "NominalLoop",
    "lin_law",
    "violation_code",
    "lookahead_row",
    "resolve_backend",
    "resolve_threads",
    "THREADS_ENV",
    "lin_law_cb",
]

REASONS: tuple[str, ...] = ("accepted", "e0_funnel", "e1_funnel", "e2_funnel", "output_funnel", "beta")
"""What a check found, by code: 0 nothing; 1-3 ``phi_i |e_i| >= margin`` for (23)'s errors e0, e1, e2;
4 the output funnel ``phi0 |y - y_ref| >= margin``; 5 ``cos(beta) - 2/3 <= beta_min``. Non-finite states
fail the first comparison they meet."""

LOOKAHEAD_BACKENDS: tuple[str, ...] = ("auto", "numba", "numpy")
"""Backends of the look-ahead."""

# rows of the time table (over k = 0 .. n_steps + 1)
_PHI0, _PHI0D, _PHI1, _PHI2, _WIDTH, _P0, _YB, _YB1, _YB2 = range(9)
# entries of the constants vector
_K, _C, _D, _SIG, _LAM, _P2, _DEN, _KC, _CAP, _UMAX, _H, _NSUB, _MARGIN, _BMIN = range(14)  # _K, _C, _D: (23)'s


# -- plain-float functions (compiled with numba by _build_numba) -------------------------------------
def lin_law(
    k: int, a: float, b: float, ad: float, bd: float, y0: float, dy: float, T: NDArray, cst: NDArray, law: Any
) -> tuple[float, float, float, float, float, float]:
    """Controller (23) at sample ``k``: ``(u, phi0|e0|, phi1|e1|, phi2|e2|, phi0|y - y_ref|, cos(beta) - 2/3)``.

    ``u`` is clipped to ``[-u_max, u_max]``. ``T`` is the time table of :class:`NominalLoop`, ``cst`` its
    constants, ``law`` :func:`~baselines.funnel.funnel_law_scalar` (or its compiled twin). The same
    operations as :class:`~baselines.policies.FunnelLinPolicy` (``Linearization.psi_derivatives``, the new
    reference, ``funnel_law``), in plain floats (:func:`lin_law_cb` with ``cb = cos(b)``).
    """
    return lin_law_cb(k, a, b, ad, bd, math.cos(b), y0, dy, T, cst, law)


def lin_law_cb(
    k: int, a: float, b: float, ad: float, bd: float, cb: float, y0: float, dy: float, T: NDArray, cst: NDArray,
    law: Any,
) -> tuple[float, float, float, float, float, float]:
    """:func:`lin_law` with ``cb = cos(b)`` given (the lockstep kernel has it from the integrator)."""
    sig, lam2, p2 = cst[_SIG], cst[_LAM], cst[_P2]
    y = a + sig * b
    yd = ad + sig * bd
    eta2 = (1.0 / 3.0 + 0.5 * cb) * ad + bd / 3.0
    hat = (-b + lam2 * cst[_KC] * eta2) / cst[_DEN]  # the unstable mode eta_hat2
    psi = hat - p2 * y  # y_new = Psi(x), (22)
    y1 = lam2 * (psi + p2 * y)
    y2 = lam2 * y1 + lam2 * p2 * yd
    e0 = psi - (-p2 * y0 + dy * T[_YB, k])  # ybar_ref = -p2 y0 + (yf - y0) ybar_unit
    e01 = y1 - dy * T[_YB1, k]
    e02 = y2 - dy * T[_YB2, k]
    u, r0, r1, r2 = law(e0, e01, e02, T[_PHI0, k], T[_PHI1, k], T[_PHI2, k], T[_PHI0D, k], cst[_CAP])
    umax = cst[_UMAX]
    if u > umax:
        u = umax
    elif u < -umax:
        u = -umax
    out = abs(y - (y0 + dy * T[_P0, k])) / T[_WIDTH, k]
    return u, r0, r1, r2, out, cb - BETA_COS_BOUND


def violation_code(r0: float, r1: float, r2: float, out: float, bm: float, margin: float, beta_min: float) -> int:
    """The first failed check (:data:`REASONS`), 0 if all hold; NaN fails."""
    if not bm > beta_min:
        return 5
    if not out < margin:
        return 4
    if not r0 < margin:
        return 1
    if not r1 < margin:
        return 2
    if not r2 < margin:
        return 3
    return 0


def lookahead_row(
    k: int,
    a: float,
    b: float,
    ad: float,
    bd: float,
    u: float,
    y0: float,
    dy: float,
    n_look: int,
    model: NDArray,
    T: NDArray,
    cst: NDArray,
    law: Any,
    substep: Any,
    law_fn: Any = lin_law,
    viol: Any = violation_code,
) -> tuple[int, int]:
    """Hold ``u`` over step ``k``, then (23) for ``n_look`` steps: ``(code, k_fail)`` (``k_fail`` = -1 if none).

    The plant ``model = (k, c, d, dist)`` (inertia scale l**2 m, spring, damper, constant disturbance; the
    nominal model with d = 0 is :attr:`NominalLoop.models` [0]); controller (23) always uses the nominal
    model. Checks at the samples ``k + 1 .. k + 1 + n_look``; stops at the first violation (early rejection).
    ``law``, ``substep``, ``law_fn``, ``viol`` are :func:`~baselines.funnel.funnel_law_scalar`,
    :func:`~funnel_env.dynamics.dopri5_substep`, :func:`lin_law` and :func:`violation_code` or their compiled
    twins (passed in, so that numba compiles this same function).
    """
    kk, c, dd, dist, internal = model[0], model[1], model[2], model[3], model[4] != 0.0
    h = cst[_H]
    nsub = int(cst[_NSUB])
    margin, bmin = model[5], model[6]
    q = u + dist
    for _ in range(nsub):
        a, b, ad, bd = substep(kk, c, dd, a, b, ad, bd, q, q, q, q, q, q, h)
    for j in range(n_look + 1):
        kj = k + 1 + j
        u23, r0, r1, r2, out, bm = law_fn(kj, a, b, ad, bd, y0, dy, T, cst, law)
        if not internal:  # only the benchmark's own constraints: the output funnel and B
            r0 = r1 = r2 = 0.0
        code = viol(r0, r1, r2, out, bm, margin, bmin)
        if code != 0:
            return code, kj
        if j == n_look:
            break
        q = u23 + dist
        for _ in range(nsub):
            a, b, ad, bd = substep(kk, c, dd, a, b, ad, bd, q, q, q, q, q, q, h)
    return 0, -1


def _check_models(
    k: int, a: float, b: float, ad: float, bd: float, u: float, y0: float, dy: float, n_look: int,
    models: NDArray, first: int, T: NDArray, cst: NDArray, law: Any, substep: Any, law_fn: Any, row_fn: Any,
    viol: Any,
) -> tuple[int, int, int]:
    """Every model of ``models``, starting at index ``first`` (the last to fail): ``(code, k_fail, model)``.

    Stops at the first model that fails (``model`` its index; -1 if all pass).
    """
    nm = models.shape[0]
    for mm in range(nm):
        m = (first + mm) % nm
        c, kf = row_fn(k, a, b, ad, bd, u, y0, dy, n_look, models[m], T, cst, law, substep, law_fn, viol)
        if c != 0:
            return c, kf, m
    return 0, -1, -1


def _rows(
    K: NDArray,
    X: NDArray,
    U: NDArray,
    Y0: NDArray,
    DY: NDArray,
    NL: NDArray,
    models: NDArray,
    first: NDArray,
    T: NDArray,
    cst: NDArray,
    verify_fallback: bool,
    U23: NDArray,
    R: NDArray,
    code: NDArray,
    kfail: NDArray,
    code_fb: NDArray,
    kfail_fb: NDArray,
    model_fb: NDArray,
    law: Any,
    substep: Any,
    law_fn: Any,
    row_fn: Any,
    viol: Any,
    models_fn: Any,
) -> None:
    """The look-ahead of every row (see :meth:`NominalLoop.lookahead`); writes the output arrays and ``first``.

    ``model_fb[i]`` is the model on which (23)'s torque failed when its check started at model 0 (the order
    of :func:`_search`), else -1.
    """
    for i in range(K.shape[0]):
        a, b, ad, bd = X[i, 0], X[i, 1], X[i, 2], X[i, 3]
        u23, r0, r1, r2, out, bm = law_fn(K[i], a, b, ad, bd, Y0[i], DY[i], T, cst, law)
        U23[i] = u23
        R[i, 0], R[i, 1], R[i, 2], R[i, 3], R[i, 4] = r0, r1, r2, out, bm
        u = min(max(U[i], -cst[_UMAX]), cst[_UMAX])
        c, kf, m = models_fn(K[i], a, b, ad, bd, u, Y0[i], DY[i], NL[i], models, first[i], T, cst, law, substep,
                             law_fn, row_fn, viol)  # fmt: skip
        if m >= 0:
            first[i] = m
        code[i], kfail[i] = c, kf
        cf, kfb, mfb = 0, -1, -1
        if c != 0 and verify_fallback:
            start = first[i]
            if u == u23:  # the same check: its verdict is known
                cf, kfb, mf = c, kf, m
                start = 0
            else:
                cf, kfb, mf = models_fn(K[i], a, b, ad, bd, u23, Y0[i], DY[i], NL[i], models, start, T, cst, law,
                                        substep, law_fn, row_fn, viol)  # fmt: skip
                if mf >= 0:
                    first[i] = mf
            if start == 0:
                mfb = mf
        code_fb[i], kfail_fb[i], model_fb[i] = cf, kfb, mfb


def _search(
    K: NDArray,
    X: NDArray,
    G: NDArray,
    order: NDArray,
    Y0: NDArray,
    DY: NDArray,
    NL: NDArray,
    models: NDArray,
    first: NDArray,
    T: NDArray,
    cst: NDArray,
    pick: NDArray,
    ok: NDArray,
    known_kf: NDArray,
    known_model: NDArray,
    law: Any,
    substep: Any,
    law_fn: Any,
    row_fn: Any,
    viol: Any,
    models_fn: Any,
) -> None:
    """The search of :meth:`baselines.safety.PredictiveFilter.search_torques`, row by row.

    Where ``known_model[i] >= 0``, candidate ``G[i, 0]`` (the first in the order) is known to fail, first on
    that model at sample ``known_kf[i]`` (its check in :func:`_rows`, started at model 0 as here): it is not
    simulated again, and the search continues exactly as after its simulation.

    Candidates ``G[i]`` are tried in the order ``order[i]`` (closest to (23)'s torque first, a stable sort),
    and the first that passes every model is taken: the passing candidate a full evaluation would pick.
    If none passes, all were checked (each until its first violation): the one with the latest violation,
    the first in ``G[i]`` on a tie.
    """
    nc = G.shape[1]
    for i in range(K.shape[0]):
        a, b, ad, bd = X[i, 0], X[i, 1], X[i, 2], X[i, 3]
        best, best_k = 0, -2
        found = False
        kfs = np.empty(nc, np.int64)
        for jj in range(nc):
            j = order[i, jj]
            if jj == 0 and j == 0 and known_model[i] >= 0:
                c, kf, m = 1, known_kf[i], known_model[i]  # any nonzero code: only failure and kf are used
            else:
                c, kf, m = models_fn(K[i], a, b, ad, bd, G[i, j], Y0[i], DY[i], NL[i], models, first[i], T, cst,
                                     law, substep, law_fn, row_fn, viol)  # fmt: skip
            if m >= 0:
                first[i] = m
            if c == 0:
                pick[i], ok[i] = j, True
                found = True
                break
            kfs[j] = kf
        if not found:
            for j in range(nc):
                if kfs[j] > best_k:
                    best, best_k = j, kfs[j]
            pick[i], ok[i] = best, False


# -- rows in lockstep (the numba backend's default) -----------------------------------------------------
# The same simulations as _rows and _search, in the same order per row, but the rows advance together: each
# lane (one row's current simulation) takes one control step, stage by stage across all lanes, then (23) is
# evaluated and checked at the sample for all lanes. Independent rows side by side let the processor overlap
# their libm calls and divisions (one row alone is a chain of dependent operations); the floats of every
# lane are those of lookahead_row bit for bit (the same operations in the same order). A lane whose
# simulation ends takes the row's next simulation (next model, the fallback, the next search candidate) or
# leaves the active set (compaction: the last lane moves into its slot).
# rows of the stage scratch W: accelerations e1..e6 / f1..f6, the stage states b, ad, bd of stages 2..6, and
# sin, cos of the stage's beta
_E, _F, _SB, _SAD, _SBD, _SN, _CS = 0, 6, 12, 17, 22, 27, 28


def _acc_lanes(g0: float, hk: float, c: float, d: float, b: float, ad: float, bd: float, q: float, sb: float,
               cb: float) -> tuple[float, float]:  # fmt: skip
    """:func:`funnel_env.kernels.arm_accelerations` (eq. (5)) with its lane constants ``g0 = 36 / k``,
    ``hk = k / 2`` and ``sb = sin(b)``, ``cb = cos(b)`` computed by the caller: the same operations on the
    same values, so the same floats (tested against the kernel)."""
    f1 = hk * bd * (2.0 * ad + bd) * sb
    f2 = -c * b - d * bd - hk * ad * ad * sb
    F1 = f1 + q
    g = g0 / (16.0 - 9.0 * cb * cb)
    m12 = 1.0 / 3.0 + 0.5 * cb
    return g * (F1 / 3.0 - m12 * f2), g * (-m12 * F1 + (5.0 / 3.0 + cb) * f2)


def _lanes_step(na: int, LP: NDArray, LX: NDArray, LS: NDArray, LQ: NDArray, h: float, nsub: int, W: NDArray,
                acc: Any) -> None:  # fmt: skip
    """One control step (``nsub`` Dormand-Prince steps, :func:`funnel_env.kernels.dopri5_substep`) of the lanes
    ``0 .. na-1``: state ``LX`` (4, L) with ``LS`` (2, L) = sin, cos of its beta, total torque ``LQ`` held,
    lane constants ``LP`` (4, L) = 36 / k, k / 2, c, d of the lane's plant. Stage by stage across the lanes
    (the sines and cosines of a stage first, then its arithmetic); the operations of ``dopri5_substep`` in
    its order, with ``acc`` = :func:`_acc_lanes`: the same floats (tested). Leaves sin, cos of the new beta
    in ``LS``."""
    for _ in range(nsub):
        for s in range(na):
            b, ad, bd = LX[1, s], LX[2, s], LX[3, s]
            e1, f1 = acc(LP[0, s], LP[1, s], LP[2, s], LP[3, s], b, ad, bd, LQ[s], LS[0, s], LS[1, s])
            W[_E, s], W[_F, s] = e1, f1
            W[_SB, s], W[_SAD, s], W[_SBD, s] = b + h * (_A21 * bd), ad + h * (_A21 * e1), bd + h * (_A21 * f1)
        for s in range(na):
            W[_SN, s], W[_CS, s] = math.sin(W[_SB, s]), math.cos(W[_SB, s])
        for s in range(na):
            b, ad, bd = LX[1, s], LX[2, s], LX[3, s]
            e1, f1 = W[_E, s], W[_F, s]
            bd2 = W[_SBD, s]
            e2, f2 = acc(LP[0, s], LP[1, s], LP[2, s], LP[3, s], W[_SB, s], W[_SAD, s], bd2, LQ[s], W[_SN, s],
                         W[_CS, s])  # fmt: skip
            W[_E + 1, s], W[_F + 1, s] = e2, f2
            W[_SB + 1, s] = b + h * (_A31 * bd + _A32 * bd2)
            W[_SAD + 1, s] = ad + h * (_A31 * e1 + _A32 * e2)
            W[_SBD + 1, s] = bd + h * (_A31 * f1 + _A32 * f2)
        for s in range(na):
            W[_SN, s], W[_CS, s] = math.sin(W[_SB + 1, s]), math.cos(W[_SB + 1, s])
        for s in range(na):
            b, ad, bd = LX[1, s], LX[2, s], LX[3, s]
            e1, f1, e2, f2 = W[_E, s], W[_F, s], W[_E + 1, s], W[_F + 1, s]
            bd2, bd3 = W[_SBD, s], W[_SBD + 1, s]
            e3, f3 = acc(LP[0, s], LP[1, s], LP[2, s], LP[3, s], W[_SB + 1, s], W[_SAD + 1, s], bd3, LQ[s],
                         W[_SN, s], W[_CS, s])  # fmt: skip
            W[_E + 2, s], W[_F + 2, s] = e3, f3
            W[_SB + 2, s] = b + h * (_A41 * bd + _A42 * bd2 + _A43 * bd3)
            W[_SAD + 2, s] = ad + h * (_A41 * e1 + _A42 * e2 + _A43 * e3)
            W[_SBD + 2, s] = bd + h * (_A41 * f1 + _A42 * f2 + _A43 * f3)
        for s in range(na):
            W[_SN, s], W[_CS, s] = math.sin(W[_SB + 2, s]), math.cos(W[_SB + 2, s])
        for s in range(na):
            b, ad, bd = LX[1, s], LX[2, s], LX[3, s]
            e1, f1, e2, f2, e3, f3 = W[_E, s], W[_F, s], W[_E + 1, s], W[_F + 1, s], W[_E + 2, s], W[_F + 2, s]
            bd2, bd3, bd4 = W[_SBD, s], W[_SBD + 1, s], W[_SBD + 2, s]
            e4, f4 = acc(LP[0, s], LP[1, s], LP[2, s], LP[3, s], W[_SB + 2, s], W[_SAD + 2, s], bd4, LQ[s],
                         W[_SN, s], W[_CS, s])  # fmt: skip
            W[_E + 3, s], W[_F + 3, s] = e4, f4
            W[_SB + 3, s] = b + h * (_A51 * bd + _A52 * bd2 + _A53 * bd3 + _A54 * bd4)
            W[_SAD + 3, s] = ad + h * (_A51 * e1 + _A52 * e2 + _A53 * e3 + _A54 * e4)
            W[_SBD + 3, s] = bd + h * (_A51 * f1 + _A52 * f2 + _A53 * f3 + _A54 * f4)
        for s in range(na):
            W[_SN, s], W[_CS, s] = math.sin(W[_SB + 3, s]), math.cos(W[_SB + 3, s])
        for s in range(na):
            b, ad, bd = LX[1, s], LX[2, s], LX[3, s]
            e1, f1, e2, f2, e3, f3 = W[_E, s], W[_F, s], W[_E + 1, s], W[_F + 1, s], W[_E + 2, s], W[_F + 2, s]
            e4, f4 = W[_E + 3, s], W[_F + 3, s]
            bd2, bd3, bd4, bd5 = W[_SBD, s], W[_SBD + 1, s], W[_SBD + 2, s], W[_SBD + 3, s]
            e5, f5 = acc(LP[0, s], LP[1, s], LP[2, s], LP[3, s], W[_SB + 3, s], W[_SAD + 3, s], bd5, LQ[s],
                         W[_SN, s], W[_CS, s])  # fmt: skip
            W[_E + 4, s], W[_F + 4, s] = e5, f5
            W[_SB + 4, s] = b + h * (_A61 * bd + _A62 * bd2 + _A63 * bd3 + _A64 * bd4 + _A65 * bd5)
            W[_SAD + 4, s] = ad + h * (_A61 * e1 + _A62 * e2 + _A63 * e3 + _A64 * e4 + _A65 * e5)
            W[_SBD + 4, s] = bd + h * (_A61 * f1 + _A62 * f2 + _A63 * f3 + _A64 * f4 + _A65 * f5)
        for s in range(na):
            W[_SN, s], W[_CS, s] = math.sin(W[_SB + 4, s]), math.cos(W[_SB + 4, s])
        for s in range(na):
            a, b, ad, bd = LX[0, s], LX[1, s], LX[2, s], LX[3, s]
            e6, f6 = acc(LP[0, s], LP[1, s], LP[2, s], LP[3, s], W[_SB + 4, s], W[_SAD + 4, s], W[_SBD + 4, s],
                         LQ[s], W[_SN, s], W[_CS, s])  # fmt: skip
            ad3, ad4, ad5, ad6 = W[_SAD + 1, s], W[_SAD + 2, s], W[_SAD + 3, s], W[_SAD + 4, s]
            bd3, bd4, bd5, bd6 = W[_SBD + 1, s], W[_SBD + 2, s], W[_SBD + 3, s], W[_SBD + 4, s]
            LX[0, s] = a + h * (_B1 * ad + _B3 * ad3 + _B4 * ad4 + _B5 * ad5 + _B6 * ad6)
            LX[1, s] = b + h * (_B1 * bd + _B3 * bd3 + _B4 * bd4 + _B5 * bd5 + _B6 * bd6)
            LX[2, s] = ad + h * (_B1 * W[_E, s] + _B3 * W[_E + 2, s] + _B4 * W[_E + 3, s] + _B5 * W[_E + 4, s]
                                 + _B6 * e6)  # fmt: skip
            LX[3, s] = bd + h * (_B1 * W[_F, s] + _B3 * W[_F + 2, s] + _B4 * W[_F + 3, s] + _B5 * W[_F + 4, s]
                                 + _B6 * f6)  # fmt: skip
        for s in range(na):
            LS[0, s], LS[1, s] = math.sin(LX[1, s]), math.cos(LX[1, s])


def _lane_start(s: int, i: int, m: int, u: float, X: NDArray, K: NDArray, NL: NDArray, Y0: NDArray, DY: NDArray,
                models: NDArray, LM: NDArray, LX: NDArray, LS: NDArray, LP: NDArray, LQ: NDArray, LV: NDArray,
                LKJ: NDArray, LEND: NDArray) -> None:  # fmt: skip
    """Lane ``s`` starts row ``i``'s simulation of torque ``u`` on model ``m`` (from the row's state)."""
    b = X[i, 1]
    LM[s] = m
    LX[0, s], LX[1, s], LX[2, s], LX[3, s] = X[i, 0], b, X[i, 2], X[i, 3]
    LS[0, s], LS[1, s] = math.sin(b), math.cos(b)
    kk = models[m, 0]
    LP[0, s], LP[1, s], LP[2, s], LP[3, s] = 36.0 / kk, 0.5 * kk, models[m, 1], models[m, 2]
    LQ[s] = u + models[m, 3]
    LV[0, s], LV[1, s], LV[2, s] = Y0[i], DY[i], models[m, 3]
    LV[3, s], LV[4, s], LV[5, s] = models[m, 4], models[m, 5], models[m, 6]
    LKJ[s] = K[i] + 1
    LEND[s] = K[i] + 1 + NL[i]


def _lockstep(
    mode: int, lo: int, hi: int, K: NDArray, X: NDArray, C: NDArray, order: NDArray, Y0: NDArray, DY: NDArray,
    NL: NDArray, models: NDArray, T: NDArray, cst: NDArray, verify_fallback: bool, U23: NDArray, R: NDArray,
    out_i: NDArray, known_kf: NDArray, known_model: NDArray, law: Any, acc: Any, law_fn: Any, law_cb: Any,
    viol: Any, step_fn: Any, start_fn: Any,
) -> None:
    """The rows ``lo .. hi-1`` of :func:`_rows` (``mode`` 0) or :func:`_search` (``mode`` 1), in lockstep.

    Mode 0: ``C`` (N, 1) the candidates; writes ``U23``, ``R`` and ``out_i`` (N, 6): code, k_fail,
    code_fallback, k_fail_fallback, model_fallback. Mode 1: ``C`` (N, nc) the grid in ``order``; writes
    ``out_i`` (N, 6) columns 0, 1: pick, ok. The same simulations per row as the row-by-row kernels, in
    the same order, so the same results (tested).
    """
    nm = models.shape[0]
    nc = C.shape[1]
    nr = hi - lo
    umax = cst[_UMAX]
    h, nsub = cst[_H], int(cst[_NSUB])
    LR = np.empty(nr, np.int64)  # lane -> row
    LKJ = np.empty(nr, np.int64)  # the lane's next sample
    LEND = np.empty(nr, np.int64)  # its last sample
    LV = np.empty((6, nr))  # its y0, yf - y0 and model: disturbance, internal, margin, beta_min
    LM = np.empty(nr, np.int64)  # model
    LX = np.empty((4, nr))
    LS = np.empty((2, nr))  # sin, cos of the lane's beta
    LP = np.empty((4, nr))  # the lane's plant: 36 / k, k / 2, c, d
    LQ = np.empty(nr)
    LC = np.empty(nr, np.int64)  # the sample's verdict: -1 go on, 0 passed the window, > 0 the violation
    W = np.empty((29, nr))
    # per row: stage (0 candidate, 1 fallback / search), model counter p, first model, candidate counter jj
    RP = np.zeros(nr, np.int64)
    RF = np.zeros(nr, np.int64)
    RJ = np.zeros(nr, np.int64)
    RS = np.zeros(nr, np.int64)
    kfs = np.empty((nr, nc), np.int64)
    na = 0
    for r in range(nr):
        i = lo + r
        a, b, ad, bd = X[i, 0], X[i, 1], X[i, 2], X[i, 3]
        if mode == 0:
            u23, r0, r1, r2, o, bm = law_fn(K[i], a, b, ad, bd, Y0[i], DY[i], T, cst, law)
            U23[i] = u23
            R[i, 0], R[i, 1], R[i, 2], R[i, 3], R[i, 4] = r0, r1, r2, o, bm
            u = min(max(C[i, 0], -umax), umax)
            m = 0
        else:
            jj = 0
            if order[r + lo, 0] == 0 and known_model[i] >= 0:  # (23)'s verdict is known: not simulated again
                kfs[r, 0] = known_kf[i]
                RF[r] = known_model[i]
                jj = 1
            if jj == nc:  # nothing left to simulate
                out_i[i, 0], out_i[i, 1] = 0, 0
                continue
            RJ[r] = jj
            u = C[i, order[i, jj]]
            m = RF[r]
        LR[na] = r
        start_fn(na, i, m, u, X, K, NL, Y0, DY, models, LM, LX, LS, LP, LQ, LV, LKJ, LEND)
        na += 1
    while na > 0:
        step_fn(na, LP, LX, LS, LQ, h, nsub, W, acc)
        for s in range(na):
            kj = LKJ[s]
            u23, r0, r1, r2, o, bm = law_cb(kj, LX[0, s], LX[1, s], LX[2, s], LX[3, s], LS[1, s], LV[0, s], LV[1, s],
                                            T, cst, law)  # fmt: skip
            if LV[3, s] == 0.0:  # only the benchmark's own constraints: the output funnel and B
                r0 = r1 = r2 = 0.0
            code = viol(r0, r1, r2, o, bm, LV[4, s], LV[5, s])
            if code != 0:
                LC[s] = code
            elif kj == LEND[s]:
                LC[s] = 0
            else:
                LC[s] = -1
                LQ[s] = u23 + LV[2, s]
                LKJ[s] = kj + 1
        for s in range(na - 1, -1, -1):  # the lanes that ended: the row's next simulation, or out
            c = LC[s]
            if c < 0:
                continue
            r = LR[s]
            i = lo + r
            kf = LKJ[s] if c != 0 else -1
            m = LM[s]
            nxt_u, nxt_m = 0.0, -1
            if mode == 0:
                if RS[r] == 0:  # the candidate on model p (the models from 0 on)
                    if c != 0:
                        out_i[i, 0], out_i[i, 1] = c, kf
                        out_i[i, 2], out_i[i, 3], out_i[i, 4] = 0, -1, -1
                        u = min(max(C[i, 0], -umax), umax)
                        if verify_fallback:
                            if u == U23[i]:  # the same check: its verdict is known
                                out_i[i, 2], out_i[i, 3], out_i[i, 4] = c, kf, m
                            else:
                                RS[r], RP[r], RF[r] = 1, 0, m
                                nxt_u, nxt_m = U23[i], m
                    else:
                        RP[r] += 1
                        if RP[r] == nm:
                            out_i[i, 0], out_i[i, 1], out_i[i, 2], out_i[i, 3], out_i[i, 4] = 0, -1, 0, -1, -1
                        else:
                            nxt_u, nxt_m = min(max(C[i, 0], -umax), umax), RP[r]
                else:  # (23)'s torque, the models from the one the candidate failed on
                    if c != 0:
                        out_i[i, 2], out_i[i, 3] = c, kf
                        out_i[i, 4] = m if RF[r] == 0 else -1
                    else:
                        RP[r] += 1
                        if RP[r] == nm:
                            out_i[i, 2], out_i[i, 3], out_i[i, 4] = 0, -1, -1
                        else:
                            nxt_u, nxt_m = U23[i], (RF[r] + RP[r]) % nm
            else:
                jj = RJ[r]
                j = order[i, jj]
                if c != 0:  # candidate j fails: the next one, its models from this one on
                    kfs[r, j] = kf
                    RF[r], RP[r] = m, 0
                    jj += 1
                    RJ[r] = jj
                    if jj < nc:
                        nxt_u, nxt_m = C[i, order[i, jj]], m
                    else:  # none passed: the latest violation, the first on a tie
                        best, best_k = 0, -2
                        for jb in range(nc):
                            if kfs[r, jb] > best_k:
                                best, best_k = jb, kfs[r, jb]
                        out_i[i, 0], out_i[i, 1] = best, 0
                else:
                    RP[r] += 1
                    if RP[r] == nm:
                        out_i[i, 0], out_i[i, 1] = j, 1
                    else:
                        nxt_u, nxt_m = C[i, j], (RF[r] + RP[r]) % nm
            if nxt_m >= 0:
                start_fn(s, i, nxt_m, nxt_u, X, K, NL, Y0, DY, models, LM, LX, LS, LP, LQ, LV, LKJ, LEND)
            else:
                na -= 1
                if s != na:
                    LR[s], LM[s], LQ[s], LKJ[s], LEND[s] = LR[na], LM[na], LQ[na], LKJ[na], LEND[na]
                    for v in range(4):
                        LX[v, s], LP[v, s] = LX[v, na], LP[v, na]
                    for v in range(6):
                        LV[v, s] = LV[v, na]
                    LS[0, s], LS[1, s] = LS[0, na], LS[1, na]


_NUMBA: dict[str, Any] = {}


_KERNEL_FUNCTIONS = ("lin_law", "lin_law_cb", "violation_code", "lookahead_row", "_check_models", "_rows", "_search",
                     "_acc_lanes", "_lanes_step", "_lane_start", "_lockstep")  # fmt: skip
_BIND = {"law": "funnel_law_scalar", "substep": "dopri5_substep", "law_fn": "lin_law", "law_cb": "lin_law_cb",
         "row_fn": "lookahead_row", "viol": "violation_code", "models_fn": "_check_models", "acc": "_acc_lanes",
         "step_fn": "_lanes_step", "start_fn": "_lane_start"}  # fmt: skip
"""The functions that the kernels' function parameters always receive (in the generated module the kernels read
them directly, so that numba can cache them: :func:`funnel_env.jitcache.module_source`)."""
_ENTRIES = """
@numba.njit(cache=True, error_model="numpy")
def rows_entry(K, X, U, Y0, DY, NL, M, first, T, cst, vf, U23, R, c, kf, cfb, kfb, mfb):
    _rows(K, X, U, Y0, DY, NL, M, first, T, cst, vf, U23, R, c, kf, cfb, kfb, mfb)


@numba.njit(cache=True, error_model="numpy")
def search_entry(K, X, G, order, Y0, DY, NL, M, first, T, cst, pick, ok, kk, km):
    _search(K, X, G, order, Y0, DY, NL, M, first, T, cst, pick, ok, kk, km)


@numba.njit(cache=True, error_model="numpy")
def lock_entry(mode, K, X, C, order, Y0, DY, NL, M, T, cst, vf, U23, R, out, kk, km):
    _lockstep(mode, 0, K.shape[0], K, X, C, order, Y0, DY, NL, M, T, cst, vf, U23, R, out, kk, km)


@numba.njit(cache=True, error_model="numpy", parallel=True)
def lock_par(mode, K, X, C, order, Y0, DY, NL, M, T, cst, vf, U23, R, out, kk, km, block):
    n = K.shape[0]
    nb = (n + block - 1) // block
    for ib in numba.prange(nb):
        lo = ib * block
        _lockstep(mode, lo, min(lo + block, n), K, X, C, order, Y0, DY, NL, M, T, cst, vf, U23, R, out, kk, km)
"""


def _build_numba() -> Callable[..., None]:
    """Compile the look-ahead kernels with numba (once per process), from numba's cache on disk where it can.

    All with ``error_model="numpy"``: numba's default (``"python"``) tests every float division for a zero
    divisor to raise ``ZeroDivisionError``; without the test the results are the same IEEE operations, bit
    for bit (a zero divisor gives inf or NaN, which fails the check), and the kernel is about a quarter
    cheaper. The single-arm step (:func:`funnel_env.kernels.dopri5_substep` and its callees) is compiled
    here the same way from the env's own source (:data:`funnel_env.kernels.CALLS`), not duplicated.

    The kernels go into one generated module (:func:`_compile_cached`), whose compiled code numba keeps on
    disk: a process after the first loads them in a fraction of a second instead of compiling them for
    several seconds. Where the cache is off or cannot be written, the same functions are compiled in memory
    (:func:`_compile_in_memory`; the same floats, tested).
    """
    if "rows" not in _NUMBA:
        _NUMBA.update(_compile_cached() or _compile_in_memory())
    return _NUMBA["rows"]


def _compile_cached() -> dict[str, Any] | None:
    """The kernels from the generated module of :func:`funnel_env.jitcache.cached_module` (None: cache off).

    The module holds the source of the kernels and of what they call, and the values of the constants they
    read, in a file named by the hash of that text: a change to any of them compiles afresh. In it the
    kernels' function parameters (:data:`_BIND`) are removed and the functions they always receive are
    called directly, which lets numba cache them; the operations are the same.
    """
    from funnel_env import jitcache, kernels

    # every one-arm kernel, as funnel_env.fast has them (those the look-ahead never calls are never compiled)
    fns = [*(getattr(kernels, n) for n in kernels.CALLS), funnel_law_scalar, *(globals()[n] for n in _KERNEL_FUNCTIONS)]
    mod = jitcache.cached_module("lookahead", fns, 'error_model="numpy"', _ENTRIES, _BIND)
    if mod is None:
        return None
    return {"substep": mod.dopri5_substep, "acc": mod._acc_lanes, "lanes": mod._lanes_step, "rows": mod.rows_entry,
            "search": mod.search_entry, "lock": mod.lock_entry, "lock_par": mod.lock_par}  # fmt: skip


def _compile_in_memory() -> dict[str, Any]:
    """The kernels compiled in this process, their callees passed as arguments (not cached on disk)."""
    import numba

    from funnel_env import kernels

    jit = numba.njit(error_model="numpy")
    done: dict[str, Any] = {}

    def kernel(name: str) -> Any:
        if name not in done:
            callees = {c: kernel(c) for c in kernels.CALLS[name]}
            fn = getattr(kernels, name)
            done[name] = jit(kernels.rebind(fn, **callees) if callees else fn)
        return done[name]

    substep, law, law_cb = kernel("dopri5_substep"), jit(funnel_law_scalar), jit(lin_law_cb)
    law_fn = jit(kernels.rebind(lin_law, lin_law_cb=law_cb))
    viol, row, models = jit(violation_code), jit(lookahead_row), jit(_check_models)
    search, rows = jit(_search), jit(_rows)

    # entry points with the callees bound: typing six dispatcher arguments costs about 1 ms per call
    @jit
    def rows_entry(K, X, U, Y0, DY, NL, M, first, T, cst, vf, U23, R, c, kf, cfb, kfb, mfb):  # type: ignore[no-untyped-def]
        rows(K, X, U, Y0, DY, NL, M, first, T, cst, vf, U23, R, c, kf, cfb, kfb, mfb, law, substep, law_fn, row,
             viol, models)  # fmt: skip

    @jit
    def search_entry(K, X, G, order, Y0, DY, NL, M, first, T, cst, pick, ok, kk, km):  # type: ignore[no-untyped-def]
        search(K, X, G, order, Y0, DY, NL, M, first, T, cst, pick, ok, kk, km, law, substep, law_fn, row, viol,
               models)  # fmt: skip

    acc, lanes, lock, start = jit(_acc_lanes), jit(_lanes_step), jit(_lockstep), jit(_lane_start)

    @jit
    def lock_entry(mode, K, X, C, order, Y0, DY, NL, M, T, cst, vf, U23, R, out, kk, km):  # type: ignore[no-untyped-def]
        lock(mode, 0, K.shape[0], K, X, C, order, Y0, DY, NL, M, T, cst, vf, U23, R, out, kk, km, law, acc, law_fn,
             law_cb, viol, lanes, start)  # fmt: skip

    @jit
    def lanes_entry(na, LP, LX, LS, LQ, h, nsub, W):  # type: ignore[no-untyped-def]
        lanes(na, LP, LX, LS, LQ, h, nsub, W, acc)

    return {"substep": substep, "acc": acc, "lanes": lanes_entry, "rows": rows_entry, "search": search_entry,
            "lock": lock_entry, "parts": (lock, law, acc, law_fn, law_cb, viol, lanes, start)}  # fmt: skip


def _build_parallel() -> Callable[..., None]:
    """The lockstep kernel over blocks of rows in numba threads (``parallel=True``; compiled on first use).

    Sets ``OMP_WAIT_POLICY=passive`` unless it is set (numba's OpenMP threads then sleep between calls
    instead of spinning, which on a busy machine slowed the env step between two checks twofold).
    """
    import os

    os.environ.setdefault("OMP_WAIT_POLICY", "passive")
    _build_numba()
    if "lock_par" in _NUMBA:
        return _NUMBA["lock_par"]
    import numba

    lock, law, acc, law_fn, law_cb, viol, lanes, start = _NUMBA["parts"]  # type: ignore[misc]

    @numba.njit(error_model="numpy", parallel=True)
    def lock_par(mode, K, X, C, order, Y0, DY, NL, M, T, cst, vf, U23, R, out, kk, km, block):  # type: ignore[no-untyped-def]
        n = K.shape[0]
        nb = (n + block - 1) // block
        for ib in numba.prange(nb):
            lo = ib * block
            lock(mode, lo, min(lo + block, n), K, X, C, order, Y0, DY, NL, M, T, cst, vf, U23, R, out, kk, km, law,
                 acc, law_fn, law_cb, viol, lanes, start)  # fmt: skip

    _NUMBA["lock_par"] = lock_par
    return lock_par


_MIN_ROWS_PER_THREAD = 32  # smaller batches (most searches) run in the calling thread: starting threads costs more

THREADS_ENV = "FUNNEL_ARM_FILTER_THREADS"
"""Environment variable: the default number of threads of the look-ahead (1 when unset)."""


def resolve_threads(threads: int | None) -> int:
    """The look-ahead's threads: ``threads``, else :data:`THREADS_ENV`, else 1; at most numba's thread count.

    Raises
    ------
    ValueError
        Naming ``threads`` (or the environment variable) if it is not an integer >= 1.
    """
    import os

    name, v = "threads", threads
    if v is None:
        name, v = THREADS_ENV, os.environ.get(THREADS_ENV, "1")
        try:
            v = int(v)
        except ValueError:
            raise ValueError(f"{THREADS_ENV} must be an integer >= 1, got {os.environ[THREADS_ENV]!r}") from None
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
        raise ValueError(f"{name} must be an integer >= 1 (threads of the look-ahead), got {v!r}")
    if v == 1:
        return 1
    try:
        import numba
    except ImportError:
        return 1
    return min(int(v), numba.config.NUMBA_NUM_THREADS)


def resolve_backend(backend: str) -> str:
    """``"numba"`` or ``"numpy"`` for ``backend`` in :data:`LOOKAHEAD_BACKENDS`.

    Raises
    ------
    ValueError
        If ``backend`` is unknown, or ``"numba"`` and numba does not import.
    """
    if backend not in LOOKAHEAD_BACKENDS:
        raise ValueError(f"backend must be one of {list(LOOKAHEAD_BACKENDS)}, got {backend!r}")
    if backend == "numpy":
        return "numpy"
    try:
        import numba  # noqa: F401
    except ImportError:
        if backend == "numba":
            raise ValueError("backend 'numba' needs numba (pip install 'funnel-arm[fast]')") from None
        return "numpy"
    return "numba"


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
        The numba backend's rows in lockstep (default) or row by row (the same results; module docstring).
    threads : int, optional
        Threads of the numba backend (module docstring); default ``FUNNEL_ARM_FILTER_THREADS``, else 1.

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
        gain_cap = float(gain_cap)
        if not 1.0 < gain_cap < math.inf:
            raise ValueError(f"gain_cap must be a finite number > 1, got {gain_cap!r}")
        self.task = task
        self.dt = float(task.dt)
        self.substeps = int(substeps)
        self.n_steps = round(task.horizon / task.dt)
        self.margin, self.beta_min, self.disturbance_bound = margin, beta_min, disturbance_bound
        self.backend = resolve_backend(backend)
        self.lockstep = bool(lockstep)
        self.threads = resolve_threads(threads)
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
        rows = [(p.k, p.c, p.d, 0.0, 1.0, margin, beta_min)]  # the nominal model, d = 0, always first
        pd = [dd for dd in dists if dd != 0.0] if vertex_dists_only and len(dists) > 1 else dists
        # the set's models: (23)'s internal funnels too, or (robust) only the output funnel and B, with their cushions
        extra = (0.0, *set_margins) if vertex_dists_only else (1.0, margin, beta_min)
        for q in plants:
            for dd in pd:
                if not any(r[:4] == (q.k, q.c, q.d, dd) for r in rows):
                    rows.append((q.k, q.c, q.d, dd, *extra))
        self.models = np.array(rows, dtype=float)
        """The models the look-ahead checks, one row ``(l**2 m, c, d, constant disturbance, internal)`` each;
        row 0 is the nominal model with d = 0. ``internal`` 1: all checks of the module docstring; 0: only the
        output funnel and B (the benchmark's constraints), not (23)'s internal funnels e0, e1, e2; then the
        model's own ``margin`` and ``beta_min``."""
        self.dists = np.array(dists)
        self.table = self._tabulate()
        if self.models.shape[0] > 2:
            self.models = self.models[self._worst_first()]

    def _worst_first(self) -> NDArray:
        """The order of the models in which a row checks them: the nominal model, then those on which (23), from
        rest on the scenario's nominal reference, fails earliest, then the others (a fixed order, so that the
        reported reason and violation time of a rejection do not depend on history)."""
        r = self.task.scenario.reference
        k_fail = [self.lookahead_python(0, np.zeros(4), 0.0, r.y0, r.yf, self.n_steps - 1, m)[1]
                  for m in range(1, self.models.shape[0])]  # fmt: skip
        key = [(kf < 0, kf, m) for m, kf in enumerate(k_fail, start=1)]
        return np.array([0] + [m for _, _, m in sorted(key)])

    def _tabulate(self) -> NDArray:
        """Funnels, reference polynomial and unit new reference at ``t_k = k dt``, ``k = 0 .. n_steps + 1``."""
        t = np.arange(self.n_steps + 2) * self.dt  # the env's times k * dt
        f0, f1, f2 = self.task.funnels
        T = np.empty((9, t.size))
        T[_PHI0], T[_PHI0D], _ = f0.derivatives(t)
        T[_PHI1], T[_PHI2], T[_WIDTH] = f1.phi(t), f2.phi(t), f0.width(t)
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
        """Check the torques ``u`` (N m) from the states ``x`` (N, 4) at samples ``k``; see the module docstring.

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
            self._run_lock(0, k, x, np.ascontiguousarray(u[:, None]), none[:, None], y0, dy, n_look,
                           bool(verify_fallback), U23, R, out, none, none)  # fmt: skip
            return LookaheadResult(U23, R, out[:, 0], out[:, 1], out[:, 2], out[:, 3], out[:, 4])
        if self.backend == "numba":
            rows = _build_numba()
            U23, R = np.empty(n), np.empty((n, 5))
            code, kfail, code_fb, kfb, mfb = (np.empty(n, np.int64) for _ in range(5))
            rows(k, x, u, y0, dy, n_look, self.models, np.zeros(n, np.int64), self.table, self.constants,
                 bool(verify_fallback), U23, R, code, kfail, code_fb, kfb, mfb)  # fmt: skip
            return LookaheadResult(U23, R, code, kfail, code_fb, kfb, mfb)
        return self._lookahead_numpy(k, x, u, y0, dy, n_look, verify_fallback)

    def search(
        self, k: NDArray, x: NDArray, grid: NDArray, y0: NDArray, yf: NDArray, n_look: NDArray,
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
            _build_numba()
            order = np.ascontiguousarray(np.argsort(np.abs(grid - grid[:, :1]), axis=1, kind="stable"))
            pick, ok = np.empty(m, np.int64), np.zeros(m, bool)
            kk, km = (np.full(m, -1, np.int64), np.full(m, -1, np.int64)) if known is None else (
                np.ascontiguousarray(known[0], dtype=np.int64), np.ascontiguousarray(known[1], dtype=np.int64))
            if self.lockstep:
                out = np.empty((m, 6), np.int64)
                self._run_lock(1, k, np.ascontiguousarray(x, dtype=float), grid, order, y0, dy, n_look, True,
                               np.empty(1), np.empty((1, 5)), out, kk, km)  # fmt: skip
                return out[:, 0].copy(), out[:, 1] != 0
            _NUMBA["search"](k, np.ascontiguousarray(x, dtype=float), grid, order, y0, dy, n_look, self.models,
                             np.zeros(m, np.int64), self.table, self.constants, pick, ok, kk, km)  # fmt: skip
            return pick, ok
        rep = np.repeat(np.arange(m), c)
        r = self._lookahead_numpy(k[rep], x[rep], grid.reshape(-1), y0[rep], dy[rep], n_look[rep], False)
        passed = (r.code == 0).reshape(m, c)
        dist = np.where(passed, np.abs(grid - grid[:, :1]), np.inf)
        pick = np.where(passed.any(axis=1), np.argmin(dist, axis=1), np.argmax(r.k_fail.reshape(m, c), axis=1))
        return pick, passed[np.arange(m), pick]

    def _run_lock(self, mode: int, K: NDArray, X: NDArray, C: NDArray, order: NDArray, Y0: NDArray, DY: NDArray,
                  NL: NDArray, vf: bool, *out: NDArray) -> None:  # fmt: skip
        """The lockstep kernel (:func:`_lockstep`) on all rows, in this thread or, with :attr:`threads` > 1 and
        at least 32 rows per thread, over blocks of rows in numba's threads."""
        args = (mode, K, X, C, order, Y0, DY, NL, self.models, self.table, self.constants, vf, *out)
        if self.threads > 1 and K.shape[0] >= _MIN_ROWS_PER_THREAD * self.threads:
            import numba

            par = _build_parallel()
            numba.set_num_threads(self.threads)
            old = numba.set_parallel_chunksize(1)  # the threads take the blocks one by one: rows differ in cost
            try:
                par(*args, max(1, -(-K.shape[0] // (4 * self.threads))))  # 4 blocks per thread
            finally:
                numba.set_parallel_chunksize(old)
        else:
            _build_numba()
            _NUMBA["lock"](*args)

    def lookahead_python(
        self, k: int, x: NDArray, u: float, y0: float, yf: float, n_look: int, model: int = 0
    ) -> tuple[int, int]:
        """One row, one model (:attr:`models` [model]) in plain Python (:func:`lookahead_row`, which the numba
        kernel compiles): ``(code, k_fail)``."""
        return lookahead_row(
            int(k), *(float(v) for v in x), float(u), float(y0), float(yf) - float(y0), int(n_look),
            self.models[model], self.table, self.constants, funnel_law_scalar, dopri5_substep,
        )  # fmt: skip

    # numpy fallback: the same check as arrays over the rows
    def law_numpy(self, k: NDArray, x: NDArray, y0: NDArray, dy: NDArray) -> tuple[NDArray, NDArray]:
        """(23) at samples ``k`` for the states ``x`` (N, 4), as arrays: ``(u, ratios (N, 5))`` as :func:`lin_law`."""
        T, lin, p = self.table, self.lin, self.task.params
        tk = np.minimum(k, T.shape[1] - 1)
        psi, y1, y2 = lin.psi_derivatives(x)
        e0 = psi - (-lin.p2 * y0 + dy * T[_YB, tk])
        e01 = y1 - dy * T[_YB1, tk]
        e02 = y2 - dy * T[_YB2, tk]
        with np.errstate(all="ignore"):
            u, diag = funnel_law(e0, e01, e02, (T[_PHI0, tk], T[_PHI1, tk], T[_PHI2, tk]), T[_PHI0D, tk],
                                 self.constants[_CAP])  # fmt: skip
            y = x[:, 0] + p.sigma * x[:, 1]
            out = np.abs(y - (y0 + dy * T[_P0, tk])) / T[_WIDTH, tk]
            R = np.column_stack([diag["ratio"], out, np.cos(x[:, 1]) - BETA_COS_BOUND])
        return np.clip(u, -self.task.u_max, self.task.u_max), R

    def _codes_numpy(self, R: NDArray, m: float, bmin: float) -> NDArray:
        code = np.zeros(R.shape[0], dtype=np.int64)
        for c, bad in (
            (3, ~(R[:, 2] < m)),
            (2, ~(R[:, 1] < m)),
            (1, ~(R[:, 0] < m)),
            (4, ~(R[:, 3] < m)),
            (5, ~(R[:, 4] > bmin)),
        ):  # the last assignment wins: the order of violation_code
            code[bad] = c
        return code

    def _rollout_numpy(
        self, k: NDArray, x: NDArray, u: NDArray, y0: NDArray, dy: NDArray, n_look: NDArray, model: NDArray
    ) -> tuple[NDArray, NDArray]:
        n = k.shape[0]
        integ = BatchIntegrator(n)
        integ.set_plants(model[0], model[1], model[2])
        dist = float(model[3])
        D = np.full((1 + 5 * self.substeps, n), dist)
        X, out = np.ascontiguousarray(x.T), np.empty((4, n))
        code, kfail = np.zeros(n, np.int64), np.full(n, -1, np.int64)
        live = np.ones(n, dtype=bool)
        h = self.dt / self.substeps
        q = u.copy()
        with np.errstate(all="ignore"):
            for j in range(int(n_look.max(initial=0)) + 1):
                X = integ.step(X, q, D, h, self.substeps, out).copy()
                kj = k + 1 + j
                q, R = self.law_numpy(kj, X.T, y0, dy)
                if model[4] == 0.0:
                    R[:, :3] = 0.0
                c = self._codes_numpy(R, model[5], model[6])
                new = live & (c != 0)
                code[new], kfail[new] = c[new], kj[new]
                live &= (c == 0) & (j < n_look)
                if not live.any():
                    break
        return code, kfail

    def _lookahead_numpy(
        self, k: NDArray, x: NDArray, u: NDArray, y0: NDArray, dy: NDArray, n_look: NDArray, verify_fallback: bool
    ) -> LookaheadResult:
        U23, R = self.law_numpy(k, x, y0, dy)
        code, kfail = np.zeros(k.shape[0], np.int64), np.full(k.shape[0], -1, np.int64)
        for mod in self.models:
            c, kf = self._rollout_numpy(k, x, u, y0, dy, n_look, mod)
            new = (code == 0) & (c != 0)
            code[new], kfail[new] = c[new], kf[new]
        code_fb, kfb = np.zeros_like(code), np.full_like(kfail, -1)
        bad = np.flatnonzero(code != 0)
        if verify_fallback and bad.size:
            for mod in self.models:
                c, kf = self._rollout_numpy(k[bad], x[bad], U23[bad], y0[bad], dy[bad], n_look[bad], mod)
                sel = (code_fb[bad] == 0) & (c != 0)
                code_fb[bad[sel]], kfb[bad[sel]] = c[sel], kf[sel]
        return LookaheadResult(U23, R, code, kfail, code_fb, kfb, np.full_like(kfail, -1))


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
