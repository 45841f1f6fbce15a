"""Byrnes-Isidori form: internal dynamics (11) against the full model (5), linearisation (12)-(17), Psi."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from funnel_env.dynamics import output, output_rate, state_derivative
from funnel_env.normal_form import internal_dynamics, internal_state, linearization
from funnel_env.params import PAPER_PARAMS, ArmParams

positive = st.floats(0.3, 4.0)
# beta well inside B, where the internal dynamics are regular (det = 1/3 - sigma m21 != 0 for s/l > 2/3)
states = st.tuples(st.floats(-2.0, 2.0), st.floats(-0.6, 0.6), st.floats(-3.0, 3.0), st.floats(-3.0, 3.0)).map(np.array)


@st.composite
def params(draw):
    l_ = draw(positive)
    return ArmParams(l=l_, m=draw(positive), c=draw(positive), d=draw(positive), s=draw(st.floats(0.75, 1.0)) * l_)


def _jacobian(fun, z, eps=1e-6):
    z = np.asarray(z, dtype=float)
    cols = [(fun(z + eps * e) - fun(z - eps * e)) / (2 * eps) for e in np.eye(z.size)]
    return np.stack(cols, axis=-1)


@settings(max_examples=40, deadline=None)
@given(p=params(), x=states, tau=st.floats(-5.0, 5.0))
def test_internal_dynamics_follow_from_equation_5(p, x, tau):
    """d eta/dt along the full model (chain rule, any torque) equals (11) evaluated at (eta, y_dot)."""
    eta_dot = _jacobian(lambda z: internal_state(p, z), x) @ state_derivative(p, x, tau)
    np.testing.assert_allclose(
        internal_dynamics(p, internal_state(p, x), output_rate(p, x)), eta_dot, rtol=1e-6, atol=1e-7
    )


@settings(max_examples=30, deadline=None)
@given(p=params())
def test_Q_P_are_the_jacobian_of_internal_dynamics(p):
    lin = linearization(p)
    J = _jacobian(lambda z: internal_dynamics(p, z[:2], z[2]), np.zeros(3))
    np.testing.assert_allclose(lin.Q, J[:, :2], rtol=1e-7, atol=1e-8)
    np.testing.assert_allclose(lin.P, J[:, 2], rtol=1e-7, atol=1e-8)
    lam = np.sort(np.linalg.eigvals(lin.Q).real)
    assert lin.lam1 < 0 < lin.lam2
    np.testing.assert_allclose([lin.lam1, lin.lam2], lam, rtol=1e-10)
    # eta_hat2 = w . eta with w a left eigenvector of Q for lam2, and p2 = w . P (13)
    w = np.array([-1.0, lin.lam2 * p.k / p.c]) / lin.D
    np.testing.assert_allclose(w @ lin.Q, lin.lam2 * w, rtol=1e-10, atol=1e-12)
    assert w @ lin.P == pytest.approx(lin.p2, rel=1e-12)
    assert lin.unstable_mode(np.array([0.3, -0.2])) == pytest.approx(w @ [0.3, -0.2], rel=1e-12)


@settings(max_examples=30, deadline=None)
@given(k=positive, c=positive, d=positive)
def test_design_closed_forms_for_s_equal_l(k, c, d):
    p = ArmParams(l=1.0, m=k, c=c, d=d, s=1.0)
    lin = linearization(p)
    np.testing.assert_allclose(lin.Q, [[0.0, -12.0], [-c / k, 12 * d / k]], rtol=1e-12)
    np.testing.assert_allclose(lin.P, [10.0, -10 * d / k], rtol=1e-12)
    root = 2 * np.sqrt((3 * d / k) ** 2 + 3 * c / k)
    assert lin.lam1 == pytest.approx(6 * d / k - root, rel=1e-10)
    assert lin.lam2 == pytest.approx(6 * d / k + root, rel=1e-10)
    assert lin.D == pytest.approx(k / c * (lin.lam1 - lin.lam2), rel=1e-12)
    assert lin.p2 == pytest.approx(-10 * (c + d * lin.lam2) / (lin.D * c), rel=1e-10)


def test_paper_values():
    lin = linearization(PAPER_PARAMS)
    assert lin.lam1 == pytest.approx(-2.274917, abs=1e-6)
    assert lin.lam2 == pytest.approx(5.274917, abs=1e-6)
    assert lin.D == pytest.approx(-7.549834, abs=1e-6)
    assert lin.p2 == pytest.approx(3.071232, abs=1e-6)


@settings(max_examples=30, deadline=None)
@given(x=states)
def test_psi_is_design_formula(x):
    p, lin = PAPER_PARAMS, linearization(PAPER_PARAMS)
    a, b, ad, bd = x
    psi = -lin.p2 * (a + b / 2) + (-b + lin.lam2 * p.k / p.c * ((1 / 3 + np.cos(b) / 2) * ad + bd / 3)) / lin.D
    assert float(lin.psi(x)) == pytest.approx(psi, rel=1e-12, abs=1e-13)


def test_psi_derivatives_linearise_the_true_rates():
    """Near 0, (16) matches the derivatives of Psi along the model; the error shrinks with the state size."""
    p, lin = PAPER_PARAMS, linearization(PAPER_PARAMS)
    direction = np.array([0.4, -0.7, 1.1, 0.5])
    errors = []
    for scale in (1e-2, 1e-3):
        x = scale * direction
        xd = state_derivative(p, x, 0.0)
        grad = _jacobian(lambda z: lin.psi(z), x, eps=1e-7)
        psi, y1, y2 = lin.psi_derivatives(x)
        assert float(psi) == pytest.approx(float(lin.psi(x)), rel=1e-15)
        true_rate = grad @ xd
        errors.append(abs(float(y1) - true_rate) / abs(true_rate))
        # y2 - lam2 y1 = lam2 p2 y_dot exactly as in (16)
        assert float(y2) == pytest.approx(
            lin.lam2 * float(y1) + lin.lam2 * lin.p2 * float(output_rate(p, x)), rel=1e-12
        )
        assert float(psi) + lin.p2 * float(output(p, x)) == pytest.approx(
            float(lin.unstable_mode(internal_state(p, x)))
        )
    assert errors[1] < 0.2 * errors[0] and errors[1] < 1e-3


@pytest.mark.parametrize("s", [0.0, 0.3, 0.6])
def test_linearization_rejects_stable_internal_dynamics(s):
    with pytest.raises(ValueError, match="s/l"):
        linearization(ArmParams(s=s))
