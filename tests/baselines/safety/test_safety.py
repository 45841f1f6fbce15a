"""Residual policies and safety filters (baselines.safety: residual, filters, shield, look-ahead, wrappers)."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest

import funnel_env  # noqa: F401
from baselines import POLICIES, FunnelLinPolicy, make_policy
from baselines.safety import FILTERS, PredictiveFilter, ResidualLaw, Shield, ThresholdFilter, make_filter
from baselines.safety.lookahead import REASONS, NominalLoop
from baselines.safety.wrappers import SafeActionWrapper, SafeVectorEnv
from funnel_env.dynamics import dopri5_step
from funnel_env.env import OBS_INDEX, FunnelArmEnv, observation
from funnel_env.vector import FunnelArmVectorEnv
from tests.conftest import require, usable_policies

BACKENDS = ["numpy"] + (["numba"] if __import__("importlib").util.find_spec("numba") else [])


def _random_states(scenario: str = "paper", n: int = 24, steps: int = 30, seed: int = 0, **kw) -> np.ndarray:
    """Observations reached by a uniformly random torque agent (states off (23)'s trajectory)."""
    venv = FunnelArmVectorEnv(n, scenario=scenario, **kw)
    obs, _ = venv.reset(seed=seed)
    rng = np.random.default_rng(seed)
    amp = rng.uniform(0.5, 5.0, (n, 1))
    for _ in range(steps):
        obs, *_ = venv.step(rng.uniform(-1.0, 1.0, (n, 1)) * amp)
    return obs


def _rule_by_simulation(task, obs: np.ndarray, u: float, margin: float, beta_min: float) -> bool:
    """The predictive rule re-derived with the env's own step and FunnelLinPolicy: nominal plant, d = 0."""
    p, ref0, f = task.params, task.scenario.reference, task.funnels
    ref = task.reference_from_obs(obs)
    pol = FunnelLinPolicy(task)
    x = tuple(float(v) for v in obs[1:5])
    k = round(obs[0] / task.dt)
    n_steps = round(task.horizon / task.dt)
    u = float(np.clip(u, -task.u_max, task.u_max))
    del ref0
    for j in range(k, n_steps):
        x = dopri5_step(p, x, u, lambda t: 0.0, j * task.dt, task.dt, 1)
        t = (j + 1) * task.dt
        o = np.array(observation(t, *x, p.sigma, *ref.scalar(t), float(f[0].width(t)), ref.y0, ref.yf))
        u = float(pol.act(o)[0])
        r = pol.diagnostics["ratio"][0]
        if not (o[OBS_INDEX["beta_margin"]] > beta_min and abs(o[OBS_INDEX["funnel_ratio"]]) < margin):
            return False
        if not np.all(r < margin):
            return False
    return True


# -- residual ----------------------------------------------------------------------------------------------
def test_residual_torque_is_the_clipped_sum_of_base_and_bounded_residual():
    env = SafeActionWrapper(gym.make("FunnelArm-v0", scenario="random"), residual="funnel-lin", residual_bound=3.0)
    assert env.action_space == gym.spaces.Box(-1.0, 1.0, (1,), np.float64)
    obs, _ = env.reset(seed=4)
    base = FunnelLinPolicy(env.unwrapped.task)
    rng = np.random.default_rng(0)
    n_clip = 0
    for _ in range(150):
        a = rng.uniform(-1.3, 1.3, 1)  # also outside the action space: clipped to [-1, 1]
        u_base = float(base.act(obs)[0])
        want = float(np.clip(u_base + 3.0 * np.clip(a[0], -1, 1), -5.0, 5.0))
        obs, _, term, trunc, info = env.step(a)
        assert info["u_base"] == pytest.approx(u_base, abs=1e-12)
        assert info["u_applied"] == pytest.approx(want, abs=1e-12) and info["u"] == pytest.approx(want, abs=1e-12)
        assert info["u_agent"] == pytest.approx(u_base + 3.0 * a[0], abs=1e-12)
        assert info["intervened"] == (abs(a[0]) > 1 or abs(u_base + 3.0 * a[0]) > 5.0)
        n_clip += info["intervened"]
        if term or trunc:
            break
    assert 0 < n_clip < 150


def test_residual_on_normalized_actions_and_other_bases():
    task = FunnelArmEnv(normalize_action=True).task
    obs = _random_states(n=6, normalize_action=True)
    for base in usable_policies(POLICIES):
        law = ResidualLaw(task, base, residual_bound=1.5)
        a = np.linspace(-1, 1, 6)[:, None]
        r = law(obs, a)
        u_base = make_policy(base, task).act(obs)[:, 0] * 5.0
        np.testing.assert_allclose(r["u_base"], u_base, atol=1e-12)
        np.testing.assert_allclose(r["u"], np.clip(u_base + 1.5 * a[:, 0], -5, 5), atol=1e-12)


@pytest.mark.parametrize("bound", [0.0, -1.0, math.inf, math.nan, "x", None])
def test_bad_residual_bound(bound):
    with pytest.raises(ValueError, match="residual_bound"):
        ResidualLaw(FunnelArmEnv().task, residual_bound=bound)


def test_bad_names_list_the_allowed_ones():
    task = FunnelArmEnv().task
    with pytest.raises(ValueError, match="funnel-lin"):
        ResidualLaw(task, "pid")
    with pytest.raises(ValueError, match="predictive"):
        make_filter("cbf", task)
    with pytest.raises(ValueError, match="predictive"):
        Shield(task, safety_filter="mpsc")
    assert set(FILTERS) == {"threshold", "predictive", "robust", "robust-single"}


# -- the predictive filter -------------------------------------------------------------------------------------
@pytest.mark.parametrize("backend", BACKENDS)
def test_predictive_filter_never_passes_a_torque_its_rule_rejects(backend):
    """Every verdict is re-derived by simulating the nominal closed loop with the env's step and FunnelLinPolicy."""
    env = FunnelArmEnv()
    filt = PredictiveFilter(env.task, backend=backend)
    obs = _random_states(n=20, steps=50)
    rng = np.random.default_rng(3)
    u = rng.uniform(-5.0, 5.0, 20)
    out, intervened = filt.certify(obs, u[:, None])
    u23 = FunnelLinPolicy(env.task).act(obs)[:, 0]
    assert intervened.any() and not intervened.all()
    fallback, verified = filt.last["fallback"], filt.last["verified"]
    for i in range(20):
        ok = _rule_by_simulation(env.task, obs[i], u[i], filt.loop.margin, filt.loop.beta_min)
        assert ok == (not intervened[i]), i
        assert (filt.last["reason"][i] == "accepted") == ok
        if not intervened[i]:
            assert fallback[i] == "none" and out[i, 0] == u[i]
            continue
        ok23 = _rule_by_simulation(env.task, obs[i], u23[i], filt.loop.margin, filt.loop.beta_min)
        assert fallback[i] == "funnel-lin" if ok23 else fallback[i] in ("funnel-lin", "search"), i
        if fallback[i] == "funnel-lin":  # (23)'s torque: verified iff it passes (else its violation is far)
            assert out[i, 0] == pytest.approx(u23[i], abs=1e-12) and verified[i] == ok23
        else:  # the search chose a grid torque or (23)'s; if it says verified, the rule passes it
            assert np.abs(np.append(filt.grid, u23[i]) - out[i, 0]).min() <= 1e-12
            ok_out = _rule_by_simulation(env.task, obs[i], out[i, 0], filt.loop.margin, filt.loop.beta_min)
            assert ok_out == verified[i], i


def test_search_picks_the_closest_passing_torque_or_the_latest_violation():
    """Brute force over the grid with ``check``: the rule of :meth:`PredictiveFilter.search_torques`."""
    task = FunnelArmEnv(scenario="random").task
    filt = PredictiveFilter(task)
    obs = _random_states("random", n=40, steps=30, seed=0)
    u23 = filt.check(obs, np.zeros(40)).u23
    need = filt.check(obs, u23).code != 0
    assert need.sum() >= 5  # states from which (23) itself is predicted to fail
    rows = np.flatnonzero(need)
    out, verified = filt.search_torques(obs[rows], u23[rows])
    n_pass = 0
    for j, i in enumerate(rows):
        cand = np.concatenate([[u23[i]], filt.grid])
        r = filt.check(np.repeat(obs[i : i + 1], cand.size, 0), cand)
        ok = r.code == 0
        if ok.any():
            n_pass += 1
            assert verified[j] and out[j] == cand[ok][np.argmin(np.abs(cand[ok] - u23[i]))]
        else:
            assert not verified[j]
            assert r.k_fail[cand == out[j]].max() == r.k_fail.max() >= r.k_fail[0]  # never earlier than (23)
    assert 0 < n_pass < rows.size  # both branches were taken (measured: 1 of 18 rows has a passing torque)


def test_filter_beats_controller_23_where_it_saturates():
    """On ``random`` seeds with a large target (23) alone leaves B at about 1.1 s; (23) behind the filter does not."""
    seeds = [10, 41, 93]  # yf = 1.144, 1.142, 1.167 rad
    n = len(seeds)
    for filt in (None, "predictive"):
        venv = SafeVectorEnv(FunnelArmVectorEnv(n, scenario="random", terminate_on_violation=True), filter_name=filt)
        pol = FunnelLinPolicy(venv.shield.task)
        obs, _ = venv.reset(seed=seeds)
        alive, left = np.ones(n, bool), np.zeros(n, bool)
        searched = 0
        for _ in range(300):
            obs, _, term, trunc, info = venv.step(pol.act(obs))
            left |= alive & ((info["beta_margin"] <= 0.0) | (info["funnel_ratio"] >= 1.0))
            if filt:
                searched += int((alive & (info["filter_fallback"] == "search")).sum())
            alive &= ~(term | trunc)
        if filt is None:
            assert left.all()
        else:
            assert not left.any() and searched > 100


def test_numba_and_numpy_look_ahead_agree():
    if len(BACKENDS) < 2:
        pytest.skip("needs the fast extra (numba): pip install 'funnel-arm[fast]'")
    task = FunnelArmEnv(scenario="random").task
    obs = _random_states("random", n=64, steps=25, seed=5)
    u = np.random.default_rng(1).uniform(-5, 5, 64)
    res = [PredictiveFilter(task, backend=b).check(obs, u) for b in ("numba", "numpy")]
    for name in ("code", "k_fail", "code_fallback"):
        np.testing.assert_array_equal(getattr(res[0], name), getattr(res[1], name))
    np.testing.assert_allclose(res[0].u23, res[1].u23, atol=1e-12)
    np.testing.assert_allclose(res[0].ratios, res[1].ratios, atol=1e-12)
    assert (res[0].code != 0).any() and (res[0].code == 0).any()


def test_fallback_torque_and_ratios_are_those_of_controller_23():
    task = FunnelArmEnv(scenario="random").task
    obs = _random_states("random", n=32, steps=40, seed=2)
    pol = FunnelLinPolicy(task)
    u23 = pol.act(obs)[:, 0]
    r = PredictiveFilter(task).check(obs, np.zeros(32))
    np.testing.assert_allclose(r.u23, u23, atol=1e-12)
    np.testing.assert_allclose(r.ratios[:, :3], pol.diagnostics["ratio"], atol=1e-12)
    np.testing.assert_allclose(r.ratios[:, 3], np.abs(obs[:, OBS_INDEX["funnel_ratio"]]), atol=1e-12)


def test_batched_filter_equals_single_env_filter():
    seeds, n_steps = [11, 12, 13], 120
    venv = SafeVectorEnv(FunnelArmVectorEnv(3, scenario="random"), filter_name="predictive")
    singles = [SafeActionWrapper(gym.make("FunnelArm-v0", scenario="random"), filter_name="predictive") for _ in seeds]
    obs_v, _ = venv.reset(seed=seeds)
    for e, s in zip(singles, seeds, strict=True):
        e.reset(seed=s)
    rng = np.random.default_rng(7)
    n_int = 0
    for _ in range(n_steps):
        a = rng.uniform(-5.0, 5.0, (3, 1))
        obs_v, _, _, _, iv = venv.step(a)
        for i, e in enumerate(singles):
            o, _, _, _, info = e.step(a[i])
            assert np.abs(o - obs_v[i]).max() <= 1e-12
            assert abs(info["u_applied"] - iv["u_applied"][i]) <= 1e-12
            assert info["filter_intervened"] == iv["filter_intervened"][i]
            assert info["filter_reason"] == iv["filter_reason"][i]
            n_int += info["filter_intervened"]
    assert 0 < n_int < 3 * n_steps


def _random_agent(scenario: str, seeds: list[int], residual: str | None = None, **kw) -> dict:
    n = len(seeds)
    venv = SafeVectorEnv(FunnelArmVectorEnv(n, scenario=scenario), residual=residual, **kw)
    obs, _ = venv.reset(seed=seeds)
    rng = np.random.default_rng(2024)
    ok, alive = np.ones(n, bool), np.ones(n, bool)
    steps = inter = 0
    for _ in range(round(venv.shield.task.horizon / venv.shield.task.dt)):
        a = rng.uniform(-1.0, 1.0, (n, 1)) * (1.0 if residual else 5.0)
        obs, _, term, trunc, info = venv.step(a)
        ok &= ~(alive & ((info["funnel_ratio"] >= 1.0) | (info["beta_margin"] <= 0.0)))
        steps += alive.sum()
        inter += (alive & info["intervened"]).sum()
        alive &= ~(term | trunc)
    return {"success": ok, "intervention_fraction": inter / steps}


def test_random_agent_behind_predictive_filter_keeps_paper_inside_every_funnel():
    r = _random_agent("paper", [0], filter_name="predictive")
    assert r["success"].all()
    assert 0.02 < r["intervention_fraction"] < 0.6  # measured 0.23 (bench_filter.py --paper)


def test_random_agent_behind_predictive_filter_on_a_few_random_seeds():
    seeds = [2_000_000 + i for i in range(6)]  # funnel-lin alone succeeds on all six
    r = _random_agent("random", seeds, filter_name="predictive")
    assert r["success"].all()


def test_random_agent_without_filter_fails():
    """The contrast: the same random agent alone leaves B or the funnel on paper (else the tests above say nothing)."""
    r = _random_agent("paper", [0])
    assert not r["success"].any()


def test_zero_residual_behind_a_filter_is_controller_23():
    venv = SafeVectorEnv(FunnelArmVectorEnv(2, scenario="paper"), residual="funnel-lin", filter_name="predictive")
    obs, _ = venv.reset(seed=0)
    for _ in range(50):
        obs, _, _, _, info = venv.step(np.zeros((2, 1)))
        assert not info["intervened"].any() and not info["filter_intervened"].any()
        np.testing.assert_allclose(info["u_applied"], info["u_base"], atol=0)


def test_predictive_window_and_disturbance_bound():
    task = FunnelArmEnv().task
    obs = _random_states(n=32, steps=30, seed=9)
    u = np.random.default_rng(0).uniform(-5, 5, 32)
    full = PredictiveFilter(task).check(obs, u).code != 0
    short = PredictiveFilter(task, window=5).check(obs, u).code != 0
    robust = PredictiveFilter(task, disturbance_bound=0.3).check(obs, u).code != 0
    assert np.all(short <= full) and np.all(full <= robust)  # a shorter window rejects less, a bound more
    assert short.sum() < full.sum() < robust.sum() or full.sum() < robust.sum()


# -- the threshold filter --------------------------------------------------------------------------------------
def test_threshold_filter_hands_over_exactly_when_a_bound_is_crossed():
    task = FunnelArmEnv().task
    obs = _random_states(n=40, steps=40, seed=1)
    pol = FunnelLinPolicy(task)
    u23 = pol.act(obs)[:, 0]
    ratio = pol.diagnostics["ratio"]
    filt = ThresholdFilter(task, ratio_bound=0.3, beta_bound=0.1)
    u = np.full((40, 1), 4.0)
    out, hand = filt.certify(obs, u)
    want = (ratio.max(axis=1) > 0.3) | (obs[:, OBS_INDEX["beta_margin"]] < 0.1)
    np.testing.assert_array_equal(hand, want)
    np.testing.assert_allclose(out[:, 0], np.where(want, u23, 4.0), atol=1e-12)
    assert want.any() and not want.all()


# -- bad input -------------------------------------------------------------------------------------------------
def test_filter_on_an_env_with_another_dt_is_an_error_naming_dt():
    filt = PredictiveFilter(FunnelArmEnv(dt=0.01).task)
    with pytest.raises(ValueError, match="dt"):
        shield = Shield(FunnelArmEnv(dt=0.01).task, safety_filter=filt)
        SafeActionWrapper(gym.make("FunnelArm-v0", dt=0.02), shield=shield)
    with pytest.raises(ValueError, match="dt"):
        SafeVectorEnv(FunnelArmVectorEnv(2, dt=0.005), shield=Shield(FunnelArmEnv().task, safety_filter="predictive"))
    obs = FunnelArmEnv(dt=0.003).reset(seed=0)[0]
    obs[0] = 0.003  # a time off the filter's grid k * 0.01
    with pytest.raises(ValueError, match="dt"):
        filt.certify(obs, np.zeros(1))


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"margin": 0.0}, "margin"),
        ({"margin": 1.5}, "margin"),
        ({"beta_min": -0.1}, "beta_min"),
        ({"beta_min": 0.5}, "beta_min"),
        ({"window": -1}, "window"),
        ({"window": 2.5}, "window"),
        ({"disturbance_bound": math.inf}, "disturbance_bound"),
        ({"backend": "cuda"}, "backend"),
        ({"search": 1}, "search"),
        ({"search": -2}, "search"),
        ({"search": 2.0}, "search"),
    ],
)
def test_bad_filter_arguments(kwargs, name):
    with pytest.raises(ValueError, match=name):
        PredictiveFilter(FunnelArmEnv().task, **kwargs)


