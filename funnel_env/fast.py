"""The ``"numba"`` backend of the batched integrator: the single environment's step, compiled.

:func:`~funnel_env.dynamics.dopri5_substep` (one Dormand-Prince step of one arm in plain floats, the
function that ``FunnelArm-v0`` runs) is compiled by numba as it is, and called in a compiled loop over
the arms. There is no second statement of eq. (5) here: the numpy backend
(:class:`~funnel_env.dynamics.BatchIntegrator`) and the scalar environment are what it is tested
against (to rounding; with the same libm, bit for bit). Importing this module needs numba
(``pip install 'funnel-arm[fast]'``): importing numba takes about 0.8 s and the first step about 0.7 s more
(the compiled step of one arm is cached on disk beside ``dynamics.py``; the loop over the arms is
compiled in each process, so that it always calls the current step).
"""

from __future__ import annotations

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

from funnel_env.dynamics import DISTURBANCES_PER_STEP, dopri5_substep

__all__ = ["NumbaBatchIntegrator"]

_substep = numba.njit(cache=True)(dopri5_substep)
_STRIDE = DISTURBANCES_PER_STEP


@numba.njit(cache=False)  # not cached: the cache would not see a change of dopri5_substep in dynamics.py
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


class NumbaBatchIntegrator:
    """Dormand-Prince steps of ``n`` arms with per-arm plants, compiled with numba.

    The interface of :class:`~funnel_env.dynamics.BatchIntegrator`.

    Parameters
    ----------
    n : int
        Number of arms, >= 1.
    """

    name = "numba"
    """The backend's name in :data:`~funnel_env.dynamics.BACKENDS`."""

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
        """
        return _step(x, u, D, self._k, self._c, self._d, float(h), int(substeps), out)
