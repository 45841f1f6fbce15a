"""The robust filter's backups: several backups, the one that certifies is applied, one backup as before."""

from __future__ import annotations

import numpy as np
import pytest

from baselines.safety import BACKUPS, PredictiveFilter, make_filter
from baselines.safety.lookahead import NominalLoop
from baselines.safety.wrappers import SafeVectorEnv
from funnel_env.env import OBS_INDEX, FunnelArmEnv
from funnel_env.vector import FunnelArmVectorEnv
from tests.conftest import require
from tests.data.make_robust_decisions import FIXTURE, RUNS, decisions

CORNER = (1.2, 0.8, 0.8)  # m, c, d x nominal: the heavy, soft vertex of the mismatch box, where (23) leaves B


def _random_agent_on(name: str, factors, seed: int = 9000000, agent_seed: int = 0):
    """A uniformly random torque agent behind filter ``name`` on mismatch with the plant ``factors`` x nominal:
    (min beta_margin, max |funnel_ratio|, steps, backups reported per step, the filter)."""
    base = FunnelArmVectorEnv(1, scenario="mismatch")
    venv = SafeVectorEnv(base, filter_name=name)
    rng = np.random.default_rng(agent_seed)
    obs, _ = venv.reset(seed=[seed], options={"plant_factors": factors})
    worst, ratio, steps, backups = 1.0, 0.0, 0, []
    for _ in range(round(venv.shield.task.horizon / venv.shield.task.dt)):
        obs, _, term, trunc, info = venv.step(rng.uniform(-5.0, 5.0, (1, 1)))
        worst = min(worst, float(info["beta_margin"][0]))
        ratio = max(ratio, abs(float(info["funnel_ratio"][0])))
        backups.append(info["filter_backup"][0])
        steps += 1
        if term[0] or trunc[0]:
            break
    return worst, ratio, steps, backups, venv.shield.filter


def test_the_corner_vertex_is_kept_behind_the_filter_with_a_random_agent():
    """(1.2, 0.8, 0.8) x nominal from the mismatch start: behind ``robust`` a random agent stays in the funnel and B
    to the horizon, and the second backup is used; behind ``robust-single`` (one backup, (23)) it leaves B."""
    require("fast")
    for agent_seed in (0, 1):
        worst, ratio, steps, backups, filt = _random_agent_on("robust", CORNER, agent_seed=agent_seed)
        assert steps == 300 and worst > 0.0 and ratio < 1.0
        assert "funnel-lin-tight" in backups and filt.exit_counts["certified:funnel-lin-tight"] > 0
    worst, _, steps, backups, _ = _random_agent_on("robust-single", CORNER)
    assert worst <= 0.0 and steps < 300 and set(backups) == {"funnel-lin"}


def test_a_backup_that_certifies_is_the_one_applied():
    """Over a random agent's episode on the corner vertex behind ``robust``, each step re-derived from the two
    backups' own look-aheads: where (23) (backup 1) rejects the agent's torque and the second backup certifies
    it, the torque passes unchanged and the second backup is reported; where both reject it and the second
    backup certified the last step and its own torque passes, that torque is applied, verified, under its name.
    Both cases occur."""
    require("fast")
    env = FunnelArmEnv(scenario="mismatch")
    obs, _ = env.reset(seed=9000000, options={"plant_factors": CORNER})
    filt = make_filter("robust", env.task)
    assert filt.backup_loops[1].e1_funnel_scale == BACKUPS["funnel-lin-tight"]
    rng = np.random.default_rng(0)
    seen = {"accepted by 2": 0, "own torque of 2": 0}
    last = "funnel-lin"
    for _ in range(300):
        u = float(rng.uniform(-5.0, 5.0))
        k = filt.loop.step_index(obs[None, OBS_INDEX["t"]])
        x = obs[None, OBS_INDEX["alpha"] : OBS_INDEX["beta_dot"] + 1]
        y0, yf = obs[None, OBS_INDEX["ref_y0"]], obs[None, OBS_INDEX["ref_yf"]]
        win = filt.loop.windows(k, None)
        v = [lp.lookahead(k, x, np.array([u]), y0, yf, win, False) for lp in filt.backup_loops]
        own2 = v[1].u23[0]
        own2_ok = filt.backup_loops[1].lookahead(k, x, np.array([own2]), y0, yf, win, False).code[0] == 0
        out, intervened = filt.certify(obs, [u])
        if v[0].code[0] != 0 and v[1].code[0] == 0:
            assert not intervened[0] and float(out[0]) == u and filt.last["backup"][0] == "funnel-lin-tight"
            seen["accepted by 2"] += 1
        if v[0].code[0] != 0 and v[1].code[0] != 0 and last == "funnel-lin-tight" and own2_ok:
            assert intervened[0] and float(out[0]) == own2 and filt.last["verified"][0]
            assert filt.last["backup"][0] == "funnel-lin-tight" and filt.last["fallback"][0] == "funnel-lin-tight"
            seen["own torque of 2"] += 1
        if filt.last["verified"][0]:
            last = filt.last["backup"][0]
        obs, _, term, trunc, _ = env.step(out)
        if term or trunc:
            break
    assert min(seen.values()) > 0, seen
    assert filt.exit_counts["certified:funnel-lin-tight"] >= seen["accepted by 2"]
    assert filt.exit_counts["applied:funnel-lin-tight"] >= seen["own torque of 2"]