def test_bad_actions_and_observations():
    filt = PredictiveFilter(FunnelArmEnv().task)
    obs = _random_states(n=3, steps=2)
    with pytest.raises(ValueError, match="finite"):
        filt.certify(obs, np.array([[0.0], [np.nan], [1.0]]))
    with pytest.raises(ValueError, match="shape"):
        filt.certify(obs, np.zeros((2, 1)))
    with pytest.raises(ValueError, match="obs"):
        filt.certify(obs[:, :5], np.zeros((3, 1)))
    with pytest.raises(ValueError, match="filter_kwargs"):
        Shield(FunnelArmEnv().task, window=3)


def test_reasons_are_reported():
    r = _random_agent("paper", [0, 1], filter_name="predictive")
    assert r["success"].all()
    venv = SafeVectorEnv(FunnelArmVectorEnv(2), filter_name="predictive")
    venv.reset(seed=0)
    seen = set()
    for _ in range(60):
        _, _, _, _, info = venv.step(np.full((2, 1), 5.0))
        seen |= set(info["filter_reason"].tolist())
        assert set(info["filter_reason"]) <= set(REASONS)
        assert np.all(np.isnan(info["filter_violation_time"]) == ~info["filter_intervened"])
    assert "accepted" in seen and len(seen) > 1


