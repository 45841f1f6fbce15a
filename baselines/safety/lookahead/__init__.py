"""The look-ahead of the predictive filters: the nominal closed loop of controller (23), checked ahead.

For a torque ``u`` at an observation, :meth:`NominalLoop.lookahead` answers: if ``u`` is held over the
next control step and (23) acts from then on, do all funnels and B hold on the nominal model (and on any
further models: plant vertices, constant disturbances) until the end of the window? What it knows, what it
checks and its backends: the docs page *How the predictive filter checks a torque* (``docs/filter-internals.md``).

=========================  ========================================================================
:mod:`.loop`               :class:`NominalLoop` (the tabulated loop, the check and the search) and
                           :class:`LookaheadResult`
:mod:`.kernels`            the plain-float functions row by row: (23), the check, one row's simulation
:mod:`.lockstep`           the rows in lockstep (the numba backend's default)
:mod:`.compiled`           the numba entry points, compiled once per process and cached on disk
:mod:`.numpy_backend`      the same check as numpy arrays (for when numba is absent)
=========================  ========================================================================
"""

# the private names are those the filters and the tests reach (the kernels' state and builders, the range check)
from baselines.safety.lookahead.compiled import _MIN_ROWS_PER_THREAD as _MIN_ROWS_PER_THREAD
from baselines.safety.lookahead.compiled import _NUMBA as _NUMBA
from baselines.safety.lookahead.compiled import LOOKAHEAD_BACKENDS, THREADS_ENV, resolve_backend, resolve_threads
from baselines.safety.lookahead.compiled import _build_numba as _build_numba
from baselines.safety.lookahead.compiled import _compile_cached as _compile_cached
from baselines.safety.lookahead.compiled import _compile_in_memory as _compile_in_memory
from baselines.safety.lookahead.kernels import REASONS, lin_law, lin_law_cb, lookahead_row, violation_code
from baselines.safety.lookahead.loop import LookaheadResult, NominalLoop
from baselines.safety.lookahead.loop import _in_range as _in_range

__all__ = [
    "REASONS",
    "LOOKAHEAD_BACKENDS",
    "LookaheadResult",
    "NominalLoop",
    "lin_law",
    "violation_code",
    "lookahead_row",
    "resolve_backend",
    "resolve_threads",
    "THREADS_ENV",
    "lin_law_cb",
]
