"""The look-ahead's plain-float functions, row by row: controller (23), the check, one row's simulation.

Each function is plain Python over floats and arrays, compiled unchanged by numba
(:mod:`~baselines.safety.lookahead.compiled`) and run as it is by :meth:`NominalLoop.lookahead_python
<baselines.safety.lookahead.NominalLoop.lookahead_python>`. The functions they call (the law, the integrator
step, ...) are passed in as arguments, so that one definition serves the compiled and the plain path.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from funnel_env.dynamics import BETA_COS_BOUND

__all__ = ["REASONS", "Rows", "LoopArrays", "Verdicts", "lin_law", "lin_law_cb", "violation_code", "lookahead_row"]

REASONS: tuple[str, ...] = ("accepted", "e0_funnel", "e1_funnel", "e2_funnel", "output_funnel", "beta")
"""What a check found, by code: 0 nothing; 1-3 ``phi_i |e_i| >= margin`` for (23)'s errors e0, e1, e2;
4 the output funnel ``phi0 |y - y_ref| >= margin``; 5 ``cos(beta) - 2/3 <= beta_min``. Non-finite states
fail the first comparison they meet."""


class Rows(NamedTuple):
    """What the rows of a look-ahead start from (one entry per row)."""

    K: NDArray  #: sample index k (int)
    X: NDArray  #: state (N, 4)
    Y0: NDArray  #: reference start y0
    DY: NDArray  #: reference span yf - y0
    NL: NDArray  #: steps of (23) after the candidate's step (int)


class LoopArrays(NamedTuple):
    """The arrays of a :class:`~baselines.safety.lookahead.NominalLoop` that the kernels read."""

    models: NDArray  #: the models, one row each (``NominalLoop.models``)
    table: NDArray  #: the time table over k (``NominalLoop.table``)
    constants: NDArray  #: the constants (``NominalLoop.constants``)


class Verdicts(NamedTuple):
    """What :func:`_rows` writes, one entry per row (the fields of ``LookaheadResult``)."""

    U23: NDArray  #: (23)'s torque at the row's state
    R: NDArray  #: its ratios (N, 5)
    code: NDArray  #: the candidate's check
    kfail: NDArray  #: its violation sample
    code_fb: NDArray  #: (23)'s torque's check
    kfail_fb: NDArray  #: its violation sample
    model_fb: NDArray  #: the model it failed on (from model 0), else -1


# rows of the time table (over k = 0 .. n_steps + 1)
_PHI0, _PHI0D, _PHI1, _PHI2, _WIDTH, _P0, _YB, _YB1, _YB2 = range(9)
# entries of the constants vector
_K, _C, _D, _SIG, _LAM, _P2, _DEN, _KC, _CAP, _UMAX, _H, _NSUB, _MARGIN, _BMIN = range(14)  # _K, _C, _D: (23)'s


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
    k: int,
    a: float,
    b: float,
    ad: float,
    bd: float,
    cb: float,
    y0: float,
    dy: float,
    T: NDArray,
    cst: NDArray,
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
    k: int,
    a: float,
    b: float,
    ad: float,
    bd: float,
    u: float,
    y0: float,
    dy: float,
    n_look: int,
    models: NDArray,
    first: int,
    T: NDArray,
    cst: NDArray,
    law: Any,
    substep: Any,
    law_fn: Any,
    row_fn: Any,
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
    rows: Rows,
    U: NDArray,
    first: NDArray,
    loop: LoopArrays,
    verify_fallback: bool,
    out: Verdicts,
    law: Any,
    substep: Any,
    law_fn: Any,
    row_fn: Any,
    viol: Any,
    models_fn: Any,
) -> None:
    """The look-ahead of every row (see :meth:`NominalLoop.lookahead`) of the torques ``U``; writes ``out`` and
    ``first`` (per row, the model to check first: the last that failed).

    ``out.model_fb[i]`` is the model on which (23)'s torque failed when its check started at model 0 (the
    order of :func:`_search`), else -1.
    """
    K, X, Y0, DY, NL = rows
    models, T, cst = loop
    U23, R, code, kfail, code_fb, kfail_fb, model_fb = out
    for i in range(K.shape[0]):
        a, b, ad, bd = X[i, 0], X[i, 1], X[i, 2], X[i, 3]
        u23, r0, r1, r2, out, bm = law_fn(K[i], a, b, ad, bd, Y0[i], DY[i], T, cst, law)
        U23[i] = u23
        R[i, 0], R[i, 1], R[i, 2], R[i, 3], R[i, 4] = r0, r1, r2, out, bm
        u = min(max(U[i], -cst[_UMAX]), cst[_UMAX])
        c, kf, m = models_fn(
            K[i], a, b, ad, bd, u, Y0[i], DY[i], NL[i], models, first[i], T, cst, law, substep, law_fn, row_fn, viol
        )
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
                cf, kfb, mf = models_fn(
                    K[i],
                    a,
                    b,
                    ad,
                    bd,
                    u23,
                    Y0[i],
                    DY[i],
                    NL[i],
                    models,
                    start,
                    T,
                    cst,
                    law,
                    substep,
                    law_fn,
                    row_fn,
                    viol,
                )
                if mf >= 0:
                    first[i] = mf
            if start == 0:
                mfb = mf
        code_fb[i], kfail_fb[i], model_fb[i] = cf, kfb, mfb


def _search(
    rows: Rows,
    G: NDArray,
    order: NDArray,
    first: NDArray,
    loop: LoopArrays,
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
    K, X, Y0, DY, NL = rows
    models, T, cst = loop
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
                c, kf, m = models_fn(
                    K[i],
                    a,
                    b,
                    ad,
                    bd,
                    G[i, j],
                    Y0[i],
                    DY[i],
                    NL[i],
                    models,
                    first[i],
                    T,
                    cst,
                    law,
                    substep,
                    law_fn,
                    row_fn,
                    viol,
                )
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