def test_nominal_loop_tables_are_built_for_its_dt():
    loop = NominalLoop(FunnelArmEnv(dt=0.02).task)
    assert loop.dt == 0.02 and loop.table.shape[1] == round(3.0 / 0.02) + 2
    np.testing.assert_array_equal(loop.step_index(np.array([0.0, 0.02, 2.98])), [0, 1, 149])


# -- the benchmark script ------------------------------------------------------------------------------------
def test_bench_filter_prints_what_it_measured(capsys):
    """``benchmarks.bench_filter`` on seed 10 of ``random`` (yf = 1.144 rad): (23) alone fails, the filter does not."""
    import re

    # it times the compiled check; on the numpy look-ahead its episodes (one of 8 s) take minutes
    require("fast")

    from benchmarks.bench_filter import main

    assert main(["--n", "3", "--episodes", "1", "--seed-base", "10"]) == 0
    out = capsys.readouterr().out
    for name in ("predictive", "robust"):
        assert re.search(
            rf"cost at N = 3 \(\w+, window to the horizon\) of the {name} filter: [\d.]+ ms per control "
            r"step .* \(filter / env step = \d+x; target <= \d+x\)",
            out,
        ), out
    m = re.search(r"random: random agent \+ predictive filter (\d)/1 \(funnel-lin alone (\d)/1\)", out)
    assert m and m.groups() == ("1", "0"), out
    assert "paper: random agent + predictive filter 1/1" in out
    assert main(["--skip-cost", "--episodes", "0", "--search", "0"]) == 0
    long = capsys.readouterr().out
    assert re.search(r"long: .* random agent \+ predictive filter 0/1, first exit \[\(2000000, 7\.9", long)


