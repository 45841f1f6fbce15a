"""The look-ahead's numba backend: its entry points, compiled once per process, cached on disk where it can.

The kernels (:mod:`~baselines.safety.lookahead.kernels`, :mod:`~baselines.safety.lookahead.lockstep`) take
the functions they call as arguments; the entry points below pass them. One definition serves both ways of
compiling (:mod:`funnel_env.jitcache`): the generated module cached on disk, where the function parameters
are removed and the functions called directly (which lets numba cache them), and the compile in memory,
where the entry points pass the compiled functions (when the cache is off or cannot be written). The
generated module is named by the hash of its text (the source of every function and the constants they
read): a change to any of them compiles afresh.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

from baselines.funnel import funnel_law_scalar
from baselines.safety.lookahead.kernels import (
    LoopArrays,
    Rows,
    Verdicts,
    _check_models,
    _rows,
    _search,
    lin_law,
    lin_law_cb,
    lookahead_row,
    violation_code,
)
from baselines.safety.lookahead.lockstep import _acc_lanes, _lane_start, _lanes_step, _lockstep
from funnel_env import kernels as arm_kernels
from funnel_env.kernels import dopri5_substep

if TYPE_CHECKING:  # read by the parallel entry point only when compiled (numba is optional)
    import numba

__all__ = ["LOOKAHEAD_BACKENDS", "THREADS_ENV", "resolve_backend", "resolve_threads"]

LOOKAHEAD_BACKENDS: tuple[str, ...] = ("auto", "numba", "numpy")
"""Backends of the look-ahead."""

THREADS_ENV = "FUNNEL_ARM_FILTER_THREADS"
"""Environment variable: the default number of threads of the look-ahead (1 when unset)."""

_MIN_ROWS_PER_THREAD = 32  # smaller batches (most searches) run in the calling thread: starting threads costs more


# -- the entry points (the compiled functions the loop calls) ------------------------------------------------
def rows_entry(K, X, U, Y0, DY, NL, M, first, T, cst, vf, U23, R, c, kf, cfb, kfb, mfb):
    """:func:`~baselines.safety.lookahead.kernels._rows` with its functions."""
    _rows(
        Rows(K, X, Y0, DY, NL),
        U,
        first,
        LoopArrays(M, T, cst),
        vf,
        Verdicts(U23, R, c, kf, cfb, kfb, mfb),
        funnel_law_scalar,
        dopri5_substep,
        lin_law,
        lookahead_row,
        violation_code,
        _check_models,
    )


def search_entry(K, X, G, order, Y0, DY, NL, M, first, T, cst, pick, ok, kk, km):
    """:func:`~baselines.safety.lookahead.kernels._search` with its functions."""
    _search(
        Rows(K, X, Y0, DY, NL),
        G,
        order,
        first,
        LoopArrays(M, T, cst),
        pick,
        ok,
        kk,
        km,
        funnel_law_scalar,
        dopri5_substep,
        lin_law,
        lookahead_row,
        violation_code,
        _check_models,
    )


def lock_entry(mode, K, X, C, order, Y0, DY, NL, M, T, cst, vf, U23, R, out, kk, km):
    """:func:`~baselines.safety.lookahead.lockstep._lockstep` on all rows, with its functions."""
    _lockstep(
        mode,
        0,
        K.shape[0],
        Rows(K, X, Y0, DY, NL),
        C,
        order,
        LoopArrays(M, T, cst),
        vf,
        U23,
        R,
        out,
        kk,
        km,
        funnel_law_scalar,
        _acc_lanes,
        lin_law,
        lin_law_cb,
        violation_code,
        _lanes_step,
        _lane_start,
    )


def lock_par(mode, K, X, C, order, Y0, DY, NL, M, T, cst, vf, U23, R, out, kk, km, block):
    """:func:`lock_entry` over blocks of ``block`` rows in numba's threads (compiled with ``parallel=True``)."""
    n = K.shape[0]
    nb = (n + block - 1) // block
    for ib in numba.prange(nb):
        lo = ib * block
        _lockstep(
            mode,
            lo,
            min(lo + block, n),
            Rows(K, X, Y0, DY, NL),
            C,
            order,
            LoopArrays(M, T, cst),
            vf,
            U23,
            R,
            out,
            kk,
            km,
            funnel_law_scalar,
            _acc_lanes,
            lin_law,
            lin_law_cb,
            violation_code,
            _lanes_step,
            _lane_start,
        )


def law_entry(K, X, Y0, DY, T, cst, U23, R):
    """(23)'s torque and ratios at each row's state (:func:`~baselines.safety.lookahead.kernels.lin_law`, as the
    look-ahead evaluates them at the observation), without a simulation."""
    for i in range(K.shape[0]):
        u23, r0, r1, r2, o, bm = lin_law(
            K[i], X[i, 0], X[i, 1], X[i, 2], X[i, 3], Y0[i], DY[i], T, cst, funnel_law_scalar
        )
        U23[i] = u23
        R[i, 0], R[i, 1], R[i, 2], R[i, 3], R[i, 4] = r0, r1, r2, o, bm


