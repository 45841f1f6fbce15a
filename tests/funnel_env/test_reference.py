"""The degree-9 transition, the new reference (18)-(19), funnels and disturbances."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import quad, solve_ivp

from funnel_env.disturbances import (
    SumOfSines,
    constant_disturbance,
    no_disturbance,
    paper_disturbance,
    random_multisine,
)
from funnel_env.funnels import PAPER_FUNNELS, Funnel
from funnel_env.normal_form import linearization
from funnel_env.params import PAPER_PARAMS
from funnel_env.reference import PAPER_REFERENCE, NewReference, TransitionReference

LIN = linearization(PAPER_PARAMS)
PAPER_NEW = NewReference(PAPER_REFERENCE, LIN.lam2, LIN.p2)


@st.composite
def references(draw):
    t0 = draw(st.floats(0.0, 2.0))
    return TransitionReference(
        draw(st.floats(-1.0, 1.0)), draw(st.floats(-1.0, 1.0)), t0, t0 + draw(st.floats(0.5, 5.0))
    )


# ------------------------------------------------------------------------------------------------ transition
@settings(max_examples=30, deadline=None)
@given(r=references(), frac=st.floats(0.02, 0.98))
def test_transition_derivatives_match_finite_differences(r, frac):
    t = r.t0 + frac * (r.tf - r.t0)
    h = 1e-5 * (r.tf - r.t0)
    d = r.derivatives(np.array([t - h, t, t + h]), order=4)
    for k in range(1, 5):
        fd = (d[k - 1, 2] - d[k - 1, 0]) / (2 * h)
        scale = abs(r.yf - r.y0) / (r.tf - r.t0) ** k + 1e-12
        assert d[k, 1] == pytest.approx(fd, abs=1e-5 * scale * 10**k)
    np.testing.assert_allclose(r.scalar(t), d[:3, 1], rtol=1e-12, atol=1e-12 * abs(r.yf - r.y0) + 1e-300)


@settings(max_examples=30, deadline=None)
@given(r=references())
def test_transition_end_conditions_and_hold(r):
    dy = r.yf - r.y0
    T = r.tf - r.t0
    assert float(r(r.t0)) == r.y0 and float(r(r.tf)) == pytest.approx(r.yf, abs=1e-14)
    # the midpoint is the mean (p(tau) + p(1 - tau) = 1) and the transition is monotone (p' >= 0)
    assert float(r(r.t0 + T / 2)) == pytest.approx((r.y0 + r.yf) / 2, abs=1e-14)
    t = np.linspace(r.t0, r.tf, 201)
    assert np.all(np.diff(r(t)) * np.sign(dy) >= -1e-15)
    # held outside [t0, tf]: constant values and zero derivatives
    out = r.derivatives(np.array([r.t0 - 1.0, r.t0 - 1e-9, r.tf + 1e-9, r.tf + 7.0]), order=4)
    np.testing.assert_allclose(out[0], [r.y0, r.y0, r.yf, r.yf], atol=1e-14)
    np.testing.assert_array_equal(out[1:], 0.0)
    assert r.scalar(r.t0 - 1.0) == (r.y0, 0.0, 0.0) and r.scalar(r.tf + 1.0) == (r.yf, 0.0, 0.0)


@pytest.mark.parametrize("end", ["t0", "tf"])
def test_transition_derivatives_1_to_4_vanish_at_the_ends(end):
    """C^4 joins: approaching an end, the k-th derivative vanishes like eps**(5 - k) (k = 1..4), the 5th does not."""
    r = TransitionReference(0.2, 1.1, 0.5, 2.5)
    sign, t_end = (1.0, r.t0) if end == "t0" else (-1.0, r.tf)
    eps = np.array([1e-2, 5e-3])  # not smaller: the monomial form cancels near tau = 1
    d = r.derivatives(t_end + sign * eps, order=5)
    for k in range(1, 5):
        assert d[k, 0] != 0.0
        assert abs(d[k, 0] / d[k, 1]) == pytest.approx(2.0 ** (5 - k), rel=3e-2)
    assert abs(d[5, 0]) > 100.0 and abs(d[5, 1]) > 100.0  # the 5th derivative does not vanish


def test_transition_paper_values_and_validation():
    r = PAPER_REFERENCE
    assert (r.y0, r.yf, r.t0, r.tf) == (0.0, math.pi / 4, 0.0, 3.0)
    tau = 0.3
    poly = 126 * tau**5 - 420 * tau**6 + 540 * tau**7 - 315 * tau**8 + 70 * tau**9
    assert float(r(0.9)) == pytest.approx(poly * math.pi / 4, rel=1e-13)
    with pytest.raises(ValueError, match=r"TransitionReference\.tf"):
        TransitionReference(tf=0.0)
    with pytest.raises(ValueError, match=r"TransitionReference\.t0"):
        TransitionReference(t0=-1.0)
    with pytest.raises(ValueError, match=r"TransitionReference\.yf"):
        TransitionReference(yf=math.nan)
    with pytest.raises(ValueError, match="order"):
        r.derivatives(0.5, order=10)


# ------------------------------------------------------------------------------------------------ new reference
def test_new_reference_paper_check_value():
    assert float(PAPER_NEW(0.0)) == pytest.approx(-9.914086e-3, abs=5e-10)


def _quad_new_reference(nr: NewReference, t: float) -> float:
    """ybar_ref(t) = -lam p2 int_t^inf e^{-lam (s - t)} y_ref(s) ds, eq. (19), by adaptive quadrature."""
    r, lam = nr.reference, nr.lam
    upper = max(t, r.tf) + 40.0 / lam
    pts = [s for s in (r.t0, r.tf) if t < s < upper]
    val, _ = quad(lambda s: math.exp(-lam * (s - t)) * float(r(s)), t, upper, points=pts or None, limit=200)
    return -lam * nr.p2 * val


@settings(max_examples=15, deadline=None)
@given(r=references(), lam_T=st.floats(2.0, 40.0), p2=st.floats(-4.0, 4.0))
def test_new_reference_closed_form_equals_quadrature(r, lam_T, p2):
    """Over lam (tf - t0) >= 2 (paper: 15.8); below, the closed form cancels (see NewReference's docstring)."""
    nr = NewReference(r, lam_T / (r.tf - r.t0), p2)
    ts = np.array([0.0, r.t0, 0.5 * (r.t0 + r.tf), r.tf - 1e-3, r.tf, r.tf + 1.0])
    got = nr(ts)
    want = [_quad_new_reference(nr, float(t)) for t in ts]
    # the cancellation bound of NewReference's Notes, with a factor 10 of margin
    coeffs = np.array([0, 0, 0, 0, 0, 126, -420, 540, -315, 70], dtype=float)
    s_k = [np.abs(np.polynomial.polynomial.polyder(coeffs, k)).sum() for k in range(10)]
    bound = 1e-16 * abs(p2 * (r.yf - r.y0)) * max(s / lam_T**k for k, s in enumerate(s_k))
    np.testing.assert_allclose(got, want, rtol=1e-8, atol=10 * bound + 1e-14)


def test_new_reference_solves_18_and_is_bounded():
    nr = PAPER_NEW
    t = np.linspace(0.0, 12.0, 1201)
    yb, yb1, yb2 = nr.derivatives(t)
    yr = PAPER_REFERENCE.derivatives(t, 1)
    h = 1e-5
    fd1 = (nr(t + h) - nr(t - h)) / (2 * h)
    np.testing.assert_allclose(fd1, LIN.lam2 * yb + LIN.lam2 * LIN.p2 * yr[0], atol=1e-7)  # (18)
    np.testing.assert_allclose(yb1, fd1, atol=1e-7)
    fd2 = (nr.derivatives(t + h)[1] - nr.derivatives(t - h)[1]) / (2 * h)
    np.testing.assert_allclose(yb2, fd2, atol=1e-6)
    # bounded: |ybar| <= |p2| max|y_ref| (y_ref is monotone between y0 and yf), and held at -p2 yf after tf
    assert np.max(np.abs(yb)) <= abs(LIN.p2) * math.pi / 4 + 1e-12
    late = t >= PAPER_REFERENCE.tf
    np.testing.assert_allclose(yb[late], -LIN.p2 * math.pi / 4, rtol=1e-12)
    np.testing.assert_allclose(yb1[late], 0.0, atol=1e-12)


def test_new_reference_forward_integration_from_19_tracks_closed_form():
    """Integrating (18) forward from (19) reproduces ybar_ref over a short horizon (errors grow like e^{lam t})."""
    nr = PAPER_NEW
    sol = solve_ivp(
        lambda t, y: LIN.lam2 * y + LIN.lam2 * LIN.p2 * PAPER_REFERENCE(t),
        (0.0, 1.0),
        [float(nr(0.0))],
        rtol=1e-12,
        atol=1e-14,
        dense_output=True,
    )
    t = np.linspace(0.0, 1.0, 11)
    np.testing.assert_allclose(sol.sol(t)[0], nr(t), atol=1e-9)


def test_new_reference_rejects_stable_lambda():
    with pytest.raises(ValueError, match=r"NewReference\.lam"):
        NewReference(PAPER_REFERENCE, -1.0, 3.0)


# ------------------------------------------------------------------------------------------------ funnels
@settings(max_examples=40, deadline=None)
@given(a=st.floats(0.0, 100.0), b=st.floats(0.0, 3.0), c_f=st.floats(1e-3, 2.0), t=st.floats(0.0, 10.0))
def test_funnel_derivatives_match_finite_differences(a, b, c_f, t):
    f = Funnel(a, b, c_f)
    h = 1e-6
    phi, phid, phidd = f.derivatives(t)
    assert float(phi) == pytest.approx(1.0 / (a * math.exp(-b * t) + c_f), rel=1e-13)
    assert float(f.width(t)) == pytest.approx(1.0 / float(phi), rel=1e-13)
    scale = float(phi) ** 2 * (a * b + a * b * b + 1e-9) * (1 + 2 * a * b * float(phi))
    roundoff = 1e-15 / h  # relative rounding of the differenced values, amplified by 1/h
    fd1 = (float(f.phi(t + h)) - float(f.phi(t - h))) / (2 * h)
    assert float(phid) == pytest.approx(fd1, abs=1e-6 * scale + roundoff * float(phi))
    fd2 = (float(f.derivatives(t + h)[1]) - float(f.derivatives(t - h)[1])) / (2 * h)
    assert float(phidd) == pytest.approx(fd2, abs=1e-5 * scale * (1 + b) + roundoff * float(phid))
    assert f.scalar(t) == pytest.approx((float(phi), float(phid)), rel=1e-12, abs=1e-300)
    assert float(phid) >= 0.0  # the funnel narrows (phi grows)


def test_paper_funnels():
    phi0, phi1, phi2 = PAPER_FUNNELS
    assert (phi0.a, phi0.b, phi0.c_f) == (1.5, 0.8, 0.001) and phi1 == phi0
    assert (phi2.a, phi2.b, phi2.c_f) == (60.0, 0.2, 0.001)
    assert float(phi0.width(0.0)) == pytest.approx(1.501)
    assert float(phi0.phi(1e6)) == pytest.approx(1000.0)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"a": -1.0, "b": 0.8, "c_f": 0.001}, "a"),
        ({"a": 1.0, "b": -0.1, "c_f": 0.001}, "b"),
        ({"a": 1.0, "b": 0.8, "c_f": 0.0}, "c_f"),
        ({"a": 1.0, "b": 0.8, "c_f": -1.0}, "c_f"),
        ({"a": math.nan, "b": 0.8, "c_f": 0.001}, "a"),
        ({"a": 1.0, "b": math.inf, "c_f": 0.001}, "b"),
        ({"a": "1", "b": 0.8, "c_f": 0.001}, "a"),
    ],
)
def test_funnel_validation_names_the_field(kwargs, field):
    with pytest.raises(ValueError, match=rf"Funnel\.{field}\b"):
        Funnel(**kwargs)