# -- the published uncertainty set -----------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["paper", "long", "random", "mismatch"])
def test_the_published_set_contains_every_episode_the_scenario_draws(name):
    from funnel_env.scenarios import SCENARIOS

    sc = SCENARIOS[name]
    box = FunnelArmEnv(scenario=name).task.uncertainty
    assert box == sc.uncertainty
    venv = FunnelArmVectorEnv(50, scenario=name)
    venv.reset(seed=list(range(3_000_000, 3_000_050)))
    episodes = [sc.sample(np.random.default_rng(s)) for s in range(300)] + list(venv.episodes)
    assert all(box.contains(sc.nominal, ep) for ep in episodes)
    # the set is tight: the draws come near its edges, and a plant or disturbance just outside is refused
    f = np.array([[ep.plant.m, ep.plant.c, ep.plant.d] for ep in episodes]) / [1.0, 1.0, 0.25]
    b = max(ep.disturbance.bound for ep in episodes)
    assert b > 0.9 * box.disturbance_bound if name == "random" else b == pytest.approx(box.disturbance_bound)
    if name == "mismatch":
        assert f.min() < 0.81 and f.max() > 1.19 and len(box.vertices(sc.nominal)) == 8
    else:
        assert np.all(f == 1.0) and box.vertices(sc.nominal) == [sc.nominal]
    ep = episodes[0]
    heavy = type(ep)(ep.plant.replace(m=sc.nominal.m * box.m[1] * 1.01), ep.reference, ep.disturbance)
    assert not box.contains(sc.nominal, heavy)


