"""The ``"numba"`` backend of the vector environment: the model's kernels, compiled.

:func:`~funnel_env.kernels.dopri5_substep` (one Dormand-Prince step of eq. (5) for one arm),
:func:`~funnel_env.kernels.observation` and :func:`~funnel_env.kernels.step_outcome` are the functions
that ``FunnelArm-v0`` runs; numba compiles them as they are (the kernels they call bound to their
compiled versions, :func:`~funnel_env.kernels.rebind`), and they are called in compiled loops over the
arms (:class:`NumbaBatchIntegrator`, :func:`observe_all`). There is no second statement of eq. (5), of
the observation or of the reward here: the numpy backend (:class:`~funnel_env.dynamics.BatchIntegrator`
and ``FunnelArmVectorEnv._observe``) and the single environment are what it is tested against (to
rounding; the integrator, with the same libm, bit for bit). Importing this module needs numba
(``pip install 'funnel-arm[fast]'``). The first numba env on a machine compiles the kernels and the loops
over the arms (about 2 s) and keeps them in numba's cache on disk (:mod:`funnel_env.jitcache`: one
generated module with their source, named by its hash, so that a change to any of them compiles afresh);
a later process loads them from there.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from funnel_env import kernels
from funnel_env.config import RewardWeights
from funnel_env.kernels import (
    DISTURBANCES_PER_STEP,
    IDX_BETA_MARGIN,
    IDX_ERROR,
    IDX_FUNNEL_RATIO,
    IDX_T,
    IDX_Y,
    IDX_Y_REF,
    N_OBS,
)

__all__ = ["NumbaBatchIntegrator", "observe_all", "compiled"]


_STRIDE = DISTURBANCES_PER_STEP
# the kernels the loops call, by these names; bound to their compiled versions by _compile_all
_substep, _observation, _step_outcome = kernels.dopri5_substep, kernels.observation, kernels.step_outcome


def _step(x, u, D, k, c, d, h, substeps, out):  # pragma: no cover - compiled
    for e in range(x.shape[1]):
        a, b, ad, bd = x[0, e], x[1, e], x[2, e], x[3, e]
        ue = u[e]
        for i in range(substeps):
            r = _STRIDE * i
            a, b, ad, bd = _substep(
                k[e],
                c[e],
                d[e],
                a,
                b,
                ad,
                bd,
                ue + D[r, e],
                ue + D[r + 1, e],
                ue + D[r + 2, e],
                ue + D[r + 3, e],
                ue + D[r + 4, e],
                ue + D[r + 5, e],
                h,
            )
        out[0, e], out[1, e], out[2, e], out[3, e] = a, b, ad, bd
    return out


def _observe_all(
    X, k, R, sig, y0, yf, dy, u, dt, n_steps, tov, u_max, alive, w_track, w_u, clip, pen, O, info, rew, term, trunc
):
    last = R.shape[1] - 1
    for e in range(X.shape[1]):
        a, b, ad, bd = X[0, e], X[1, e], X[2, e], X[3, e]
        ke, d_y, y_0 = k[e], dy[e], y0[e]
        j = ke if ke < last else last
        obs = _observation(
            ke * dt, a, b, ad, bd, sig[e], R[0, j] * d_y + y_0, R[1, j] * d_y, R[2, j] * d_y, R[3, j], y_0, yf[e]
        )
        (
            O[0, e],
            O[1, e],
            O[2, e],
            O[3, e],
            O[4, e],
            O[5, e],
            O[6, e],
            O[7, e],
            O[8, e],
            O[9, e],
            O[10, e],
            O[11, e],
            O[12, e],
            O[13, e],
            O[14, e],
            O[15, e],
            O[16, e],
        ) = obs  # fmt: skip  (unpacked: indexing the tuple in a loop is slower)
        ratio = abs(obs[IDX_FUNNEL_RATIO])
        info[0, e], info[1, e], info[2, e], info[3, e], info[4, e], info[5, e] = (
            obs[IDX_T],
            obs[IDX_Y],
            obs[IDX_Y_REF],
            obs[IDX_ERROR],
            obs[IDX_BETA_MARGIN],
            ratio,
        )
        rew[e], term[e], trunc[e] = _step_outcome(
            ratio,
            obs[IDX_BETA_MARGIN],
            math.isfinite(a + b + ad + bd),
            u[e],
            ke >= n_steps,
            tov,
            u_max,
            alive,
            w_track,
            w_u,
            clip,
            pen,
        )


_ALIASES = {"_substep": "dopri5_substep", "_observation": "observation", "_step_outcome": "step_outcome"}
"""The globals by which the loops call the kernels."""


def _compile_all() -> dict[str, object]:
    """Every kernel of :data:`funnel_env.kernels.CALLS` and the loops over the arms, compiled.

    From numba's cache on disk where it can (:func:`funnel_env.jitcache.cached_functions`: one generated module
    with the source of the kernels and the loops and the constants they read, named by its hash, so that a
    change to any of them compiles afresh); otherwise compiled in this process
    (:func:`funnel_env.jitcache.compile_in_memory`), the one-arm kernels without callees cached beside their
    module.
    """
    from funnel_env import jitcache

    names = list(kernels.CALLS)
    fns = [getattr(kernels, n) for n in names] + [_step, _observe_all]
    leaves = {n: {"cache": True} for n in names if not kernels.CALLS[n]}
    return jitcache.cached_functions("vector", fns, aliases=_ALIASES) or jitcache.compile_in_memory(
        fns, options=leaves, aliases=_ALIASES
    )


compiled: dict[str, Any] = _compile_all()
"""The compiled kernels by name (numba dispatchers; the first call of each loads it from the cache or compiles
it), and the loops over the arms (``_step``, ``_observe_all``)."""
_step_nb = compiled["_step"]
_observe_all_nb = compiled["_observe_all"]


def observe_all(
    X: NDArray,
    k: NDArray,
    R: NDArray,
    sig: NDArray,
    y0: NDArray,
    yf: NDArray,
    dy: NDArray,
    u: NDArray,
    *,
    dt: float,
    n_steps: int,
    terminate_on_violation: bool,
    u_max: float,
    reward: RewardWeights,
) -> tuple[NDArray, NDArray, NDArray, NDArray, NDArray]:
    """Observations, info rows, rewards, terminations and truncations of ``n`` arms after a step.

    :func:`~funnel_env.kernels.observation` and :func:`~funnel_env.kernels.step_outcome`, the kernels of
    the single environment, compiled and called for every arm. ``X`` (shape (4, n)) are the states, ``k``
    the step indices (time ``k dt``), ``R`` the table of the unit reference (p0, p1, p2) and the funnel
    width over ``k`` (clipped at its end; ``y_ref = y0 + p0 dy``, its derivatives ``p1 dy``, ``p2 dy``),
    ``sig``, ``y0``, ``yf``, ``dy`` each arm's sigma of eq. (6) and reference ends and ``yf - y0``, ``u`` the
    applied torques; the keywords are the environment's configuration. Returns the observations as rows
    (shape (17, n)); the rows (t, y, y_ref, error, beta_margin, |phi0 e|) for the infos; rewards;
    terminations; truncations.
    """
    n = X.shape[1]
    row_shapes = (k.shape, sig.shape, y0.shape, yf.shape, dy.shape, u.shape)
    if X.shape[0] != 4 or R.shape[0] != 4 or row_shapes != ((n,),) * 6:
        raise ValueError(
            f"observe_all: shapes do not fit: X {X.shape}, R {R.shape}, "
            f"k, sig, y0, yf, dy, u {list(row_shapes)} (each must be ({n},))"
        )
    O, info, rew = np.empty((N_OBS, n)), np.empty((6, n)), np.empty(n)
    term, trunc = np.empty(n, dtype=np.bool_), np.empty(n, dtype=np.bool_)
    w = reward
    _observe_all_nb(
        X,
        k,
        R,
        sig,
        y0,
        yf,
        dy,
        u,
        float(dt),
        int(n_steps),
        bool(terminate_on_violation),
        float(u_max),
        w.alive_bonus,
        w.tracking_weight,
        w.effort_weight,
        w.ratio_clip,
        w.termination_penalty,
        O,
        info,
        rew,
        term,
        trunc,
    )
    return O, info, rew, term, trunc


class NumbaBatchIntegrator:
    """Dormand-Prince steps of ``n`` arms with per-arm plants, compiled with numba.

    The interface of :class:`~funnel_env.dynamics.BatchIntegrator`; :func:`funnel_env.backends.batch_integrator`
    chooses between the two.

    Parameters
    ----------
    n : int
        Number of arms, >= 1.
    """

    name = "numba"
    """The backend's name in :data:`~funnel_env.backends.BACKENDS`."""

    def __init__(self, n: int) -> None:
        self.n = n
        self._k, self._c, self._d = np.ones((3, n))

    def set_plants(self, k: ArrayLike, c: ArrayLike, d: ArrayLike, idx: ArrayLike | None = None) -> None:
        """Set l**2 m, c and d of every arm (or of the arms ``idx``); scalars broadcast."""
        sel = slice(None) if idx is None else np.asarray(idx)
        self._k[sel], self._c[sel], self._d[sel] = k, c, d

    def step(self, x: NDArray, u: NDArray, D: NDArray, h: float, substeps: int, out: NDArray) -> NDArray:
        """Advance the states ``x`` (shape (4, n)) by ``substeps`` steps of ``h`` into ``out`` (shape (4, n)).

        ``u`` (shape (n,)) is the held torque and ``D`` the disturbance at the
        :func:`~funnel_env.dynamics.stage_times`, shape ``(1 + 5 substeps, n)``.

        Raises
        ------
        ValueError
            If a shape does not fit (the compiled loop does not check its indices).
        """
        n, rows = self.n, 1 + _STRIDE * substeps
        if x.shape != (4, n) or out.shape != (4, n) or u.shape != (n,) or D.shape != (rows, n) or substeps < 1:
            raise ValueError(
                f"need x, out of shape (4, {n}), u of shape ({n},), D of shape ({rows}, {n}) and substeps >= 1; got "
                f"{x.shape}, {out.shape}, {u.shape}, {D.shape} and {substeps}"
            )
        return _step_nb(x, u, D, self._k, self._c, self._d, float(h), int(substeps), out)
