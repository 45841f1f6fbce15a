"""The model's kernels: eq. (5), one integrator step, the observation and the step outcome, in plain floats.

This module is the single statement of the model that everything else is built on:

* :func:`arm_accelerations` solves the equations of motion (5) of the arm for one state;
* :func:`dopri5_substep` is one fixed Dormand-Prince step of (5) (6 evaluations);
* :func:`observation` and :func:`step_outcome` are FunnelArm-v0's observation (with the output (6))
  and its reward and episode end;
* :data:`OBS_NAMES` and the ``IDX_*`` constants name the observation entries.

Every function takes and returns plain Python floats and uses only arithmetic and :mod:`math`, so that
the same code runs as Python in ``FunnelArm-v0``, is compiled unchanged by numba for the vector env's
``"numba"`` backend (:mod:`funnel_env.fast`) and is re-bound to numpy's ufuncs for arrays
(:func:`array_twin`, used by :mod:`funnel_env.dynamics`). The numpy backend of the vector env, which
arranges the same formulas for few numpy calls, is tested against these functions.

This module imports nothing but :mod:`math` (and numpy in :func:`array_twin`).
"""

from __future__ import annotations

import ast
import functools
import inspect
import math
import textwrap
import types
from collections.abc import Callable
from math import cos, sin
from typing import Any

__all__ = [
    "OBS_NAMES",
    "OBS_INDEX",
    "N_OBS",
    "BETA_COS_BOUND",
    "DP5_A",
    "DP5_B",
    "DP5_C",
    "DISTURBANCES_PER_STEP",
    "mass_matrix_entries",
    "generalized_forces",
    "arm_accelerations",
    "dopri5_substep",
    "observation",
    "step_outcome",
    "array_twin",
    "rebind",
    "inlined",
    "CALLS",
]

OBS_NAMES: tuple[str, ...] = (
    "t",
    "alpha",
    "beta",
    "alpha_dot",
    "beta_dot",
    "y",
    "y_dot",
    "y_ref",
    "y_ref_dot",
    "y_ref_ddot",
    "error",
    "error_dot",
    "funnel_ratio",
    "funnel_width",
    "beta_margin",
    "ref_y0",
    "ref_yf",
)
"""Names of the observation entries, in order."""

OBS_INDEX: dict[str, int] = {n: i for i, n in enumerate(OBS_NAMES)}
"""Index of each observation entry by name."""

N_OBS = len(OBS_NAMES)
"""Length of the observation (17)."""

# the indices by name, as module constants (numba folds them into the compiled loops)
IDX_T, IDX_ALPHA, IDX_BETA, IDX_ALPHA_DOT, IDX_BETA_DOT = 0, 1, 2, 3, 4
IDX_Y, IDX_Y_DOT, IDX_Y_REF, IDX_Y_REF_DOT, IDX_Y_REF_DDOT = 5, 6, 7, 8, 9
IDX_ERROR, IDX_ERROR_DOT, IDX_FUNNEL_RATIO, IDX_FUNNEL_WIDTH, IDX_BETA_MARGIN = 10, 11, 12, 13, 14
IDX_REF_Y0, IDX_REF_YF = 15, 16

BETA_COS_BOUND = 2.0 / 3.0
"""The set B = {beta : cos(beta) > 2/3} on which the relative degree 2 holds (Sec. 3)."""

