"""Backends of the batched integrator: the compiled ``"numba"`` one, or plain ``"numpy"``.

Both advance ``N`` arms by one control period with the scheme of :func:`funnel_env.dynamics.dopri5_step`
(``substeps`` fixed Dormand-Prince steps, the torque held) and agree with it to rounding:

* ``"numba"``: :class:`funnel_env.fast.NumbaBatchIntegrator`, the kernel
  :func:`funnel_env.kernels.dopri5_substep` compiled and looped over the arms (needs
  ``pip install 'funnel-arm[fast]'``);
* ``"numpy"``: :class:`funnel_env.dynamics.BatchIntegrator`, the same formulas arranged for few numpy
  calls over buffers allocated once;
* ``"auto"`` takes numba when it is installed.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from funnel_env.dynamics import BatchIntegrator, stage_times
from funnel_env.kernels import DISTURBANCES_PER_STEP

__all__ = ["BACKENDS", "batch_integrator", "dopri5_step_batch"]

BACKENDS: tuple[str, ...] = ("auto", "numpy", "numba")
"""Backends of the batched integrator: numba's compiled kernel if installed, or numpy."""


def batch_integrator(n: int, backend: str = "auto") -> Any:
    """A batched Dormand-Prince integrator for ``n`` arms: ``set_plants(k, c, d, idx)``, ``step(...)``.

    Parameters
    ----------
    n : int
        Number of arms.
    backend : {"auto", "numpy", "numba"}
        See the module docstring. The returned object's ``name`` is the backend in use.

    Raises
    ------
    ValueError
        If ``backend`` is not one of :data:`BACKENDS`, or is ``"numba"`` and numba is not installed.
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {list(BACKENDS)}, got {backend!r}")
    if backend != "numpy":
        try:
            from funnel_env.fast import NumbaBatchIntegrator
        except ImportError as exc:
            if backend == "numba":
                raise ValueError(
                    f"backend='numba' needs the numba package ({exc}); pip install 'funnel-arm[fast]' or use "
                    "backend='numpy'"
                ) from None
        else:
            return NumbaBatchIntegrator(n)
    return BatchIntegrator(n)


_INTEGRATORS: dict[tuple[int, str], Any] = {}


def dopri5_step_batch(
    k: NDArray | float,
    c: NDArray | float,
    d: NDArray | float,
    x: NDArray,
    u: NDArray,
    disturbance: Callable[[NDArray], NDArray] | NDArray,
    t: NDArray | None,
    dt: float,
    substeps: int,
    backend: str = "numpy",
) -> NDArray:
    """Advance ``N`` arms by ``dt``: the batched twin of :func:`~funnel_env.dynamics.dopri5_step`.

    The same scheme (``substeps`` fixed Dormand-Prince steps, torque held) on the integrator of
    ``backend`` (:func:`batch_integrator`); the numpy backend reorders the operations, so it agrees
    with the single arm to rounding (about 1e-15), not bit for bit.

    Parameters
    ----------
    k, c, d : float or ndarray of shape (N,)
        Per-arm inertia scale l**2 m, spring constant and damping (arrays allow randomised plants).
    x : ndarray, shape (N, 4)
        States; a new array is returned.
    u : ndarray, shape (N,)
        Held torques.
    disturbance : callable or ndarray
        Either a map from the times, shape (N,), to the disturbance torques, shape (N,), or the
        disturbance torques already evaluated at the :func:`stage_times`, shape ``(1 + 5 substeps, N)``.
    t : ndarray of shape (N,), or None
        Start time of each arm's step (only used when ``disturbance`` is callable).
    dt : float
        Control period.
    substeps : int
        Integrator steps per control period.
    backend : {"numpy", "numba", "auto"}
        See :func:`batch_integrator`.

    Returns
    -------
    ndarray, shape (N, 4)
        The states at ``t + dt`` (the transpose of a C-contiguous ``(4, N)`` array).
    """
    x = np.asarray(x, dtype=float)
    n = x.shape[0]
    h = dt / substeps
    rows = 1 + DISTURBANCES_PER_STEP * substeps
    if callable(disturbance):
        t = np.broadcast_to(np.asarray(t, dtype=float), (n,))
        Q = np.empty((rows, n))
        for r, tr in enumerate(stage_times(t, dt, substeps)):
            Q[r] = disturbance(tr)
    else:
        Q = np.array(disturbance, dtype=float)
        if Q.shape != (rows, n):
            raise ValueError(f"disturbance array must have shape {(rows, n)}, got {Q.shape}")
    key = (n, backend)
    integ = _INTEGRATORS.get(key)
    if integ is None:
        if len(_INTEGRATORS) > 8:
            _INTEGRATORS.clear()
        integ = _INTEGRATORS[key] = batch_integrator(n, backend)
    integ.set_plants(k, c, d)
    u = np.broadcast_to(np.asarray(u, dtype=float), (n,))
    out = np.empty((4, n))
    return integ.step(np.ascontiguousarray(x.T), u, Q, h, substeps, out).T