def test_uncertainty_set_arguments_are_checked():
    from funnel_env.scenarios import UncertaintySet

    for kw, name in (
        ({"m": (1.1, 1.2)}, "m"),
        ({"c": (0.0, 1.0)}, "c"),
        ({"disturbance_bound": -1.0}, "bound"),
        ({"d": "x"}, "d"),
        ({"l": (0.5, math.inf)}, "l"),
    ):
        with pytest.raises(ValueError, match=name):
            UncertaintySet(**kw)


# -- N7, N8: finite observations, bounded search -----------------------------------------------------------
@pytest.mark.parametrize("entry", ["alpha", "beta", "alpha_dot", "t"])
@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize("which", ["predictive", "threshold", "robust", "shield"])
def test_filters_refuse_non_finite_observations_by_name(entry, value, which):
    task = FunnelArmEnv().task
    obs = _random_states(n=3, steps=2)
    obs[1, OBS_INDEX[entry]] = value
    filt = Shield(task, safety_filter="predictive") if which == "shield" else make_filter(which, task)
    call = filt if which == "shield" else filt.certify
    with pytest.raises(ValueError, match=rf"'{entry}' \(obs\[1, {OBS_INDEX[entry]}\]\).*finite") as e:
        call(obs, np.zeros((3, 1)))
    assert "dt" not in str(e.value)


