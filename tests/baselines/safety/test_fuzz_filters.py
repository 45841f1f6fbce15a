"""Fuzz the safety filters' Python API (hypothesis): constructors, ``certify`` and ``Shield``.

Every case ends in success or a clean ``ValueError``, never another exception and never a non-finite
torque; a rejected call leaves the filter usable (the next valid call gives the same answer as a fresh
filter's). The number of cases per target is its ``max_examples``.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import funnel_env  # noqa: F401
from baselines.safety import FILTERS, Shield, make_filter
from funnel_env.vector import FunnelArmVectorEnv

pytestmark = pytest.mark.slow  # most tests of this file take more than a few seconds

FUZZ = {"deadline": None, "suppress_health_check": [HealthCheck.too_slow, HealthCheck.function_scoped_fixture]}
WEIRD = st.sampled_from(
    [None, True, False, 0, -1, 1, 2, 1.5, 0.5, math.nan, math.inf, -math.inf, 1e308, 10**7, "abc", "1", [1], {}, 1j]
)


@pytest.fixture(scope="module")
def states():
    """A few observations of ``paper`` (steps of a random agent) and the env's task."""
    venv = FunnelArmVectorEnv(4, scenario="paper", horizon=0.5)
    obs, _ = venv.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(5):
        obs, *_ = venv.step(rng.uniform(-2, 2, (4, 1)))
    return venv.task, obs


CTOR = st.fixed_dictionaries(
    {},
    optional={
        "window": st.one_of(st.integers(0, 20), WEIRD),
        "margin": st.one_of(st.floats(0.5, 1.0), WEIRD),
        "beta_min": st.one_of(st.floats(0.0, 0.3), WEIRD),
        "search": st.one_of(st.sampled_from([0, 2, 5]), WEIRD, st.integers(10**6, 10**9)),
        "backend": st.sampled_from(["auto", "numpy", "numba", "gpu", 3]),
        "ratio_bound": st.one_of(st.floats(0.1, 1.0), WEIRD),
    },
)


@settings(max_examples=60, **FUZZ)
@given(name=st.sampled_from(sorted(FILTERS)), kwargs=CTOR)
def test_filter_constructors_accept_or_name_the_argument(states, name, kwargs):
    task, obs = states
    try:
        filt = make_filter(name, task, **kwargs)
    except ValueError as e:
        assert str(e) and "\n" not in str(e)
        return
    except TypeError as e:  # an argument this filter does not take
        assert "unexpected keyword" in str(e)
        return
    out, inter = filt.certify(obs, np.zeros((obs.shape[0], 1)))
    assert np.isfinite(out).all() and inter.dtype == bool


BAD_VALUES = st.sampled_from([math.nan, math.inf, -math.inf, 1e308, -1e308, 0.0, 1e-300])


def _built(name: str, task):
    """The shield (predictive, window 10) or the filter called ``name`` (window 10 where it has one)."""
    if name == "shield":
        return Shield(task, safety_filter="predictive", window=10)
    return make_filter(name, task) if name == "threshold" else make_filter(name, task, window=10)


@settings(max_examples=80, **FUZZ)
@given(
    name=st.sampled_from(sorted(FILTERS) + ["shield"]),
    row=st.integers(0, 3),
    col=st.integers(0, 16),
    value=BAD_VALUES,
    action=st.one_of(st.floats(-10, 10), BAD_VALUES, st.sampled_from(["x", None, [1, 2]])),
)
def test_certify_never_returns_a_non_finite_torque(states, name, row, col, value, action):
    task, obs = states
    filt = _built(name, task)
    o = obs.copy()
    o[row, col] = value
    a = [[action] for _ in range(o.shape[0])]
    call = filt if name == "shield" else filt.certify
    try:
        out, _ = call(o, a)
    except ValueError as e:
        assert str(e) and "\n" not in str(e)
    else:
        assert np.isfinite(np.asarray(out, dtype=float)).all()
    # still usable, and answering as a fresh filter does
    good = np.zeros((obs.shape[0], 1))
    fresh = _built(name, task)
    got = (filt if name == "shield" else filt.certify)(obs, good)[0]
    want = (fresh if name == "shield" else fresh.certify)(obs, good)[0]
    np.testing.assert_array_equal(got, want)
