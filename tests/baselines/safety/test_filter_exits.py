"""The cheaper checks of the predictive and robust filters decide exactly as the full-window check.

The reference is the plain-Python look-ahead (:func:`baselines.safety.lookahead.lookahead_row` with the
uncompiled :func:`~baselines.funnel.funnel_law_scalar` and :func:`~funnel_env.dynamics.dopri5_substep`),
run on every model over the whole window with no shortcut. Against it, on random states (from episodes of
random agents of several strengths, so that many torques fail) and random candidate torques, for both
modes: the compiled check (the rows in lockstep, the default, and the row-by-row kernel; its own compiled
step, callees bound, early rejection) finds the same verdicts
and violation samples, so it never accepts a torque that the full-window check rejects; and the search,
which takes (23)'s verdict from the look-ahead instead of simulating it again, picks what it picks
without that shortcut.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import funnel_env  # noqa: F401
from baselines.funnel import funnel_law_scalar
from baselines.safety import make_filter
from baselines.safety.lookahead import lin_law, lookahead_row, resolve_backend
from funnel_env.dynamics import dopri5_substep
from funnel_env.env import OBS_INDEX
from funnel_env.vector import FunnelArmVectorEnv

pytestmark = pytest.mark.skipif(resolve_backend("auto") != "numba", reason="the compiled look-ahead needs numba")

SETTINGS = {"deadline": None, "suppress_health_check": [HealthCheck.too_slow, HealthCheck.function_scoped_fixture]}
_T, _Y0, _YF = OBS_INDEX["t"], OBS_INDEX["ref_y0"], OBS_INDEX["ref_yf"]
_X = slice(OBS_INDEX["alpha"], OBS_INDEX["beta_dot"] + 1)


@pytest.fixture(scope="module")
def pools():
    """Per scenario: its task and observations of random agents (torque scales 0.5, 2, 5 N m), unfiltered."""
    out = {}
    for scenario in ("random", "mismatch"):
        venv = FunnelArmVectorEnv(12, scenario=scenario)
        obs, _ = venv.reset(seed=7)
        rng = np.random.default_rng(3)
        scale = np.repeat([0.5, 2.0, 5.0], 4)[:, None]
        pool = []
        for step in range(venv.n_steps - 1):
            obs, *_ = venv.step(rng.uniform(-1.0, 1.0, (12, 1)) * scale)
            if step % 7 == 3:
                pool.append(obs.copy())
        out[scenario] = (venv.task, np.concatenate(pool))
    return out


def _full_window(filt, o, u):
    """Today's check with no shortcut, in plain Python: ``(code, k_fail, code_fallback, k_fail_fallback)``."""
    loop = filt.loop
    k = int(loop.step_index(o[None, _T])[0])
    n_look = int(loop.windows(np.array([k]), filt.window)[0])
    x, y0, dy = [float(v) for v in o[_X]], float(o[_Y0]), float(o[_YF] - o[_Y0])
    u23 = lin_law(k, *x, y0, dy, loop.table, loop.constants, funnel_law_scalar)[0]

    def models(uu, first):
        nm = loop.models.shape[0]
        for mm in range(nm):
            m = (first + mm) % nm
            c, kf = lookahead_row(
                k, *x, uu, y0, dy, n_look, loop.models[m], loop.table, loop.constants, funnel_law_scalar, dopri5_substep
            )
            if c != 0:
                return c, kf, m
        return 0, -1, 0

    c, kf, m = models(float(np.clip(u, -filt.task.u_max, filt.task.u_max)), 0)
    cf, kff = (0, -1) if c == 0 else models(u23, m)[:2]
    return c, kf, cf, kff, u23


CASES = st.tuples(
    st.sampled_from(["random", "mismatch"]),
    st.sampled_from(["predictive", "robust"]),
    st.sampled_from([None, 40]),
    st.lists(st.tuples(st.integers(0, 10**6), st.floats(-6.0, 6.0), st.booleans()), min_size=1, max_size=3),
)


@settings(max_examples=12, **SETTINGS)
@given(case=CASES)
def test_compiled_check_decides_as_the_full_window_check(pools, case):
    scenario, name, window, rows = case
    if scenario == "mismatch" and name == "robust" and window is None:
        window = 40  # 17 models in plain Python: keep the reference affordable
    task, pool = pools[scenario]
    filt = make_filter(name, task, window=window)
    o = pool[[i % pool.shape[0] for i, _, _ in rows]]
    u = np.array([float("nan") if own else v for _, v, own in rows])
    u = np.where(np.isnan(u), filt.check(o, np.zeros(o.shape[0])).u23, u)  # some candidates are (23)'s own torque
    assert filt.loop.lockstep
    r = filt.check(o, u)
    filt.loop.lockstep = False
    r_rows = filt.check(o, u)
    for i in range(o.shape[0]):
        c, kf, cf, kff, _ = _full_window(filt, o[i], u[i])
        for rr in (r, r_rows):
            assert (rr.code[i] == 0) == (c == 0), "an early exit changed the verdict"
            assert (int(rr.code[i]), int(rr.k_fail[i])) == (c, kf)
            assert (int(rr.code_fallback[i]), int(rr.k_fail_fallback[i])) == (cf, kff)


@settings(max_examples=10, **SETTINGS)
@given(
    scenario=st.sampled_from(["random", "mismatch"]),
    name=st.sampled_from(["predictive", "robust"]),
    seed=st.integers(0, 2**31 - 1),
)
def test_search_with_the_known_verdict_picks_as_without(pools, scenario, name, seed):
    task, pool = pools[scenario]
    filt = make_filter(name, task, window=60)
    rng = np.random.default_rng(seed)
    o = pool[rng.choice(pool.shape[0], 24, replace=False)]
    u = rng.uniform(-task.u_max, task.u_max, o.shape[0])
    r = filt.check(o, u)
    bad = np.flatnonzero((r.code != 0) & (r.code_fallback != 0))
    if not bad.size:
        return
    ob, u23 = o[bad], r.u23[bad]
    known = (r.k_fail_fallback[bad], r.model_fallback[bad])
    assert (known[1] >= 0).any() or name == "robust"
    got = filt.search_torques(ob, u23, known)
    want = filt.search_torques(ob, u23)
    np.testing.assert_array_equal(got[0], want[0])
    np.testing.assert_array_equal(got[1], want[1])


def test_certify_takes_the_known_verdict_and_decides_the_same(pools):
    task, pool = pools["random"]
    filt, plain = make_filter("predictive", task, window=60), make_filter("predictive", task, window=60)
    plain.search_torques = lambda obs, u23, known=None: type(plain).search_torques(plain, obs, u23)
    u = np.random.default_rng(0).uniform(-5.0, 5.0, (pool.shape[0], 1))
    a, ia = filt.certify(pool, u)
    b, ib = plain.certify(pool, u)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(ia, ib)
    np.testing.assert_array_equal(filt.last["verified"], plain.last["verified"])
    assert filt.exit_counts["searched"] > 0
    assert filt.exit_counts["search_known"] == filt.exit_counts["searched"]