@pytest.mark.parametrize("scenario", ["mismatch", "random"])
def test_one_backup_gives_the_decisions_of_the_single_backup_code_path_bit_for_bit(scenario):
    """``robust-single`` (the multi-backup code with one backup) against the one-backup path of the predictive
    filter (:meth:`PredictiveFilter.certify_torque` on the same filter, with the robust search), step by step on
    a seeded batch with a random agent: the same torques, verdicts, reasons, fallbacks and counts."""
    require("fast")
    n = 12
    venv = FunnelArmVectorEnv(n, scenario=scenario)
    new, old = make_filter("robust-single", venv.task), make_filter("robust-single", venv.task)
    obs, _ = venv.reset(seed=list(range(7100, 7100 + n)))
    rng = np.random.default_rng(3)
    searched = 0
    for _ in range(venv.n_steps):
        u = rng.uniform(-5.0, 5.0, n)
        o1, i1, d1 = new.certify_torque(obs, u.copy())
        o0, i0, d0 = PredictiveFilter.certify_torque(old, obs, u.copy())
        assert np.array_equal(o1, o0) and np.array_equal(i1, i0)
        for key in ("verified", "code", "code_fallback", "ratios", "u23"):
            assert np.array_equal(d1[key], d0[key]), key
        assert np.array_equal(d1["violation_time"], d0["violation_time"], equal_nan=True)
        assert list(d1["fallback"]) == list(d0["fallback"]) and set(d1["backup"]) == {"funnel-lin"}
        searched = old.exit_counts["searched"]
        obs, *_ = venv.step(o1[:, None])
    keys = ("rows", "searched", "search_known", "nominal_fallback")
    assert {k: new.exit_counts[k] for k in keys} == {k: old.exit_counts[k] for k in keys}
    assert searched > 0 or scenario == "random"  # the search ran (on mismatch) and agreed


@pytest.mark.slow
@pytest.mark.parametrize("run", RUNS, ids=["/".join(r) for r in RUNS])
def test_the_robust_filters_give_the_recorded_decisions(run):
    """``robust`` and ``robust-single`` over random agents' episodes on ``random`` and ``mismatch``: per step the
    applied torques, verdicts, reasons, fallbacks and backups, and the counts, those recorded in
    ``tests/data/robust_decisions.json`` (``tests/data/make_robust_decisions.py``) bit for bit."""
    require("fast")
    import json

    want = json.loads(FIXTURE.read_text())["/".join(run)]
    got = decisions(*run)
    differ = [j for j, (a, b) in enumerate(zip(got["steps"], want["steps"], strict=True)) if a != b]
    assert not differ, f"{len(differ)} steps differ, the first at step {differ[0]}"
    assert got["exit_counts"] == want["exit_counts"]


@pytest.mark.parametrize("backend", ["numba", "numpy"])
def test_the_nominal_model_last_changes_no_pass_or_fail(backend):
    """A look-ahead that checks the nominal model last passes and rejects the same torques as one that checks it
    first (random states near the reference, random torques, on the 17 models of ``mismatch``), and its law-only
    entry gives the look-ahead's (23) torques and ratios bit for bit."""
    if backend == "numba":
        require("fast")
    task = FunnelArmEnv(scenario="mismatch").task
    kw = dict(
        disturbance_bound=task.uncertainty.disturbance_bound,
        plants=task.uncertainty.vertices(task.params),
        vertex_dists_only=True,
        internal=False,
        e1_funnel_scale=BACKUPS["funnel-lin-tight"],
        backend=backend,
    )
    first, last = NominalLoop(task, **kw), NominalLoop(task, nominal_last=True, **kw)
    assert np.array_equal(last.models[-1], first.models[0]) and last.models.shape[0] == 17
    rng = np.random.default_rng(5)
    n = 64
    k = rng.integers(0, 200, n)
    x = rng.normal(scale=[0.3, 0.2, 0.5, 0.5], size=(n, 4))
    u = rng.uniform(-task.u_max, task.u_max, n)
    y0, yf = np.zeros(n), np.full(n, 1.0)
    a = first.lookahead(k, x, u, y0, yf, first.windows(k, 60), False)
    b = last.lookahead(k, x, u, y0, yf, last.windows(k, 60), False)
    assert np.array_equal(a.code == 0, b.code == 0)
    assert 0 < int((a.code == 0).sum()) < n  # both outcomes occur
    u23, ratios = last.law(k, x, y0, yf)
    assert np.array_equal(u23, a.u23) and np.array_equal(ratios, a.ratios)
    with pytest.raises(ValueError, match="nominal_last"):
        NominalLoop(task, nominal_last=1)


