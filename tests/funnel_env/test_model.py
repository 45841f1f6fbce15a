"""The arm model (5)-(6) against an independent sympy Lagrangian derivation, its energy balance, Gamma and B."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

from funnel_env.disturbances import paper_disturbance
from funnel_env.dynamics import (
    accelerations,
    beta_margin,
    energy,
    forces,
    hf_gain,
    in_B,
    mass_matrix,
    output,
    output_rate,
    state_derivative,
)
from funnel_env.params import PAPER_PARAMS, ArmParams

BETA_B = math.acos(2.0 / 3.0)  # B = {|beta| < acos(2/3)} on (-pi, pi)

positive = st.floats(0.2, 5.0)
states = st.tuples(st.floats(-3.0, 3.0), st.floats(-0.8, 0.8), st.floats(-5.0, 5.0), st.floats(-5.0, 5.0)).map(np.array)


@st.composite
def params(draw, s_min: float = 0.0):
    l_ = draw(positive)
    return ArmParams(l=l_, m=draw(positive), c=draw(positive), d=draw(positive), s=draw(st.floats(s_min, 1.0)) * l_)


# ------------------------------------------------------------------------------------------------ sympy derivation
sp = None  # sympy, imported by the fixture (tests that need it are skipped without it)


@pytest.fixture(scope="module")
def lagrangian():
    """M(q), f(q, q_dot) and T + V from the Lagrangian of two uniform rods in a horizontal plane (docs: Model)."""
    global sp
    sp = pytest.importorskip("sympy", reason="needs sympy (the dev extra): pip install 'funnel-arm[dev]'")
    a, b, ad, bd, add, bdd = sp.symbols("alpha beta alpha_dot beta_dot alpha_ddot beta_ddot", real=True)
    l_, m, c, d = sp.symbols("l m c d", positive=True)
    q, qd, qdd = [a, b], [ad, bd], [add, bdd]
    inertia = m * l_**2 / 12
    # centres of mass of link 1 (angle alpha) and link 2 (angle alpha + beta, hinged at the tip of link 1)
    r1 = sp.Matrix([l_ / 2 * sp.cos(a), l_ / 2 * sp.sin(a)])
    r2 = sp.Matrix([l_ * sp.cos(a) + l_ / 2 * sp.cos(a + b), l_ * sp.sin(a) + l_ / 2 * sp.sin(a + b)])

    def ddt(expr):
        return sum(
            sp.diff(expr, qi) * qdi + sp.diff(expr, qdi) * qddi for qi, qdi, qddi in zip(q, qd, qdd, strict=True)
        )

    v1 = r1.jacobian(q) * sp.Matrix(qd)
    v2 = r2.jacobian(q) * sp.Matrix(qd)
    T = m / 2 * (v1.dot(v1) + v2.dot(v2)) + inertia / 2 * (ad**2 + (ad + bd) ** 2)
    V = c * b**2 / 2
    R = d * bd**2 / 2  # Rayleigh dissipation of the passive damper
    lhs = sp.Matrix(
        [
            ddt(sp.diff(T, qdi)) - sp.diff(T, qi) + sp.diff(V, qi) + sp.diff(R, qdi)
            for qi, qdi in zip(q, qd, strict=True)
        ]
    )
    M = sp.simplify(lhs.jacobian(qdd))
    f = sp.simplify(-lhs.subs({add: 0, bdd: 0}))  # M q_ddot = f + (1, 0)^T tau
    args = (l_, m, c, d, a, b, ad, bd)
    return {
        "symbols": args,
        "M": M,
        "f": f,
        "M_fn": sp.lambdify(args, M, "numpy"),
        "f_fn": sp.lambdify(args, f, "numpy"),
        "E_fn": sp.lambdify(args, T + V, "numpy"),
    }


@pytest.mark.slow
def test_sympy_mass_matrix_is_design_formula(lagrangian):
    l_, m, c, d, a, b, ad, bd = lagrangian["symbols"]
    k = l_**2 * m
    M_design = k * sp.Matrix(
        [
            [sp.Rational(5, 3) + sp.cos(b), sp.Rational(1, 3) + sp.cos(b) / 2],
            [sp.Rational(1, 3) + sp.cos(b) / 2, sp.Rational(1, 3)],
        ]
    )
    f_design = sp.Matrix([k / 2 * bd * (2 * ad + bd) * sp.sin(b), -c * b - d * bd - k / 2 * ad**2 * sp.sin(b)])
    assert sp.simplify(lagrangian["M"] - M_design) == sp.zeros(2, 2)
    assert sp.simplify(lagrangian["f"] - f_design) == sp.zeros(2, 1)


@pytest.mark.slow
@settings(max_examples=40, deadline=None)
@given(p=params(), x=states)
def test_mass_matrix_forces_energy_match_lagrangian(lagrangian, p, x):
    args = (p.l, p.m, p.c, p.d, *x)
    np.testing.assert_allclose(mass_matrix(p, x), np.asarray(lagrangian["M_fn"](*args), dtype=float), rtol=1e-12)
    f_ref = np.asarray(lagrangian["f_fn"](*args), dtype=float).ravel()
    np.testing.assert_allclose(forces(p, x), f_ref, rtol=1e-12, atol=1e-12 * (1 + np.abs(f_ref).max()))
    assert energy(p, x) == pytest.approx(float(lagrangian["E_fn"](*args)), rel=1e-12, abs=1e-14)


@settings(max_examples=40, deadline=None)
@given(p=params(), x=states, tau=st.floats(-10.0, 10.0))
def test_accelerations_solve_equation_5(p, x, tau):
    acc = accelerations(p, x, tau)
    rhs = forces(p, x) + np.array([tau, 0.0])
    np.testing.assert_allclose(mass_matrix(p, x) @ acc, rhs, rtol=1e-10, atol=1e-10)
    xd = state_derivative(p, x, tau)
    np.testing.assert_array_equal(xd[:2], x[2:])
    np.testing.assert_array_equal(xd[2:], acc)


def test_model_functions_broadcast_over_batches():
    rng = np.random.default_rng(0)
    x = rng.uniform(-0.5, 0.5, size=(3, 5, 4))
    tau = rng.uniform(-1, 1, size=(3, 5))
    p = PAPER_PARAMS
    assert mass_matrix(p, x).shape == (3, 5, 2, 2)
    assert forces(p, x).shape == accelerations(p, x, tau).shape == (3, 5, 2)
    assert state_derivative(p, x, tau).shape == (3, 5, 4)
    for fn in (energy, output, output_rate, lambda p, x: hf_gain(p, x)):
        assert fn(p, x).shape == (3, 5)
    np.testing.assert_allclose(accelerations(p, x, tau)[1, 2], accelerations(p, x[1, 2], tau[1, 2]), rtol=1e-15)
    with pytest.raises(ValueError, match="last axis of length 4"):
        energy(p, np.zeros(3))


# ------------------------------------------------------------------------------------------------ energy balance
@pytest.mark.parametrize("p", [PAPER_PARAMS, ArmParams(l=0.7, m=1.8, c=2.5, d=0.6, s=0.5)])
def test_energy_balance_along_trajectories(p):
    """E(T) - E(0) equals the integral of the power (u + d) alpha_dot - d_damp beta_dot**2 (held random torques)."""
    rng = np.random.default_rng(7)
    dist = paper_disturbance()
    x = np.array([0.0, 0.1, 0.3, -0.5])
    work = 0.0
    e0 = float(energy(p, x))
    for k in range(20):  # 20 control intervals of 0.05 s, torque held
        u = rng.uniform(-2.0, 2.0)

        def rhs(t, z, u=u):
            tau = u + dist(t)
            xd = state_derivative(p, z[:4], tau)
            return np.append(xd, tau * z[2] - p.d * z[3] ** 2)

        sol = solve_ivp(rhs, (0.05 * k, 0.05 * (k + 1)), np.append(x, 0.0), method="DOP853", rtol=1e-12, atol=1e-14)
        x, work = sol.y[:4, -1], work + sol.y[4, -1]
    delta = float(energy(p, x)) - e0
    assert abs(delta) > 1e-2  # a real exchange of energy happened
    assert delta == pytest.approx(work, abs=1e-9)


def test_energy_decays_without_input():
    """Unforced, the damper only dissipates: E is non-increasing, and with zero angular momentum it decays."""
    p = PAPER_PARAMS
    sol = solve_ivp(
        lambda t, x: state_derivative(p, x, 0.0), (0, 10), [0.0, 0.3, 0.0, 0.0], rtol=1e-10, atol=1e-12, max_step=0.05
    )
    e = energy(p, sol.y.T)
    assert np.all(np.diff(e) <= 1e-9) and e[-1] < 0.2 * e[0]
    momentum = (mass_matrix(p, sol.y.T) @ sol.y.T[:, 2:, None])[:, 0, 0]  # first row of M q_dot is conserved
    np.testing.assert_allclose(momentum, 0.0, atol=1e-8)


# ---------------------------------------------------------------------------------------- Gamma, B, relative degree
def test_gamma_negative_exactly_on_B():
    beta = np.linspace(-np.pi, np.pi, 20001, endpoint=False)
    beta = np.concatenate([beta, [BETA_B - 1e-9, BETA_B + 1e-9, -BETA_B - 1e-9, -BETA_B + 1e-9]])
    x = np.zeros(beta.shape + (4,))
    x[:, 1] = beta
    x[:, 2:] = np.random.default_rng(0).normal(size=(beta.size, 2))  # Gamma does not depend on the velocities
    gamma = hf_gain(PAPER_PARAMS, x)
    inside = np.cos(beta) > 2.0 / 3.0
    np.testing.assert_array_equal(gamma < 0.0, inside)
    np.testing.assert_array_equal(in_B(x), inside)
    np.testing.assert_allclose(beta_margin(x), np.cos(beta) - 2.0 / 3.0, rtol=0, atol=0)
    cb = np.cos(beta)
    np.testing.assert_allclose(
        gamma, 3 * (2 - 3 * cb) / (16 - 9 * cb**2), rtol=1e-12, atol=1e-15
    )  # eq. (5), see the docs, Model; k = 1


@settings(max_examples=30, deadline=None)
@given(p=params(), x=states)
def test_gamma_is_output_row_times_inverse_mass(p, x):
    gamma = [1.0, p.sigma] @ np.linalg.solve(mass_matrix(p, x), [1.0, 0.0])
    assert hf_gain(p, x) == pytest.approx(gamma, rel=1e-10, abs=1e-12)


@pytest.mark.slow
def test_relative_degree_two_symbolic(lagrangian):
    """L_g h = 0 and L_g L_f h = Gamma for h = alpha + beta/2, with f, g from the Lagrangian (s = l)."""
    l_, m, c, d, a, b, ad, bd = lagrangian["symbols"]
    M, f = lagrangian["M"], lagrangian["f"]
    x = sp.Matrix([a, b, ad, bd])
    Minv = M.inv()
    fx = sp.Matrix([ad, bd]).col_join(Minv * f)
    gx = sp.Matrix([0, 0]).col_join(Minv * sp.Matrix([1, 0]))
    h = a + b / 2

    def lie(vec, fun):
        return (sp.Matrix([fun]).jacobian(x) * vec)[0]

    assert sp.simplify(lie(gx, h)) == 0
    gamma = 3 * (2 - 3 * sp.cos(b)) / (l_**2 * m * (16 - 9 * sp.cos(b) ** 2))
    assert sp.simplify(lie(gx, lie(fx, h)) - gamma) == 0


@settings(max_examples=25, deadline=None)
@given(p=params(), x=states)
def test_relative_degree_two_numeric(p, x):
    """With g = x_dot(u=1) - x_dot(u=0): grad(y) . g = 0, grad(y_dot) . g = Gamma (central differences)."""
    g = state_derivative(p, x, 1.0) - state_derivative(p, x, 0.0)
    eps = 1e-6
    grad_y = np.array([(output(p, x + eps * e) - output(p, x - eps * e)) / (2 * eps) for e in np.eye(4)])
    grad_yd = np.array([(output_rate(p, x + eps * e) - output_rate(p, x - eps * e)) / (2 * eps) for e in np.eye(4)])
    assert abs(grad_y @ g) < 1e-8
    assert grad_yd @ g == pytest.approx(float(hf_gain(p, x)), rel=1e-6, abs=1e-9)
    # and y_dot is the Lie derivative of y along f
    f = state_derivative(p, x, 0.0)
    assert grad_y @ f == pytest.approx(float(output_rate(p, x)), rel=1e-8, abs=1e-9)


# ------------------------------------------------------------------------------------------------ ArmParams
@pytest.mark.parametrize("field", ["l", "m", "c", "d"])
@pytest.mark.parametrize("value", [0.0, -1.0, math.nan, math.inf, "x"])
def test_arm_params_reject_bad_fields(field, value):
    with pytest.raises(ValueError, match=rf"ArmParams\.{field}"):
        ArmParams(**{field: value})


@pytest.mark.parametrize("s", [-0.1, 1.5, math.nan])
def test_arm_params_reject_s_outside_0_l(s):
    with pytest.raises(ValueError, match=r"ArmParams\.s"):
        ArmParams(s=s)


def test_arm_params_paper_values_and_replace():
    p = PAPER_PARAMS
    assert (p.l, p.m, p.c, p.d, p.s, p.k, p.sigma) == (1.0, 1.0, 1.0, 0.25, 1.0, 1.0, 0.5)
    q = p.replace(m=2.0, l=2.0, s=1.0)
    assert q.k == 8.0 and q.sigma == pytest.approx(1 / 3) and p.m == 1.0
    with pytest.raises(ValueError, match=r"ArmParams\.c"):
        p.replace(c=-1.0)