# -- the Dormand-Prince 5(4) tableau (the one of scipy's RK45, checked against it in the tests) -----------
DP5_C: tuple[float, ...] = (0.0, 1 / 5, 3 / 10, 4 / 5, 8 / 9, 1.0)
"""Stage times c_i: 0, 1/5, 3/10, 4/5, 8/9, 1."""
DP5_A: tuple[tuple[float, ...], ...] = (
    (),
    (1 / 5,),
    (3 / 40, 9 / 40),
    (44 / 45, -56 / 15, 32 / 9),
    (19372 / 6561, -25360 / 2187, 64448 / 6561, -212 / 729),
    (9017 / 3168, -355 / 33, 46732 / 5247, 49 / 176, -5103 / 18656),
)
"""Stage coefficients a_ij (j < i)."""
DP5_B: tuple[float, ...] = (35 / 384, 0.0, 500 / 1113, 125 / 192, -2187 / 6784, 11 / 84)
"""Weights b_i of the fifth-order solution (the seventh, FSAL stage only serves the error estimate)."""
DISTURBANCES_PER_STEP = len(DP5_C) - 1
"""New disturbance values per integrator step: the first stage reuses the previous step's last time."""

_A21 = DP5_A[1][0]
_A31, _A32 = DP5_A[2]
_A41, _A42, _A43 = DP5_A[3]
_A51, _A52, _A53, _A54 = DP5_A[4]
_A61, _A62, _A63, _A64, _A65 = DP5_A[5]
_B1, _B2, _B3, _B4, _B5, _B6 = DP5_B


def mass_matrix_entries(k: float, b: float) -> tuple[float, float, float]:
    """The entries ``(m11, m12, m22)`` of the symmetric mass matrix M(beta) of eq. (5).

    ``M = k [[5/3 + cos b, 1/3 + cos(b)/2], [1/3 + cos(b)/2, 1/3]]`` with ``k = l**2 m`` (two uniform
    links of mass m and length l, inertia m l**2 / 12 each).
    """
    cb = cos(b)
    return k * (5.0 / 3.0 + cb), k * (1.0 / 3.0 + 0.5 * cb), k / 3.0


def generalized_forces(k: float, c: float, d: float, b: float, ad: float, bd: float) -> tuple[float, float]:
    """The generalised forces ``(f1, f2)`` of eq. (5) without the input torque.

    ``f1 = k/2 bd (2 ad + bd) sin b`` (Coriolis and centrifugal terms on the first joint) and
    ``f2 = -c b - d bd - k/2 ad**2 sin b`` (spring, damper and centrifugal term on the passive joint).
    """
    sb = sin(b)
    hk = 0.5 * k
    return hk * bd * (2.0 * ad + bd) * sb, -c * b - d * bd - hk * ad * ad * sb


def arm_accelerations(k: float, c: float, d: float, b: float, ad: float, bd: float, q: float) -> tuple[float, float]:
    """(alpha_ddot, beta_ddot): the equations of motion (5) solved for the accelerations.

    ``M(beta) (alpha_ddot, beta_ddot)^T = (f1 + q, f2)^T`` (:func:`mass_matrix_entries`,
    :func:`generalized_forces`), where ``q = u + d(t)`` is the total torque on the first link. With
    ``det M = k**2 (16 - 9 cos**2 b) / 36`` the inverse is ``M^{-1} = g [[1/3, -m12], [-m12, 5/3 + cos b]]``
    with ``g = 36 / (k (16 - 9 cos**2 b))`` and ``m12 = 1/3 + cos(b)/2``. The state enters through
    ``b = beta``, ``ad = alpha_dot``, ``bd = beta_dot`` (alpha itself does not).
    """
    f1, f2 = generalized_forces(k, c, d, b, ad, bd)
    F1 = f1 + q
    cb = cos(b)
    g = (36.0 / k) / (16.0 - 9.0 * cb * cb)
    m12 = 1.0 / 3.0 + 0.5 * cb  # entries of M / k
    return g * (F1 / 3.0 - m12 * f2), g * (-m12 * F1 + (5.0 / 3.0 + cb) * f2)


