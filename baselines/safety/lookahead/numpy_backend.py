"""The look-ahead's numpy backend: the same check as arrays over the rows, for when numba is absent.

The plant steps are the env's numpy :class:`~funnel_env.dynamics.BatchIntegrator`, controller (23) is
:func:`~baselines.funnel.funnel_law` on arrays; every row runs every model over the whole window (no early
rejection), and the verdicts are those of the numba backend (tested).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from baselines.funnel import funnel_law
from baselines.safety.lookahead.kernels import _CAP, _P0, _PHI0, _PHI0D, _PHI1, _PHI2, _WIDTH, _YB, _YB1, _YB2
from funnel_env.dynamics import BETA_COS_BOUND, BatchIntegrator

if TYPE_CHECKING:
    from baselines.safety.lookahead.loop import NominalLoop

__all__ = ["law", "lookahead"]


def law(loop: NominalLoop, k: NDArray, x: NDArray, y0: NDArray, dy: NDArray) -> tuple[NDArray, NDArray]:
    """(23) at samples ``k`` for the states ``x`` (N, 4), as arrays: ``(u, ratios (N, 5))`` as
    :func:`~baselines.safety.lookahead.kernels.lin_law`."""
    T, lin, p = loop.table, loop.lin, loop.task.params
    tk = np.minimum(k, T.shape[1] - 1)
    psi, y1, y2 = lin.psi_derivatives(x)
    e0 = psi - (-lin.p2 * y0 + dy * T[_YB, tk])
    e01 = y1 - dy * T[_YB1, tk]
    e02 = y2 - dy * T[_YB2, tk]
    with np.errstate(all="ignore"):
        u, diag = funnel_law(
            e0, e01, e02, (T[_PHI0, tk], T[_PHI1, tk], T[_PHI2, tk]), T[_PHI0D, tk], loop.constants[_CAP]
        )
        y = x[:, 0] + p.sigma * x[:, 1]
        out = np.abs(y - (y0 + dy * T[_P0, tk])) / T[_WIDTH, tk]
        R = np.column_stack([diag["ratio"], out, np.cos(x[:, 1]) - BETA_COS_BOUND])
    return np.clip(u, -loop.task.u_max, loop.task.u_max), R


def _codes(R: NDArray, m: float, bmin: float) -> NDArray:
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


def _rollout(
    loop: NominalLoop, k: NDArray, x: NDArray, u: NDArray, y0: NDArray, dy: NDArray, n_look: NDArray, model: NDArray
) -> tuple[NDArray, NDArray]:
    """The torques ``u`` held over step ``k``, then (23), on one model: ``(code, k_fail)`` per row."""
    n = k.shape[0]
    integ = BatchIntegrator(n)
    integ.set_plants(model[0], model[1], model[2])
    dist = float(model[3])
    D = np.full((1 + 5 * loop.substeps, n), dist)
    X, out = np.ascontiguousarray(x.T), np.empty((4, n))
    code, kfail = np.zeros(n, np.int64), np.full(n, -1, np.int64)
    live = np.ones(n, dtype=bool)
    h = loop.dt / loop.substeps
    q = u.copy()
    with np.errstate(all="ignore"):
        for j in range(int(n_look.max(initial=0)) + 1):
            X = integ.step(X, q, D, h, loop.substeps, out).copy()
            kj = k + 1 + j
            q, R = law(loop, kj, X.T, y0, dy)
            if model[4] == 0.0:
                R[:, :3] = 0.0
            c = _codes(R, model[5], model[6])
            new = live & (c != 0)
            code[new], kfail[new] = c[new], kj[new]
            live &= (c == 0) & (j < n_look)
            if not live.any():
                break
    return code, kfail


def lookahead(
    loop: NominalLoop,
    k: NDArray,
    x: NDArray,
    u: NDArray,
    y0: NDArray,
    dy: NDArray,
    n_look: NDArray,
    verify_fallback: bool,
) -> tuple[NDArray, ...]:
    """:meth:`NominalLoop.lookahead <baselines.safety.lookahead.NominalLoop.lookahead>` on arrays: the fields
    of its :class:`~baselines.safety.lookahead.LookaheadResult` (``model_fallback`` all -1)."""
    U23, R = law(loop, k, x, y0, dy)
    code, kfail = np.zeros(k.shape[0], np.int64), np.full(k.shape[0], -1, np.int64)
    for mod in loop.models:
        c, kf = _rollout(loop, k, x, u, y0, dy, n_look, mod)
        new = (code == 0) & (c != 0)
        code[new], kfail[new] = c[new], kf[new]
    code_fb, kfb = np.zeros_like(code), np.full_like(kfail, -1)
    bad = np.flatnonzero(code != 0)
    if verify_fallback and bad.size:
        for mod in loop.models:
            c, kf = _rollout(loop, k[bad], x[bad], U23[bad], y0[bad], dy[bad], n_look[bad], mod)
            sel = (code_fb[bad] == 0) & (c != 0)
            code_fb[bad[sel]], kfb[bad[sel]] = c[sel], kf[sel]
    return U23, R, code, kfail, code_fb, kfb, np.full_like(kfail, -1)