# ------------------------------------------------------------------------------------------------ disturbances
def test_disturbances():
    d = paper_disturbance()
    t = np.linspace(0.0, 3.0, 31)
    want = 0.1 * np.sin(5 * t) + 0.2 * np.cos(8 * t)
    np.testing.assert_allclose(d.evaluate(t), want, rtol=1e-14, atol=1e-16)
    np.testing.assert_allclose([d(float(s)) for s in t], want, rtol=1e-14, atol=1e-16)
    assert d.bound == pytest.approx(0.3)
    assert no_disturbance()(1.3) == 0.0 and constant_disturbance(0.7)(5.0) == 0.7
    np.testing.assert_array_equal(constant_disturbance(0.7).evaluate(t), 0.7)
    with pytest.raises(ValueError, match="equal lengths"):
        SumOfSines(0.0, (1.0,), (), (1.0,))
    with pytest.raises(ValueError, match="finite"):
        SumOfSines(math.nan)


def test_random_multisine_is_seeded_and_bounded():
    a = random_multisine(np.random.default_rng(5))
    b = random_multisine(np.random.default_rng(5))
    c = random_multisine(np.random.default_rng(6))
    assert a == b and a != c
    assert len(a.freq) == 3 and all(1.0 <= w <= 10.0 for w in a.freq)
    t = np.linspace(0.0, 20.0, 4001)
    assert np.max(np.abs(a.evaluate(t))) <= a.bound <= 0.45
    with pytest.raises(ValueError, match="n_terms"):
        random_multisine(np.random.default_rng(0), n_terms=-1)
