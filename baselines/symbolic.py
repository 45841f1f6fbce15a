"""The env's integrator step written symbolically for CasADi: the model of the oracle and of the MPC.

:func:`funnel_env.kernels.dopri5_substep` is plain arithmetic with ``sin`` and ``cos``; re-bound to
CasADi's ``sin`` and ``cos`` (:func:`funnel_env.kernels.rebind`) the same code builds a CasADi
expression of one fixed Dormand-Prince step of eq. (5). :func:`control_step` chains ``substeps`` of
them over one control period exactly as :func:`funnel_env.dynamics.dopri5_step` does (the torque held,
the disturbance given at the integrator's stage times), so a trajectory computed with it is the
trajectory of ``FunnelArm-v0`` (to rounding; tested to 1e-12), not an approximation of it.

CasADi is an optional extra (``pip install "funnel-arm[opt]"``); it is imported inside the functions.
"""

from __future__ import annotations

import contextlib
import functools
import signal
import threading
from collections.abc import Iterator
from typing import Any

from funnel_env import kernels
from funnel_env.extras import require_extra

__all__ = ["casadi", "keep_interrupts", "symbolic_substep", "control_step", "step_function", "N_STAGE_TIMES"]


def casadi() -> Any:
    """The ``casadi`` module; a missing install ends in one line naming the ``opt`` extra."""
    require_extra("casadi", what="the oracle and the MPC")
    import casadi as ca

    return ca


@contextlib.contextmanager
def keep_interrupts() -> Iterator[None]:
    """Raise ``KeyboardInterrupt`` after a block in which a Ctrl-C (SIGINT) arrived.

    CasADi checks for signals while IPOPT iterates, catches the ``KeyboardInterrupt`` that Python's handler
    raises there and only logs it (``WARNING("KeyboardInterruptException")``), so a Ctrl-C during a solve would
    be lost and an MPC episode would go on. Around each solve, this records the signal (and still calls the
    previous handler) and raises ``KeyboardInterrupt`` once the solver has returned. Outside the main thread,
    or where SIGINT is ignored or left to the system's default, it does nothing.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.getsignal(signal.SIGINT)
    if not callable(previous):  # SIG_IGN, SIG_DFL or not set from Python
        yield
        return
    arrived: list[int] = []

    def handler(signum: int, frame: Any) -> None:
        arrived.append(signum)
        previous(signum, frame)

    signal.signal(signal.SIGINT, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
    if arrived:
        raise KeyboardInterrupt("interrupted during a CasADi solve")


@functools.cache
def _rebound() -> Any:
    """:func:`funnel_env.kernels.dopri5_substep` with ``sin``, ``cos`` (and its callees) bound to CasADi's."""
    ca = casadi()
    gf = kernels.rebind(kernels.generalized_forces, sin=ca.sin, cos=ca.cos)
    acc = kernels.rebind(kernels.arm_accelerations, sin=ca.sin, cos=ca.cos, generalized_forces=gf)
    return kernels.rebind(kernels.dopri5_substep, sin=ca.sin, cos=ca.cos, arm_accelerations=acc)


def symbolic_substep(k: Any, c: Any, d: Any, x: Any, q: Any, h: Any) -> tuple[Any, Any, Any, Any]:
    """One Dormand-Prince step of eq. (5) on CasADi expressions (or numbers).

    Parameters
    ----------
    k, c, d : float or casadi expression
        The plant's ``k = l**2 m``, spring and damper constants.
    x : sequence of 4
        The state ``(alpha, beta, alpha_dot, beta_dot)``.
    q : sequence of 6
        The total torques ``u + d(t)`` at the six stage times ``t + c_j h``
        (:data:`funnel_env.kernels.DP5_C`).
    h : float
        Step length in s.

    Returns
    -------
    tuple of 4
        The fifth-order solution at ``t + h`` (:func:`funnel_env.kernels.dopri5_substep`, the same code).
    """
    return _rebound()(k, c, d, x[0], x[1], x[2], x[3], q[0], q[1], q[2], q[3], q[4], q[5], h)


N_STAGE_TIMES = kernels.DISTURBANCES_PER_STEP
"""Disturbance values per substep beyond the first time (5); a control step needs ``1 + 5 substeps``."""


def control_step(k: Any, c: Any, d: Any, x: Any, u: Any, dist: Any, dt: float, substeps: int) -> list[Any]:
    """One control period of ``FunnelArm-v0``: ``substeps`` Dormand-Prince steps with ``u`` held.

    ``dist`` holds the disturbance at :func:`funnel_env.dynamics.stage_times` of the step (length
    ``1 + 5 substeps``: the step's start time, then the five new stage times of each substep), as
    :func:`funnel_env.dynamics.dopri5_step` calls it. Returns the state after ``dt`` as a list of 4.
    """
    h = dt / substeps
    xs = list(x)
    q6 = u + dist[0]
    for i in range(substeps):
        base = 1 + N_STAGE_TIMES * i
        q = [q6] + [u + dist[base + j] for j in range(N_STAGE_TIMES)]
        q6 = q[5]
        xs = list(symbolic_substep(k, c, d, xs, q, h))
    return xs


def step_function(dt: float, substeps: int) -> Any:
    """The CasADi ``Function`` ``F(x[4], u, dist[1 + 5 substeps], p[3]) -> x_next[4]`` with ``p = (k, c, d)``.

    Built from SX expressions (:func:`control_step`); call it on SX or MX arguments, or numbers.
    """
    ca = casadi()
    x = ca.SX.sym("x", 4)
    u = ca.SX.sym("u")
    dist = ca.SX.sym("dist", 1 + N_STAGE_TIMES * substeps)
    p = ca.SX.sym("p", 3)
    xn = control_step(
        p[0], p[1], p[2], [x[i] for i in range(4)], u, [dist[i] for i in range(dist.numel())], dt, substeps
    )
    return ca.Function("arm_step", [x, u, dist, p], [ca.vertcat(*xn)], ["x", "u", "dist", "p"], ["x_next"])
