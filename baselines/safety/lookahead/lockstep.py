"""The look-ahead's rows in lockstep (the numba backend's default): one control step of many rows at a time.

The same simulations as :func:`~baselines.safety.lookahead.kernels._rows` and ``_search``, in the same order
per row, but the rows advance together: each lane (one row's current simulation) takes one control step,
stage by stage across all lanes, then (23) is evaluated and checked at the sample for all lanes. Independent
rows side by side let the processor overlap their libm calls and divisions (one row alone is a chain of
dependent operations); the floats of every lane are those of ``lookahead_row`` bit for bit (the same
operations in the same order). A lane whose simulation ends takes the row's next simulation (next model, the
fallback, the next search candidate) or leaves the active set (the last lane moves into its slot).
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from baselines.safety.lookahead.kernels import _H, _NSUB, _UMAX, LoopArrays, Rows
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

__all__ = ["Lanes"]

# rows of the stage scratch W: accelerations e1..e6 / f1..f6, the stage states b, ad, bd of stages 2..6, and
# sin, cos of the stage's beta
_E, _F, _SB, _SAD, _SBD, _SN, _CS = 0, 6, 12, 17, 22, 27, 28


def _acc_lanes(
    g0: float, hk: float, c: float, d: float, b: float, ad: float, bd: float, q: float, sb: float, cb: float
) -> tuple[float, float]:
    """:func:`funnel_env.kernels.arm_accelerations` (eq. (5)) with its lane constants ``g0 = 36 / k``,
    ``hk = k / 2`` and ``sb = sin(b)``, ``cb = cos(b)`` computed by the caller: the same operations on the
    same values, so the same floats (tested against the kernel)."""
    f1 = hk * bd * (2.0 * ad + bd) * sb
    f2 = -c * b - d * bd - hk * ad * ad * sb
    F1 = f1 + q
    g = g0 / (16.0 - 9.0 * cb * cb)
    m12 = 1.0 / 3.0 + 0.5 * cb
    return g * (F1 / 3.0 - m12 * f2), g * (-m12 * F1 + (5.0 / 3.0 + cb) * f2)


def _lanes_step(
    na: int, LP: NDArray, LX: NDArray, LS: NDArray, LQ: NDArray, h: float, nsub: int, W: NDArray, acc: Any
) -> None:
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
            e2, f2 = acc(
                LP[0, s], LP[1, s], LP[2, s], LP[3, s], W[_SB, s], W[_SAD, s], bd2, LQ[s], W[_SN, s], W[_CS, s]
            )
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
            e3, f3 = acc(
                LP[0, s], LP[1, s], LP[2, s], LP[3, s], W[_SB + 1, s], W[_SAD + 1, s], bd3, LQ[s], W[_SN, s], W[_CS, s]
            )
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
            e4, f4 = acc(
                LP[0, s], LP[1, s], LP[2, s], LP[3, s], W[_SB + 2, s], W[_SAD + 2, s], bd4, LQ[s], W[_SN, s], W[_CS, s]
            )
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
            e5, f5 = acc(
                LP[0, s], LP[1, s], LP[2, s], LP[3, s], W[_SB + 3, s], W[_SAD + 3, s], bd5, LQ[s], W[_SN, s], W[_CS, s]
            )
            W[_E + 4, s], W[_F + 4, s] = e5, f5
            W[_SB + 4, s] = b + h * (_A61 * bd + _A62 * bd2 + _A63 * bd3 + _A64 * bd4 + _A65 * bd5)
            W[_SAD + 4, s] = ad + h * (_A61 * e1 + _A62 * e2 + _A63 * e3 + _A64 * e4 + _A65 * e5)
            W[_SBD + 4, s] = bd + h * (_A61 * f1 + _A62 * f2 + _A63 * f3 + _A64 * f4 + _A65 * f5)
        for s in range(na):
            W[_SN, s], W[_CS, s] = math.sin(W[_SB + 4, s]), math.cos(W[_SB + 4, s])
        for s in range(na):
            a, b, ad, bd = LX[0, s], LX[1, s], LX[2, s], LX[3, s]
            e6, f6 = acc(
                LP[0, s],
                LP[1, s],
                LP[2, s],
                LP[3, s],
                W[_SB + 4, s],
                W[_SAD + 4, s],
                W[_SBD + 4, s],
                LQ[s],
                W[_SN, s],
                W[_CS, s],
            )
            ad3, ad4, ad5, ad6 = W[_SAD + 1, s], W[_SAD + 2, s], W[_SAD + 3, s], W[_SAD + 4, s]
            bd3, bd4, bd5, bd6 = W[_SBD + 1, s], W[_SBD + 2, s], W[_SBD + 3, s], W[_SBD + 4, s]
            LX[0, s] = a + h * (_B1 * ad + _B3 * ad3 + _B4 * ad4 + _B5 * ad5 + _B6 * ad6)
            LX[1, s] = b + h * (_B1 * bd + _B3 * bd3 + _B4 * bd4 + _B5 * bd5 + _B6 * bd6)
            LX[2, s] = ad + h * (
                _B1 * W[_E, s] + _B3 * W[_E + 2, s] + _B4 * W[_E + 3, s] + _B5 * W[_E + 4, s] + _B6 * e6
            )
            LX[3, s] = bd + h * (
                _B1 * W[_F, s] + _B3 * W[_F + 2, s] + _B4 * W[_F + 3, s] + _B5 * W[_F + 4, s] + _B6 * f6
            )
        for s in range(na):
            LS[0, s], LS[1, s] = math.sin(LX[1, s]), math.cos(LX[1, s])


class Lanes(NamedTuple):
    """The state of the lanes (one column or entry per lane)."""

    LM: NDArray  #: the model simulated (int)
    LX: NDArray  #: state (4, L)
    LS: NDArray  #: sin, cos of its beta (2, L)
    LP: NDArray  #: the plant's constants 36 / k, k / 2, c, d (4, L)
    LQ: NDArray  #: the total torque held over the step
    LV: NDArray  #: y0, yf - y0 and the model's disturbance, internal, margin, beta_min (6, L)
    LKJ: NDArray  #: the next sample (int)
    LEND: NDArray  #: the last sample (int)


def _lane_start(s: int, i: int, m: int, u: float, rows: Rows, models: NDArray, lanes: Lanes) -> None:
    """Lane ``s`` starts row ``i``'s simulation of torque ``u`` on model ``m`` (from the row's state)."""
    X, LX, LP, LV = rows.X, lanes.LX, lanes.LP, lanes.LV
    b = X[i, 1]
    lanes.LM[s] = m
    LX[0, s], LX[1, s], LX[2, s], LX[3, s] = X[i, 0], b, X[i, 2], X[i, 3]
    lanes.LS[0, s], lanes.LS[1, s] = math.sin(b), math.cos(b)
    kk = models[m, 0]
    LP[0, s], LP[1, s], LP[2, s], LP[3, s] = 36.0 / kk, 0.5 * kk, models[m, 1], models[m, 2]
    lanes.LQ[s] = u + models[m, 3]
    LV[0, s], LV[1, s], LV[2, s] = rows.Y0[i], rows.DY[i], models[m, 3]
    LV[3, s], LV[4, s], LV[5, s] = models[m, 4], models[m, 5], models[m, 6]
    lanes.LKJ[s] = rows.K[i] + 1
    lanes.LEND[s] = rows.K[i] + 1 + rows.NL[i]


def _lockstep(
    mode: int,
    lo: int,
    hi: int,
    rows: Rows,
    C: NDArray,
    order: NDArray,
    loop: LoopArrays,
    verify_fallback: bool,
    U23: NDArray,
    R: NDArray,
    out_i: NDArray,
    known_kf: NDArray,
    known_model: NDArray,
    law: Any,
    acc: Any,
    law_fn: Any,
    law_cb: Any,
    viol: Any,
    step_fn: Any,
    start_fn: Any,
) -> None:
    """The rows ``lo .. hi-1`` of :func:`_rows` (``mode`` 0) or :func:`_search` (``mode`` 1), in lockstep.

    Mode 0: ``C`` (N, 1) the candidates; writes ``U23``, ``R`` and ``out_i`` (N, 6): code, k_fail,
    code_fallback, k_fail_fallback, model_fallback. Mode 1: ``C`` (N, nc) the grid in ``order``; writes
    ``out_i`` (N, 6) columns 0, 1: pick, ok. The same simulations per row as the row-by-row kernels, in
    the same order, so the same results (tested).
    """
    K, X, Y0, DY, NL = rows
    models, T, cst = loop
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
    lanes = Lanes(LM, LX, LS, LP, LQ, LV, LKJ, LEND)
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
        start_fn(na, i, m, u, rows, models, lanes)
        na += 1
    while na > 0:
        step_fn(na, LP, LX, LS, LQ, h, nsub, W, acc)
        for s in range(na):
            kj = LKJ[s]
            u23, r0, r1, r2, o, bm = law_cb(
                kj, LX[0, s], LX[1, s], LX[2, s], LX[3, s], LS[1, s], LV[0, s], LV[1, s], T, cst, law
            )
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
                start_fn(s, i, nxt_m, nxt_u, rows, models, lanes)
            else:
                na -= 1
                if s != na:
                    LR[s], LM[s], LQ[s], LKJ[s], LEND[s] = LR[na], LM[na], LQ[na], LKJ[na], LEND[na]
                    for v in range(4):
                        LX[v, s], LP[v, s] = LX[v, na], LP[v, na]
                    for v in range(6):
                        LV[v, s] = LV[v, na]
                    LS[0, s], LS[1, s] = LS[0, na], LS[1, na]