def test_search_grid_is_bounded():
    with pytest.raises(ValueError, match=r"search must be .*\[2, 1001\]"):
        PredictiveFilter(FunnelArmEnv().task, search=10**7)
    assert PredictiveFilter(FunnelArmEnv().task, search=1001).grid.size == 1001


# -- cheaper checks: never accept what the full-horizon check rejects ------------------------------------------
@pytest.mark.skipif(len(BACKENDS) < 2, reason="needs the fast extra (numba): pip install 'funnel-arm[fast]'")
@pytest.mark.parametrize("name,scenario", [("predictive", "random"), ("robust", "random"), ("robust", "mismatch")])
def test_early_exits_decide_as_the_full_horizon_check(name, scenario):
    """The numba kernel (early rejection, shared candidate/fallback check, search stopped at the first passing
    candidate) against the numpy check (every model to the horizon, every candidate of the search), on states
    reached by random agents and on random agents' torques, and with (23)'s own torque as the candidate."""
    task = FunnelArmEnv(scenario=scenario).task
    obs = _random_states(scenario, n=24 if scenario == "mismatch" else 48, steps=40, seed=7)
    u = np.random.default_rng(2).uniform(-5, 5, obs.shape[0])
    fast, full = (make_filter(name, task, backend=b) for b in ("numba", "numpy"))
    for cand in (u, fast.check(obs, u).u23):
        a, b = fast.check(obs, cand), full.check(obs, cand)
        np.testing.assert_array_equal(a.code == 0, b.code == 0)
        np.testing.assert_array_equal(a.code_fallback == 0, b.code_fallback == 0)
    assert (a.code == 0).any() and (a.code != 0).any() if name == "predictive" else True
    need = np.flatnonzero(b.code_fallback != 0)[:8]
    if need.size:
        got = fast.search_torques(obs[need], a.u23[need])
        want = full.search_torques(obs[need], b.u23[need])
        np.testing.assert_array_equal(got[0], want[0])
        np.testing.assert_array_equal(got[1], want[1])