def dopri5_substep(
    k: float,
    c: float,
    d: float,
    a: float,
    b: float,
    ad: float,
    bd: float,
    q1: float,
    q2: float,
    q3: float,
    q4: float,
    q5: float,
    q6: float,
    h: float,
) -> tuple[float, float, float, float]:
    """One fixed Dormand-Prince step of length ``h`` of eq. (5) for one arm.

    ``k = l**2 m``, ``c``, ``d`` are the plant's constants, ``(a, b, ad, bd)`` the state
    ``(alpha, beta, alpha_dot, beta_dot)`` and ``q1 .. q6`` the total torques u + d(t) at the six stage
    times ``t + c_j h`` (:data:`DP5_C`). Returns the fifth-order solution at ``t + h``.
    """
    e1, f1 = arm_accelerations(k, c, d, b, ad, bd, q1)
    b2, ad2, bd2 = b + h * (_A21 * bd), ad + h * (_A21 * e1), bd + h * (_A21 * f1)
    e2, f2 = arm_accelerations(k, c, d, b2, ad2, bd2, q2)
    b3 = b + h * (_A31 * bd + _A32 * bd2)
    ad3 = ad + h * (_A31 * e1 + _A32 * e2)
    bd3 = bd + h * (_A31 * f1 + _A32 * f2)
    e3, f3 = arm_accelerations(k, c, d, b3, ad3, bd3, q3)
    b4 = b + h * (_A41 * bd + _A42 * bd2 + _A43 * bd3)
    ad4 = ad + h * (_A41 * e1 + _A42 * e2 + _A43 * e3)
    bd4 = bd + h * (_A41 * f1 + _A42 * f2 + _A43 * f3)
    e4, f4 = arm_accelerations(k, c, d, b4, ad4, bd4, q4)
    b5 = b + h * (_A51 * bd + _A52 * bd2 + _A53 * bd3 + _A54 * bd4)
    ad5 = ad + h * (_A51 * e1 + _A52 * e2 + _A53 * e3 + _A54 * e4)
    bd5 = bd + h * (_A51 * f1 + _A52 * f2 + _A53 * f3 + _A54 * f4)
    e5, f5 = arm_accelerations(k, c, d, b5, ad5, bd5, q5)
    b6 = b + h * (_A61 * bd + _A62 * bd2 + _A63 * bd3 + _A64 * bd4 + _A65 * bd5)
    ad6 = ad + h * (_A61 * e1 + _A62 * e2 + _A63 * e3 + _A64 * e4 + _A65 * e5)
    bd6 = bd + h * (_A61 * f1 + _A62 * f2 + _A63 * f3 + _A64 * f4 + _A65 * f5)
    e6, f6 = arm_accelerations(k, c, d, b6, ad6, bd6, q6)
    # the fifth-order solution (b_2 = 0: the second stage has no weight)
    return (
        a + h * (_B1 * ad + _B3 * ad3 + _B4 * ad4 + _B5 * ad5 + _B6 * ad6),
        b + h * (_B1 * bd + _B3 * bd3 + _B4 * bd4 + _B5 * bd5 + _B6 * bd6),
        ad + h * (_B1 * e1 + _B3 * e3 + _B4 * e4 + _B5 * e5 + _B6 * e6),
        bd + h * (_B1 * f1 + _B3 * f3 + _B4 * f4 + _B5 * f5 + _B6 * f6),
    )


def observation(
    t: float,
    a: float,
    b: float,
    ad: float,
    bd: float,
    sigma: float,
    yr: float,
    yrd: float,
    yrdd: float,
    width: float,
    y0: float,
    yf: float,
) -> tuple[float, ...]:
    """The 17 observation entries (:data:`OBS_NAMES`) from the state and the reference at ``t``.

    ``y = a + sigma b`` (eq. (6)); ``yr, yrd, yrdd`` are y_ref and its derivatives, ``width`` is
    1/phi0(t), ``y0, yf`` the reference's end points.
    """
    y = a + sigma * b
    yd = ad + sigma * bd
    err = y - yr
    return (t, a, b, ad, bd, y, yd, yr, yrd, yrdd, err, yd - yrd, err / width, width, cos(b) - BETA_COS_BOUND, y0, yf)


