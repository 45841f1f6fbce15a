"""The integrator: the Dormand-Prince tableau, its order, the stage times and the batch backends."""

from __future__ import annotations

import math
import sys

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from funnel_env.backends import BACKENDS, batch_integrator
from funnel_env.disturbances import paper_disturbance
from funnel_env.dynamics import (
    DP5_A,
    DP5_B,
    DP5_C,
    BatchIntegrator,
    dopri5_step,
    dopri5_substep,
    stage_time_grid,
    stage_times,
    state_derivative,
)
from funnel_env.params import PAPER_PARAMS
from tests.conftest import require


def test_tableau_satisfies_the_order_conditions_up_to_five():
    """The 17 conditions of order <= 5 for an explicit Runge-Kutta method (Butcher), exactly to rounding."""
    s = len(DP5_B)
    A = np.zeros((s, s))
    for i, row in enumerate(DP5_A):
        A[i, : len(row)] = row
    b, c = np.array(DP5_B), np.array(DP5_C)
    assert np.allclose(A.sum(axis=1), c, atol=1e-15)  # row sums are the stage times
    Ac, Ac2, Ac3 = A @ c, A @ c**2, A @ c**3
    conditions = {
        "b": (b.sum(), 1.0),
        "bc": (b @ c, 1 / 2),
        "bc2": (b @ c**2, 1 / 3),
        "bAc": (b @ Ac, 1 / 6),
        "bc3": (b @ c**3, 1 / 4),
        "bcAc": (b @ (c * Ac), 1 / 8),
        "bAc2": (b @ Ac2, 1 / 12),
        "bAAc": (b @ (A @ Ac), 1 / 24),
        "bc4": (b @ c**4, 1 / 5),
        "bc2Ac": (b @ (c**2 * Ac), 1 / 10),
        "bAc_2": (b @ Ac**2, 1 / 20),
        "bcAc2": (b @ (c * Ac2), 1 / 15),
        "bAc3": (b @ Ac3, 1 / 20),
        "bcAAc": (b @ (c * (A @ Ac)), 1 / 30),
        "bAcAc": (b @ (A @ (c * Ac)), 1 / 40),
        "bAAc2": (b @ (A @ Ac2), 1 / 60),
        "bAAAc": (b @ (A @ (A @ Ac)), 1 / 120),
    }
    for name, (got, want) in conditions.items():
        assert got == pytest.approx(want, abs=1e-14), name


def test_the_step_converges_at_fifth_order():
    """Halving h divides the error at t = 0.64 s by about 2**5 = 32 (torque held, paper disturbance)."""
    p, dist = PAPER_PARAMS, paper_disturbance()
    x0, u, T = (0.1, -0.2, 0.5, 1.0), 1.5, 0.64
    ref = solve_ivp(
        lambda t, z: state_derivative(p, z, u + dist(t)), (0, T), x0, method="DOP853", rtol=1e-13, atol=1e-15
    )
    errors = []
    for n in (16, 32, 64):  # h = 0.04, 0.02, 0.01 (measured ratios 30.7 and 32.1)
        x = dopri5_step(p, x0, u, dist, 0.0, T, n)
        errors.append(float(np.max(np.abs(np.array(x) - ref.y[:, -1]))))
    ratios = [errors[0] / errors[1], errors[1] / errors[2]]
    assert all(24 < r < 40 for r in ratios), (errors, ratios)


def test_stage_times_are_t_plus_c_h_and_the_first_stage_reuses_the_last():
    times = stage_times(1.0, 0.01, 2)
    assert len(times) == 1 + 5 * 2
    want = [1.0] + [1.0 + i * 0.005 + cj * 0.005 for i in range(2) for cj in DP5_C[1:]]
    assert times == pytest.approx(want, abs=1e-15)
    assert DP5_C[0] == 0.0 and DP5_C[-1] == 1.0


def test_dopri5_step_calls_the_disturbance_at_the_stage_times():
    seen: list[float] = []

    def dist(t: float) -> float:
        seen.append(t)
        return math.sin(t)

    dopri5_step(PAPER_PARAMS, (0.0, 0.0, 0.0, 0.0), 0.3, dist, 0.2, 0.01, 3)
    assert seen == stage_times(0.2, 0.01, 3)