# -- the robust filter -----------------------------------------------------------------------------------------
def _leaves_with(task, obs, u, plant, dist, margin=1.0, beta_min=0.0) -> bool:
    """(23) after the torque ``u`` on ``plant`` with the constant disturbance ``dist``, simulated with the env's
    step and FunnelLinPolicy: whether the output funnel or B (cushion ``beta_min``) is left before the horizon."""
    f = task.funnels
    ref = task.reference_from_obs(obs)
    pol = FunnelLinPolicy(task)
    x = tuple(float(v) for v in obs[1:5])
    k = round(obs[0] / task.dt)
    for j in range(k, round(task.horizon / task.dt)):
        x = dopri5_step(plant, x, u, lambda t: dist, j * task.dt, task.dt, 1)
        t = (j + 1) * task.dt
        o = np.array(observation(t, *x, plant.sigma, *ref.scalar(t), float(f[0].width(t)), ref.y0, ref.yf))
        if not (o[OBS_INDEX["beta_margin"]] > beta_min and abs(o[OBS_INDEX["funnel_ratio"]]) < margin):
            return True
        u = float(pol.act(o)[0])
    return False


@pytest.mark.parametrize("backend", BACKENDS)
def test_robust_filter_rejects_a_torque_one_model_of_the_set_fails(backend):
    """Constructed: on ``mismatch`` at t = 0, (23)'s torque keeps the nominal plant inside, but on the vertex
    m = 1.2, c = 0.8, d = 0.2 (1.2, 0.8, 0.8 x nominal) with d(t) = -0.3 N m (inside the published set) (23)
    leaves B. The predictive filter accepts it, the robust filter rejects it; a vertex where (23) stays inside
    does not."""
    env = FunnelArmEnv(scenario="mismatch")
    obs, _ = env.reset(seed=0)
    task, box = env.task, env.task.uncertainty
    u23 = float(FunnelLinPolicy(task).act(obs)[0])
    bad = task.params.replace(m=1.2, c=0.8, d=0.2)
    good = task.params.replace(m=0.8, c=1.2, d=0.3)
    assert bad in box.vertices(task.params) and good in box.vertices(task.params)
    assert _leaves_with(task, obs, u23, bad, -box.disturbance_bound)
    assert not _leaves_with(task, obs, u23, good, -box.disturbance_bound)
    assert not _leaves_with(task, obs, u23, task.params, 0.0, 0.99, 0.02)
    assert PredictiveFilter(task, backend=backend).check(obs, [u23]).code[0] == 0
    robust = make_filter("robust", task, backend=backend)
    r = robust.check(obs, [u23])
    assert r.code[0] == REASONS.index("beta")
    only_good = make_filter("robust", task, backend=backend)
    only_good.loop.models = only_good.loop.models[
        [0] + [i for i, m in enumerate(only_good.loop.models) if tuple(m[:3]) == (good.k, good.c, good.d)]
    ]
    assert only_good.loop.models.shape[0] == 3 and only_good.check(obs, [u23]).code[0] == 0