def step_outcome(
    ratio: float,
    margin: float,
    finite: bool,
    u: float,
    last_step: bool,
    terminate_on_violation: bool,
    u_max: float,
    alive: float,
    w_track: float,
    w_u: float,
    clip: float,
    pen: float,
) -> tuple[float, bool, bool]:
    """``(reward, terminated, truncated)`` of a step that applied ``u`` and reached ``|phi0 e| = ratio``.

    Terminated when the state is not ``finite``, when beta left B (``margin <= 0``) or, with
    ``terminate_on_violation``, when ``ratio >= 1``; truncated at the ``last_step`` otherwise. Reward
    ``alive - w_track min(ratio, clip)**2 - w_u (u/u_max)**2`` (ratio = clip if not finite), minus
    ``pen`` when terminated.
    """
    terminated = (not finite) or margin <= 0.0 or (terminate_on_violation and ratio >= 1.0)
    truncated = last_step and not terminated
    r = (ratio if ratio < clip else clip) if finite else clip
    un = u / u_max
    reward = alive - w_track * r * r - w_u * un * un - (pen if terminated else 0.0)
    return reward, terminated, truncated


def rebind(fn: Callable[..., Any], **names: Any) -> Callable[..., Any]:
    """The function ``fn`` with some of its global names bound to other objects: the same code.

    :func:`array_twin` binds ``sin`` and ``cos`` to numpy's ufuncs; :mod:`funnel_env.fast` binds the
    kernels that a kernel calls to their numba-compiled versions.
    """
    namespace = dict(fn.__globals__)
    namespace.update(names)
    new = types.FunctionType(fn.__code__, namespace, fn.__name__, fn.__defaults__, fn.__closure__)
    new.__doc__ = fn.__doc__
    new.__qualname__ = fn.__qualname__
    new.__module__ = fn.__module__
    return new


CALLS: dict[str, tuple[str, ...]] = {
    "mass_matrix_entries": (),
    "generalized_forces": (),
    "arm_accelerations": ("generalized_forces",),
    "dopri5_substep": ("arm_accelerations",),
    "observation": (),
    "step_outcome": (),
}
"""The kernels each kernel calls (which a re-binding must bind as well)."""


def array_twin(fn: Callable[..., Any]) -> Callable[..., Any]:
    """The kernel ``fn`` with ``sin`` and ``cos`` bound to numpy's ufuncs: the same code, for arrays.

    For the kernels that are arithmetic, ``sin``, ``cos`` and calls of other kernels (not
    :func:`step_outcome`, whose branches need scalars); the result broadcasts over array arguments.
    """
    import numpy as np

    callees = {name: array_twin(globals()[name]) for name in CALLS[fn.__name__]}
    return rebind(fn, sin=np.sin, cos=np.cos, **callees)


def _strip_docstring(body: list[ast.stmt]) -> list[ast.stmt]:
    return [st for st in body if not (isinstance(st, ast.Expr) and isinstance(st.value, ast.Constant))]


def _inlined_def(name: str) -> ast.FunctionDef:
    """The definition of kernel ``name`` with every call of another kernel replaced by that kernel's body."""
    fdef = ast.parse(textwrap.dedent(inspect.getsource(globals()[name]))).body[0]
    assert isinstance(fdef, ast.FunctionDef)  # noqa: S101
    out: list[ast.stmt] = []
    for n, st in enumerate(_strip_docstring(fdef.body)):
        call = st.value if isinstance(st, ast.Assign) else None
        if (
            isinstance(st, ast.Assign)
            and isinstance(call, ast.Call)
            and isinstance(call.func, ast.Name)
            and call.func.id in CALLS[name]
        ):
            stmts, value = _instantiate(_inlined_def(call.func.id), call.args, f"_{n}")
            out.extend(stmts)
            out.append(ast.Assign(targets=st.targets, value=value))
        else:
            out.append(st)
    fdef.body = out
    fdef.decorator_list = []
    return fdef