def _random_batch(n: int, seed: int):
    rng = np.random.default_rng(seed)
    x = rng.uniform(-1.0, 1.0, (4, n)) * np.array([1.0, 0.8, 3.0, 3.0])[:, None]
    k, c, d = (rng.uniform(0.8, 1.2, n) * v for v in (PAPER_PARAMS.k, PAPER_PARAMS.c, PAPER_PARAMS.d))
    u, D = rng.uniform(-5, 5, n), rng.normal(0.0, 0.5, (11, n))
    return x, k, c, d, u, D


@pytest.mark.parametrize("backend", ["numpy", "numba"])
def test_each_backend_is_dopri5_substep_on_every_arm(backend):
    if backend == "numba":
        require("fast")
    n, h = 9, 0.005
    x, k, c, d, u, D = _random_batch(n, 3)
    integ = batch_integrator(n, backend)
    assert integ.name == backend
    integ.set_plants(k, c, d)
    out = integ.step(x, u, D, h, 2, np.empty((4, n)))
    for e in range(n):
        xe = tuple(x[:, e])
        for i in range(2):
            q = u[e] + D[5 * i : 5 * i + 6, e]
            xe = dopri5_substep(k[e], c[e], d[e], *xe, *q, h)
        if backend == "numba":  # the same function on the same floats and libm
            assert tuple(out[:, e]) == xe
        else:
            assert np.max(np.abs(out[:, e] - xe)) <= 1e-14
    # set_plants with idx changes only those arms
    integ.set_plants(2.0, 3.0, 0.5, idx=[0])
    out2 = integ.step(x, u, D, h, 2, np.empty((4, n)))
    assert np.array_equal(out2[:, 1:], out[:, 1:]) and not np.array_equal(out2[:, 0], out[:, 0])


def test_numpy_backend_refuses_an_out_it_could_not_write_through():
    x, k, c, d, u, D = _random_batch(3, 1)
    integ = batch_integrator(3, "numpy")
    with pytest.raises(ValueError, match=r"out must be a C-contiguous array of shape \(4, 3\)"):
        integ.step(x, u, D[:6], 0.01, 1, np.empty((3, 4)).T)


def test_numba_backend_checks_shapes_before_its_unchecked_loop():
    require("fast")
    x, k, c, d, u, D = _random_batch(3, 1)
    integ = batch_integrator(3, "numba")
    out = np.empty((4, 3))
    with pytest.raises(ValueError, match=r"D of shape \(6, 3\)"):
        integ.step(x, u, D, 0.01, 1, out)  # D has the rows of 2 substeps
    with pytest.raises(ValueError, match=r"u of shape \(3,\)"):
        integ.step(x, u[:2], D[:6], 0.01, 1, out)
    assert np.all(np.isfinite(integ.step(x, u, D[:6], 0.01, 1, out)))


def test_backend_names_are_checked():
    assert BACKENDS == ("auto", "numpy", "numba")
    with pytest.raises(ValueError, match=r"backend must be one of \['auto', 'numpy', 'numba'\], got 'cuda'"):
        batch_integrator(4, "cuda")
    assert isinstance(batch_integrator(4, "numpy"), BatchIntegrator)


def test_auto_takes_numba_when_installed_and_numpy_without_it(monkeypatch):
    try:
        import numba  # noqa: F401

        assert batch_integrator(4, "auto").name == "numba"
    except ImportError:  # pragma: no cover
        assert batch_integrator(4, "auto").name == "numpy"
    monkeypatch.setitem(sys.modules, "numba", None)  # as if numba were not installed
    monkeypatch.delitem(sys.modules, "funnel_env.fast", raising=False)
    assert batch_integrator(4, "auto").name == "numpy"
    with pytest.raises(ValueError, match=r"backend='numba' needs the numba package.*funnel-arm\[fast\]"):
        batch_integrator(4, "numba")


def test_stage_time_grid_is_stage_times_of_every_step_bit_for_bit():
    for dt, substeps in ((0.01, 1), (0.01, 3), (0.02, 2)):
        grid = stage_time_grid(40, dt, substeps)
        assert grid.shape == (40, 1 + 5 * substeps)
        for k in range(40):
            assert grid[k].tolist() == stage_times(k * dt, dt, substeps)