def test_the_parameters_are_checked_where_they_enter():
    task = FunnelArmEnv(scenario="mismatch").task
    for bad in ((), ("funnel-lin-tight",), ("funnel-lin", "funnel-lin"), ("funnel-lin", "cbf"), "funnel-lin"):
        with pytest.raises(ValueError, match="^backups must be .*'funnel-lin'"):
            make_filter("robust", task, backups=bad)
    for bad in (0.0, 1.5, float("nan"), "x"):
        with pytest.raises(ValueError, match="^e1_funnel_scale must be a finite number in"):
            NominalLoop(task, e1_funnel_scale=bad)
    with pytest.raises(ValueError, match=r"^backup_margin must be a finite number in \(0, 1\]"):
        make_filter("robust", task, backup_margin=0.0)
    with pytest.raises(ValueError, match=r"^backup_beta_min must be a finite number in \[0, 0.333333\)"):
        make_filter("robust", task, backup_beta_min=0.5)
    with pytest.raises(ValueError, match="^internal must be True or False"):
        NominalLoop(task, internal="no")
    assert make_filter("robust", task, backups=["funnel-lin"]).backups == ("funnel-lin",)
    assert make_filter("robust", task).backups == ("funnel-lin", "funnel-lin-tight")


def test_attack_counts_the_steps_each_backup_certified():
    """``funnel-arm attack``'s ``backup_steps``: on the corner vertex (23) as the agent behind ``robust`` keeps B
    with steps certified by both backups; behind ``robust-single`` only by (23); without a filter empty."""
    require("fast")
    from funnel_arm.experiments.attack import _backup_counts, attack_batch, summarize

    rows = [
        attack_batch(name, "funnel-lin", "mismatch", [9000000], plant_factors=np.array([CORNER]))[0]
        for name in ("robust", "robust-single", None)
    ]
    both, single, none = (_backup_counts(r["backup_steps"]) for r in rows)
    assert rows[0]["success"] == 1 and rows[1]["success"] == 0
    assert set(both) == {"funnel-lin", "funnel-lin-tight"} and min(both.values()) > 0
    assert sum(both.values()) == rows[0]["steps"] - rows[0]["unverified_steps"]
    assert set(single) <= {"funnel-lin"} and none == {}
    assert summarize(rows[:1])[0]["backup_steps"] == rows[0]["backup_steps"]
    # a batch in which one episode ends early (its row then reports no backup): counted per episode
    two = attack_batch(
        "robust-single", "funnel-lin", "mismatch", [9000000, 9000001], plant_factors=np.array([CORNER, (1.0, 1.0, 1.0)])
    )
    assert [r["success"] for r in two] == [0, 1]
    assert set(_backup_counts(two[1]["backup_steps"])) == {"funnel-lin"}
    assert _backup_counts(two[1]["backup_steps"])["funnel-lin"] == two[1]["steps"] - two[1]["unverified_steps"]


def test_the_tight_backup_as_a_policy_is_the_law_the_look_ahead_simulates():
    """``funnel_lin_tight`` (FunnelLinPolicy with the e1 funnel a quarter as wide) gives the torque of the filter's
    second backup at states a random agent reaches, and a different one from (23)'s; scale 1 is (23) exactly."""
    from baselines import FunnelLinPolicy
    from baselines.safety.filters import funnel_lin_tight

    venv = FunnelArmVectorEnv(16, scenario="mismatch")
    obs, _ = venv.reset(seed=list(range(16)))
    rng = np.random.default_rng(0)
    for _ in range(40):
        obs, *_ = venv.step(rng.uniform(-3.0, 3.0, (16, 1)))
    filt = make_filter("robust", venv.task, backend="numpy")
    k = filt.loop.step_index(obs[:, OBS_INDEX["t"]])
    x = obs[:, OBS_INDEX["alpha"] : OBS_INDEX["beta_dot"] + 1]
    y0, yf = obs[:, OBS_INDEX["ref_y0"]], obs[:, OBS_INDEX["ref_yf"]]
    u_kernel = filt.backup_loops[1].law_numpy(k, x, y0, yf - y0)[0]
    u_pol = np.clip(funnel_lin_tight(venv.task).act(obs).reshape(-1), -venv.task.u_max, venv.task.u_max)
    np.testing.assert_allclose(u_pol, u_kernel, rtol=1e-12, atol=1e-12)
    u23 = FunnelLinPolicy(venv.task).act(obs).reshape(-1)
    assert np.array_equal(FunnelLinPolicy(venv.task, e1_funnel_scale=1.0).act(obs).reshape(-1), u23)
    assert np.abs(np.clip(u23, -5, 5) - u_pol).max() > 1e-3
    with pytest.raises(ValueError, match="^e1_funnel_scale must be"):
        FunnelLinPolicy(venv.task, e1_funnel_scale=0.0)