def _instantiate(fdef: ast.FunctionDef, args: list[ast.expr], suffix: str) -> tuple[list[ast.stmt], ast.expr]:
    """The body of the straight-line function ``fdef`` bound to the names ``args``, and its result."""
    params = [a.arg for a in fdef.args.args]
    if len(params) != len(args) or not all(isinstance(a, ast.Name) for a in args):
        raise ValueError(f"inlined: {fdef.name} must be called with {len(params)} plain names")
    *assigns, ret = _strip_docstring(fdef.body)
    if not isinstance(ret, ast.Return) or not all(isinstance(st, ast.Assign) for st in assigns):
        raise ValueError(f"inlined: {fdef.name} must be assignments and one return")
    local = {t.id for st in assigns for t in ast.walk(st) if isinstance(t, ast.Name) and isinstance(t.ctx, ast.Store)}
    rename = {p: a.id for p, a in zip(params, args, strict=True)}  # type: ignore[attr-defined]
    rename.update({v: v + suffix for v in local})

    class _Rename(ast.NodeTransformer):
        def visit_Name(self, node: ast.Name) -> ast.Name:
            return ast.copy_location(ast.Name(id=rename.get(node.id, node.id), ctx=node.ctx), node)

    assert ret.value is not None  # a kernel returns a value
    return [_Rename().visit(st) for st in assigns], _Rename().visit(ret.value)


def _localize_globals(fdef: ast.FunctionDef) -> None:
    """Read every module-level name that ``fdef`` uses more than once into a local first (fewer lookups)."""
    params = {a.arg for a in fdef.args.args}
    stored = {n.id for n in ast.walk(fdef) if isinstance(n, ast.Name) and isinstance(n.ctx, ast.Store)}
    loads = [n.id for n in ast.walk(fdef) if isinstance(n, ast.Name) and isinstance(n.ctx, ast.Load)]
    names = sorted({v for v in loads if v in globals() and v not in params | stored and loads.count(v) > 1})
    alias = {v: f"_local_{v}" for v in names}

    class _Alias(ast.NodeTransformer):
        def visit_Name(self, node: ast.Name) -> ast.Name:
            if isinstance(node.ctx, ast.Load) and node.id in alias:
                return ast.copy_location(ast.Name(id=alias[node.id], ctx=ast.Load()), node)
            return node

    body = [_Alias().visit(st) for st in fdef.body]
    prologue = [
        ast.Assign(targets=[ast.Name(id=alias[v], ctx=ast.Store())], value=ast.Name(id=v, ctx=ast.Load()))
        for v in names
    ]
    fdef.body = prologue + body


@functools.cache
def inlined(name: str) -> Callable[..., Any]:
    """The kernel ``name`` with the kernels it calls written into its body: the same code, fewer calls.

    Generated from the source of the kernels (:data:`CALLS`): each statement ``a, b = callee(x, y)``
    becomes the callee's statements with its parameters renamed to the arguments and its locals given a
    unique suffix, then ``a, b = <its return expression>``; the module-level constants and ``sin``,
    ``cos`` are read into locals once per call. The floating-point operations and their order are
    unchanged, so the result equals the kernel bit for bit (tested); pure-Python callers
    (``FunnelArm-v0``'s integrator) save the cost of the calls and of the global look-ups.
    """
    fdef = _inlined_def(name)
    _localize_globals(fdef)
    tree = ast.Module(body=[fdef], type_ignores=[])
    ast.fix_missing_locations(tree)
    namespace: dict[str, Any] = dict(globals())
    exec(compile(tree, filename=f"<kernels.inlined({name!r})>", mode="exec"), namespace)  # noqa: S102
    new = namespace[name]
    new.__doc__ = globals()[name].__doc__
    return new


assert math.isclose(sum(DP5_B), 1.0) and _B2 == 0.0  # noqa: S101 - the fifth-order weights skip stage 2
