"""The model's kernels (funnel_env.kernels) and what is derived from them: one statement of eq. (5)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import RK45

from baselines.policies import linear_model
from funnel_env import kernels
from funnel_env.dynamics import BatchIntegrator, accelerations, hf_gain, mass_matrix
from funnel_env.kernels import (
    DP5_A,
    DP5_B,
    DP5_C,
    OBS_INDEX,
    OBS_NAMES,
    arm_accelerations,
    array_twin,
    generalized_forces,
    mass_matrix_entries,
)
from funnel_env.params import PAPER_PARAMS, ArmParams


def test_tableau_literals_equal_scipys_rk45_bit_for_bit():
    assert DP5_C == tuple(float(v) for v in RK45.C)
    assert DP5_B == tuple(float(v) for v in RK45.B)
    assert DP5_A == tuple(tuple(float(v) for v in row[:i]) for i, row in enumerate(RK45.A))


def test_named_indices_match_obs_names():
    for name, i in OBS_INDEX.items():
        assert getattr(kernels, "IDX_" + name.upper()) == i
    assert kernels.N_OBS == len(OBS_NAMES) == 17


def test_accelerations_solve_eq5_with_the_mass_matrix_and_forces():
    rng = np.random.default_rng(0)
    for _ in range(50):
        k, c, d = rng.uniform(0.5, 2.0, 3)
        b, ad, bd, q = rng.uniform(-2, 2, 4)
        m11, m12, m22 = mass_matrix_entries(k, b)
        f1, f2 = generalized_forces(k, c, d, b, ad, bd)
        add, bdd = arm_accelerations(k, c, d, b, ad, bd, q)
        assert m11 * add + m12 * bdd == pytest.approx(f1 + q, rel=1e-12, abs=1e-12)
        assert m12 * add + m22 * bdd == pytest.approx(f2, rel=1e-12, abs=1e-12)


def test_array_twin_is_the_kernel_elementwise_bit_for_bit():
    rng = np.random.default_rng(1)
    b, ad, bd, q = rng.uniform(-2, 2, (4, 200))
    add, bdd = array_twin(arm_accelerations)(1.2, 0.9, 0.3, b, ad, bd, q)
    for i in range(200):
        assert (add[i], bdd[i]) == arm_accelerations(1.2, 0.9, 0.3, b[i], ad[i], bd[i], q[i])
    x = np.stack([np.zeros(200), b, ad, bd], axis=-1)
    p = ArmParams(l=1.0, m=1.2, c=0.9, d=0.3)
    np.testing.assert_array_equal(accelerations(p, x, q), np.stack([add, bdd], axis=-1))


def test_the_array_twin_does_not_change_the_kernel():
    array_twin(kernels.dopri5_substep)
    assert kernels.arm_accelerations.__globals__["sin"] is math.sin
    assert isinstance(arm_accelerations(1.0, 1.0, 0.25, 0.1, 0.2, 0.3, 0.4)[0], float)


def test_hf_gain_from_the_mass_matrix_equals_the_closed_form():
    b = np.linspace(-0.8, 0.8, 33)
    x = np.stack([np.zeros_like(b), b, np.zeros_like(b), np.zeros_like(b)], axis=-1)
    cb = np.cos(b)
    k = PAPER_PARAMS.k
    np.testing.assert_allclose(hf_gain(PAPER_PARAMS, x), 3 * (2 - 3 * cb) / (k * (16 - 9 * cb * cb)), rtol=1e-13)
    M = mass_matrix(PAPER_PARAMS, x)
    np.testing.assert_allclose(M[:, 0, 0], k * (5 / 3 + cb))


def test_linear_model_is_the_jacobian_of_the_kernel():
    p = ArmParams(l=1.1, m=1.3, c=0.7, d=0.4)
    A, B, C = linear_model(p)
    M0 = p.k * np.array([[8 / 3, 5 / 6], [5 / 6, 1 / 3]])
    Mi = np.linalg.inv(M0)
    np.testing.assert_allclose(A[2:, 1], Mi @ [0.0, -p.c], rtol=1e-13)
    np.testing.assert_allclose(A[2:, 3], Mi @ [0.0, -p.d], rtol=1e-13)
    np.testing.assert_array_equal(A[2:, [0, 2]], 0.0)
    np.testing.assert_allclose(B[2:, 0], Mi[:, 0], rtol=1e-13)
    np.testing.assert_array_equal(C, [[1.0, p.sigma, 0.0, 0.0]])


def test_numpy_backend_stage_derivative_equals_the_kernel():
    """The numpy backend arranges eq. (5) for few numpy calls: it must equal the kernel to rounding."""
    n = 600  # above the size where it takes cos from sin (both branches: |beta| up to 1.5)
    rng = np.random.default_rng(2)
    integ = BatchIntegrator(n)
    k, c, d = rng.uniform(0.5, 2.0, (3, n))
    integ.set_plants(k, c, d)
    x = rng.uniform(-1.5, 1.5, (4, n))
    q = rng.uniform(-5, 5, n)
    integ.K[0] = x
    integ._acc_into(integ._stages[0], q)
    for e in range(n):
        ref = arm_accelerations(k[e], c[e], d[e], x[1, e], x[2, e], x[3, e], q[e])
        np.testing.assert_allclose(integ.K[1, 2:4, e], ref, rtol=1e-12, atol=1e-12)
        np.testing.assert_array_equal(integ.K[1, 0:2, e], x[2:4, e])


@pytest.mark.parametrize("name", ["dopri5_substep", "arm_accelerations"])
def test_inlined_kernel_equals_the_kernel_bit_for_bit(name):
    fast = kernels.inlined(name)
    fn = getattr(kernels, name)
    rng = np.random.default_rng(7)
    n_args = fn.__code__.co_argcount
    for _ in range(500):
        args = [float(v) for v in rng.uniform(-2.0, 2.0, n_args)]
        args[0] = abs(args[0]) + 0.3  # k > 0
        assert fast(*args) == fn(*args)
    assert fast.__code__.co_names.count("arm_accelerations") == 0
    assert "generalized_forces" not in fast.__code__.co_names


def test_the_single_env_integrates_with_the_inlined_step():
    from funnel_env import dynamics

    assert dynamics._substep is kernels.inlined("dopri5_substep")