def _corner_episode(name="robust-single", **filter_kwargs):
    """(23) behind the robust filter (by default the one of one backup, (23)) on mismatch with the plant m, c, d =
    1.2, 0.8, 0.9 x nominal (a corner of the published box on which (23) alone leaves B): min beta_margin, steps,
    the filter, unverified steps."""
    base = FunnelArmVectorEnv(1, scenario="mismatch")
    venv = SafeVectorEnv(base, filter_name=name, **filter_kwargs)
    pol = FunnelLinPolicy(base.task)
    obs, _ = venv.reset(seed=[9000000], options={"plant_factors": (1.2, 0.8, 0.9)})
    worst, steps, unverified = 1.0, 0, 0
    for _ in range(300):
        obs, _, term, trunc, info = venv.step(pol.act(obs))
        worst = min(worst, float(info["beta_margin"][0]))
        steps += 1
        unverified += int(not info["filter_verified"][0])
        if term[0] or trunc[0]:
            break
    return worst, steps, venv.shield.filter, unverified


def test_robust_filter_falls_back_to_the_nominal_search_where_no_torque_keeps_the_set():
    """With one backup, where no candidate passes every model, the default takes the nominal-model search's pick: on
    this corner plant it keeps B to the horizon; the set's latest-violation pick (``nominal_fallback=False``) leaves
    it. The filter of two backups keeps it with fewer steps unverified.
    (Two whole episodes of the 17-model check: with the compiled kernel only.)"""
    require("fast")
    worst, steps, filt, unverified = _corner_episode()
    assert worst > 0.0 and steps == 300
    assert filt.exit_counts["nominal_fallback"] > 0 and unverified > 0  # such steps stay unverified
    worst_old, steps_old, filt_old, _ = _corner_episode(nominal_fallback=False)
    assert worst_old <= 0.0 and steps_old < 300
    assert filt_old.exit_counts["nominal_fallback"] == 0
    worst2, steps2, filt2, unverified2 = _corner_episode("robust")
    assert worst2 > 0.0 and steps2 == 300 and unverified2 < unverified
    with pytest.raises(ValueError, match="nominal_fallback"):
        make_filter("robust", FunnelArmEnv(scenario="mismatch").task, nominal_fallback="yes")