def lanes_entry(na, LP, LX, LS, LQ, h, nsub, W):
    """:func:`~baselines.safety.lookahead.lockstep._lanes_step` with its accelerations (for the tests)."""
    _lanes_step(na, LP, LX, LS, LQ, h, nsub, W, _acc_lanes)


_FUNCTIONS = (
    funnel_law_scalar,
    lin_law,
    lin_law_cb,
    violation_code,
    lookahead_row,
    _check_models,
    _rows,
    _search,
    _acc_lanes,
    _lanes_step,
    _lane_start,
    _lockstep,
    rows_entry,
    search_entry,
    lock_entry,
    lock_par,
    lanes_entry,
    law_entry,
)
"""The look-ahead's functions (after the env's one-arm kernels, :data:`funnel_env.kernels.CALLS`)."""
_BIND = {
    "law": "funnel_law_scalar",
    "substep": "dopri5_substep",
    "law_fn": "lin_law",
    "law_cb": "lin_law_cb",
    "row_fn": "lookahead_row",
    "viol": "violation_code",
    "models_fn": "_check_models",
    "acc": "_acc_lanes",
    "step_fn": "_lanes_step",
    "start_fn": "_lane_start",
}
"""The functions that the kernels' function parameters always receive (in the generated module the kernels read
them directly, so that numba can cache them: :func:`funnel_env.jitcache.module_source`)."""
_JIT = {"error_model": "numpy"}
_OPTIONS = {"lock_par": {"parallel": True}}
_NAMES = {
    "substep": "dopri5_substep",
    "acc": "_acc_lanes",
    "lanes": "lanes_entry",
    "rows": "rows_entry",
    "search": "search_entry",
    "lock": "lock_entry",
    "lock_par": "lock_par",
    "law": "law_entry",
}
"""The compiled functions the loop and the tests use, by their keys in :data:`_NUMBA`."""

_NUMBA: dict[str, Any] = {}
"""The compiled entry points of this process (filled by :func:`_build_numba`)."""


def _functions() -> list[Callable[..., Any]]:
    # every one-arm kernel, as funnel_env.fast has them (those the look-ahead never calls are never compiled)
    return [*(getattr(arm_kernels, n) for n in arm_kernels.CALLS), *_FUNCTIONS]


def _build_numba() -> Callable[..., None]:
    """Compile the look-ahead kernels with numba (once per process), from numba's cache on disk where it can.

    All with ``error_model="numpy"``: numba's default (``"python"``) tests every float division for a zero
    divisor to raise ``ZeroDivisionError``; without the test the results are the same IEEE operations, bit
    for bit (a zero divisor gives inf or NaN, which fails the check), and the kernel is about a quarter
    cheaper. The single-arm step (:func:`funnel_env.kernels.dopri5_substep` and its callees) is compiled
    here the same way from the env's own source (:data:`funnel_env.kernels.CALLS`), not duplicated.

    From the generated module (:func:`_compile_cached`), whose compiled code numba keeps on disk: a process
    after the first loads it in a fraction of a second instead of compiling for several seconds. Where the
    cache is off or cannot be written, the same functions are compiled in memory (:func:`_compile_in_memory`;
    the same floats, tested).
    """
    if "rows" not in _NUMBA:
        _NUMBA.update(_compile_cached() or _compile_in_memory())
    return _NUMBA["rows"]


def _compile_cached() -> dict[str, Any] | None:
    """The entry points from the generated module of :func:`funnel_env.jitcache.cached_functions` (None: cache
    off). In it the kernels' function parameters (:data:`_BIND`) are removed and the functions they always
    receive are called directly; the operations are the same."""
    from funnel_env import jitcache

    fns = jitcache.cached_functions("lookahead", _functions(), _JIT, _BIND, _OPTIONS)
    return None if fns is None else {key: fns[name] for key, name in _NAMES.items()}


def _compile_in_memory() -> dict[str, Any]:
    """The entry points compiled in this process, the functions passed as arguments (not cached on disk)."""
    from funnel_env import jitcache

    fns = jitcache.compile_in_memory(_functions(), _JIT, _OPTIONS)
    return {key: fns[name] for key, name in _NAMES.items()}


def _build_parallel() -> Callable[..., None]:
    """The lockstep kernel over blocks of rows in numba threads (:func:`lock_par`; compiled on first use).

    Sets ``OMP_WAIT_POLICY=passive`` unless it is set (numba's OpenMP threads then sleep between calls
    instead of spinning, which on a busy machine slowed the env step between two checks twofold).
    """
    os.environ.setdefault("OMP_WAIT_POLICY", "passive")
    _build_numba()
    return _NUMBA["lock_par"]


def resolve_threads(threads: Any) -> int:
    """The look-ahead's threads: ``threads``, else :data:`THREADS_ENV`, else 1; at most numba's thread count.

    Raises
    ------
    ValueError
        Naming ``threads`` (or the environment variable) if it is not an integer >= 1.
    """
    name, v = "threads", threads  # v: the argument, else the variable's text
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
    return min(int(v), numba.config.NUMBA_NUM_THREADS)  # type: ignore[attr-defined]  # set at numba's import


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
