"""The lockstep look-ahead (rows advancing together) gives exactly what the row-by-row kernel gives.

Three levels, each compared for equality of floats or integers (never to a tolerance):

* one control step of many lanes (:func:`baselines.safety.lookahead._lanes_step`) against the env's own
  Dormand-Prince step (:func:`funnel_env.kernels.dopri5_substep`, compiled and in plain Python), for
  random plants, torques and states inside and far outside B, with one and two substeps;
* the whole check (:meth:`NominalLoop.lookahead`) and the search (:meth:`NominalLoop.search`) against the
  row-by-row kernel (``lockstep = False``), on states of filtered and unfiltered random agents, for the
  predictive and the robust mode (17 models on ``mismatch``), windows to the horizon and of 40 steps;
* the same with the rows split over two numba threads.

The decisions of the row-by-row kernel against the plain-Python full-window check: ``test_filter_exits.py``.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import funnel_env  # noqa: F401
from baselines.safety import lookahead as la
from baselines.safety import make_filter
from funnel_env.dynamics import dopri5_substep
from funnel_env.env import OBS_INDEX
from funnel_env.vector import FunnelArmVectorEnv

pytestmark = pytest.mark.skipif(
    la.resolve_backend("auto") != "numba",
    reason="the lockstep look-ahead needs the fast extra (numba): pip install 'funnel-arm[fast]'",
)

_T, _Y0, _YF = OBS_INDEX["t"], OBS_INDEX["ref_y0"], OBS_INDEX["ref_yf"]
_X = slice(OBS_INDEX["alpha"], OBS_INDEX["beta_dot"] + 1)
FIELDS = ("u23", "ratios", "code", "k_fail", "code_fallback", "k_fail_fallback", "model_fallback")


@pytest.mark.parametrize("nsub", [1, 2])
def test_lanes_step_is_the_envs_step_bit_for_bit(nsub):
    la._build_numba()
    lanes, sub = la._NUMBA["lanes"], la._NUMBA["substep"]
    rng = np.random.default_rng(nsub)
    n = 300
    plants = np.column_stack([rng.uniform(0.05, 3.0, n), rng.uniform(0.5, 20.0, n), rng.uniform(0.0, 2.0, n)])
    X = np.vstack([rng.uniform(-2, 2, n), rng.uniform(-3.5, 3.5, n), rng.uniform(-30, 30, n), rng.uniform(-30, 30, n)])
    X[:, :100] *= 0.05  # near rest, where the benchmark's checks spend their time
    Q = rng.uniform(-6, 6, n)
    h = 0.01 / nsub
    LP = np.vstack([36.0 / plants[:, 0], 0.5 * plants[:, 0], plants[:, 1], plants[:, 2]])
    LX = X.copy()
    LS = np.array([[math.sin(b) for b in X[1]], [math.cos(b) for b in X[1]]])
    W = np.empty((29, n))
    want = X.copy()
    for _ in range(3):
        lanes(n, LP, LX, LS, Q, h, nsub, W)
        for s in range(n):
            x = tuple(want[:, s])
            for _ in range(nsub):
                x = sub(*plants[s], *x, *([Q[s]] * 6), h)
            want[:, s] = x
        np.testing.assert_array_equal(LX, want)
        np.testing.assert_array_equal(LS, [[math.sin(b) for b in want[1]], [math.cos(b) for b in want[1]]])
    for s in range(0, n, 37):  # and the env's plain-Python step
        x = tuple(X[:, s])
        for _ in range(3 * nsub):
            x = dopri5_substep(*plants[s], *x, *([Q[s]] * 6), h)
        assert x == tuple(LX[:, s])


@pytest.fixture(scope="module")
def pools():
    """Per scenario: observations of random agents behind the predictive filter and unfiltered (0.5, 2, 5 N m)."""
    out = {}
    for scenario in ("random", "mismatch"):
        venv = FunnelArmVectorEnv(24, scenario=scenario)
        filt = make_filter("predictive", venv.task)
        obs, _ = venv.reset(seed=11)
        rng = np.random.default_rng(5)
        scale = np.repeat([5.0, 5.0, 0.5, 2.0, 5.0, 5.0], 4)[:, None]
        filtered = np.arange(24) < 8
        pool = []
        for step in range(venv.n_steps - 1):
            a = rng.uniform(-1.0, 1.0, (24, 1)) * scale
            a[filtered] = filt.certify(obs[filtered], a[filtered])[0]
            obs, *_ = venv.step(a)
            if step % 9 == 2:
                pool.append(obs.copy())
        out[scenario] = (venv.task, np.concatenate(pool))
    return out


def _check(loop, o, u, window, verify_fallback=True):
    k = loop.step_index(o[:, _T])
    return loop.lookahead(k, o[:, _X], u, o[:, _Y0], o[:, _YF], loop.windows(k, window), verify_fallback)


def _search(loop, o, grid, window, known):
    k = loop.step_index(o[:, _T])
    return loop.search(k, o[:, _X], grid, o[:, _Y0], o[:, _YF], loop.windows(k, window), known)


def _same_with_both_kernels(loop, o, u, grid, window, grid_from_u23=False):
    """Check ``u`` and search ``grid`` (without and with (23)'s known verdict) row by row and in lockstep;
    assert that both kernels give the same results and return the row-by-row check.
    ``grid_from_u23``: each kernel's (23) torque becomes the grid's first column."""
    got = {}
    for lockstep in (False, True):
        loop.lockstep = lockstep
        r = _check(loop, o, u, window)
        if grid_from_u23:
            grid[:, 0] = r.u23
        known = (r.k_fail_fallback, r.model_fallback)
        got[lockstep] = (r, _search(loop, o, grid, window, None), _search(loop, o, grid, window, known))
    a, b = got[False], got[True]
    for f in FIELDS:
        np.testing.assert_array_equal(getattr(b[0], f), getattr(a[0], f), err_msg=f)
    for i in (1, 2):
        np.testing.assert_array_equal(b[i][0], a[i][0])
        np.testing.assert_array_equal(b[i][1], a[i][1])
    return a[0]


@pytest.mark.parametrize("scenario", ["random", "mismatch"])
@pytest.mark.parametrize("name", ["predictive", "robust"])
@pytest.mark.parametrize("window", [None, 40])
def test_lockstep_decides_as_the_row_by_row_kernel(pools, scenario, name, window):
    task, pool = pools[scenario]
    filt = make_filter(name, task, window=window)
    loop = filt.loop
    assert loop.lockstep  # the default: what the filters run
    rng = np.random.default_rng(len(scenario) + 7 * len(name) + (window or 0))
    o = pool[rng.choice(pool.shape[0], min(pool.shape[0], 300 if window else 150), replace=False)]
    u = rng.uniform(-1.2 * task.u_max, 1.2 * task.u_max, o.shape[0])
    loop.lockstep = False
    u23 = _check(loop, o, u, window).u23
    u[::5] = u23[::5]  # some candidates are (23)'s own torque
    results = {}
    for lockstep in (False, True):
        loop.lockstep = lockstep
        results[lockstep] = [_check(loop, o, u, window, vf) for vf in (True, False)]
    for a, b in zip(results[False], results[True], strict=True):
        for f in FIELDS:
            np.testing.assert_array_equal(getattr(b, f), getattr(a, f), err_msg=f)
    r = results[True][0]
    assert (r.code == 0).any() and (r.code != 0).any() and (r.code_fallback != 0).any()
    bad = np.flatnonzero((r.code != 0) & (r.code_fallback != 0))
    grid = np.concatenate([r.u23[bad, None], np.broadcast_to(filt.grid, (bad.size, filt.grid.size))], axis=1)
    for known in ((r.k_fail_fallback[bad], r.model_fallback[bad]), None):
        got = {}
        for lockstep in (False, True):
            loop.lockstep = lockstep
            got[lockstep] = _search(loop, o[bad], grid, window, known)
        np.testing.assert_array_equal(got[True][0], got[False][0])
        np.testing.assert_array_equal(got[True][1], got[False][1])
    assert bad.size and np.unique(got[True][0]).size > 1  # the search picked more than one grid torque


@pytest.mark.skipif(la.resolve_threads(2) < 2, reason="numba has fewer than 2 threads here")
def test_threads_decide_as_one_thread(pools):
    task, pool = pools["mismatch"]
    filt = make_filter("robust", task, window=60)
    loop = filt.loop
    rng = np.random.default_rng(1)
    o, u = pool[:200], rng.uniform(-task.u_max, task.u_max, 200)
    one = _check(loop, o, u, 60)
    loop.threads = 2
    two = _check(loop, o, u, 60)
    for f in FIELDS:
        np.testing.assert_array_equal(getattr(two, f), getattr(one, f), err_msg=f)
    bad = np.flatnonzero(one.code_fallback != 0)
    assert bad.size >= 2 * la._MIN_ROWS_PER_THREAD  # the search runs in threads too
    grid = np.concatenate([one.u23[bad, None], np.broadcast_to(filt.grid, (bad.size, filt.grid.size))], axis=1)
    known = (one.k_fail_fallback[bad], one.model_fallback[bad])
    got = _search(loop, o[bad], grid, 60, known)
    loop.threads = 1
    want = _search(loop, o[bad], grid, 60, known)
    np.testing.assert_array_equal(got[0], want[0])
    np.testing.assert_array_equal(got[1], want[1])


def test_threads_option(monkeypatch):
    monkeypatch.delenv(la.THREADS_ENV, raising=False)
    assert la.resolve_threads(None) == 1
    monkeypatch.setenv(la.THREADS_ENV, "2")
    assert la.resolve_threads(None) == min(2, la.resolve_threads(2))
    monkeypatch.setenv(la.THREADS_ENV, "two")
    with pytest.raises(ValueError, match=la.THREADS_ENV):
        la.resolve_threads(None)
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="threads"):
            la.resolve_threads(bad)


@pytest.mark.parametrize("set_only", [True, False])
def test_lockstep_on_a_wide_model_set(pools, set_only):
    """Models that fail at different samples, so that the order in which a row checks them shows."""
    task, pool = pools["random"]
    p = task.params
    plants = [p.replace(m=p.m * f, c=p.c * g, d=p.d * e) for f in (0.6, 1.5) for g in (0.6, 1.5) for e in (0.5, 2.0)]
    loop = la.NominalLoop(
        task, plants=plants, disturbance_bound=0.4, vertex_dists_only=set_only, set_margins=(0.95, 0.03)
    )
    rng = np.random.default_rng(3)
    o = pool[rng.choice(pool.shape[0], 200, replace=False)]
    u = rng.uniform(-task.u_max, task.u_max, o.shape[0])
    grid = np.column_stack([np.zeros(o.shape[0]), np.broadcast_to(np.linspace(-5, 5, 11), (o.shape[0], 11))])
    r = _same_with_both_kernels(loop, o, u, grid, 80, grid_from_u23=True)
    assert np.unique(r.code).size > 2 and (r.model_fallback > 0).any()


def test_lockstep_on_synthetic_models(pools):
    """Synthetic models (the nominal plant, random disturbances, margins and cushions), seven of them: rows
    fail on different models at different samples, for the candidate and for (23)'s torque."""
    task, pool = pools["random"]
    loop = la.NominalLoop(task)
    rng = np.random.default_rng(1)
    nm = 7
    M = np.repeat(loop.models[:1], nm, axis=0)
    M[:, 3] = rng.uniform(-1.5, 1.5, nm)  # constant disturbances
    M[:, 4] = rng.integers(0, 2, nm)  # (23)'s internal funnels checked or not
    M[:, 5] = rng.uniform(0.3, 0.99, nm)  # margins
    M[:, 6] = rng.uniform(0.0, 0.1, nm)  # cushions of B
    loop.models = M
    o = pool[rng.choice(pool.shape[0], 400, replace=False)]
    w = 50
    k = loop.step_index(o[:, _T])
    u23 = loop.lookahead(k, o[:, _X], np.zeros(o.shape[0]), o[:, _Y0], o[:, _YF], loop.windows(k, w)).u23
    u = np.clip(u23 + rng.normal(0.0, 1.5, o.shape[0]), -task.u_max, task.u_max)
    grid = np.column_stack([u23, np.broadcast_to(np.linspace(-5, 5, 11), (o.shape[0], 11))])
    r = _same_with_both_kernels(loop, o, u, grid, w)
    assert (r.model_fallback > 0).any() and np.unique(r.code_fallback).size > 2


def test_cached_kernels_decide_as_the_kernels_compiled_in_memory(pools, monkeypatch):
    """The generated, disk-cached module (callees called directly) and the in-memory compile (callees passed as
    arguments) give the same verdicts and searches, in lockstep and row by row."""
    from funnel_env import jitcache

    if jitcache.cache_dir() is None:
        pytest.skip(f"the kernel cache is off ({jitcache.CACHE_ENV})")
    cached = la._compile_cached()
    assert cached is not None and cached["lock"].py_func.__module__.startswith("_funnel_arm_kernels_lookahead_")
    memory = la._compile_in_memory()
    task, pool = pools["mismatch"]
    filt = make_filter("robust", task, window=80)
    loop = filt.loop
    rng = np.random.default_rng(3)
    o = pool[rng.choice(pool.shape[0], 120, replace=False)]
    u = rng.uniform(-task.u_max, task.u_max, o.shape[0])
    grid = np.broadcast_to(np.linspace(-task.u_max, task.u_max, 9), (o.shape[0], 9)).copy()
    got = {}
    for name, kernels in (("cached", cached), ("memory", memory)):
        monkeypatch.setattr(la.compiled, "_NUMBA", dict(kernels))  # the registry the loop reads
        got[name] = [
            _same_with_both_kernels(loop, o, u, grid, 80, grid_from_u23=True),
            _search(loop, o, grid, 80, None),
        ]
    for f in FIELDS:
        np.testing.assert_array_equal(getattr(got["cached"][0], f), getattr(got["memory"][0], f), err_msg=f)
    np.testing.assert_array_equal(got["cached"][1][0], got["memory"][1][0])
    np.testing.assert_array_equal(got["cached"][1][1], got["memory"][1][1])
    assert (got["cached"][0].code != 0).any() and (got["cached"][0].code == 0).any()
