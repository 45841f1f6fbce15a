"""Tests of ``funnel-arm reproduce``: the paper's claims over 0-3 s, sampled vs continuous, stop event, CLI."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from baselines import reproduce as rp
from baselines.reproduce import ClosedLoop, simulate_continuous, simulate_sampled, summarize_run
from funnel_env.dynamics import BETA_COS_BOUND


@pytest.fixture(scope="module")
def paper_runs():
    return {c: simulate_continuous(ClosedLoop.from_scenario(c, "paper"), 3.0) for c in rp.CONTROLLERS}


@pytest.mark.parametrize("c", rp.CONTROLLERS)
def test_paper_claims_over_0_3_s(paper_runs, c):
    """Fig. 4/5: e0 inside its funnel, every phi_i|e_i| < 1, beta in B, y follows y_ref within phi0."""
    run = paper_runs[c]
    s = summarize_run(run)
    assert s["success"] and s["t_end"] == 3.0 and s["first_violation_time"] is None
    assert np.all(np.abs(run.e0) < run.width0)
    assert np.all(run.ratio < 1.0)
    assert np.all(np.cos(run.x[:, 1]) > BETA_COS_BOUND)
    err = run.y - run.y_ref
    assert np.all(np.abs(err) < run.width0)  # the output error inside the output funnel too
    assert s["max_abs_error"] < 0.1 and s["rms_error"] < 0.05 and abs(s["final_error"]) < 0.03
    assert s["max_abs_u"] < 2.5  # modest torques, as in Fig. 4c


def test_lin_matches_the_leads_independent_check(paper_runs):
    """Radau on a plain numpy RHS (lead's check): max|u| 1.53, max|beta| 0.464, ratios 0.587/0.936/0.031."""
    s = summarize_run(paper_runs["lin"])
    assert s["max_abs_u"] == pytest.approx(1.53, abs=0.005)
    assert s["max_abs_beta"] == pytest.approx(0.464, abs=0.0005)
    np.testing.assert_allclose(s["max_ratio"], [0.587, 0.936, 0.031], atol=0.0006)
    assert s["max_abs_error"] == pytest.approx(0.0705, abs=0.00005)


@pytest.mark.parametrize("c", rp.CONTROLLERS)
def test_fast_rhs_and_event_equal_the_numpy_ones(c):
    loop = ClosedLoop.from_scenario(c, "paper")
    rng = np.random.default_rng(7)
    for _ in range(30):
        t = float(rng.uniform(0, 8))
        s = loop.initial_state() + rng.normal(scale=0.05, size=loop.dim)
        np.testing.assert_allclose(loop.rhs_fast(t, s), loop.rhs_numpy(t, s), rtol=1e-9, atol=1e-9)
        assert loop.event_fast(t, s) == pytest.approx(loop.event_numpy(t, s), abs=1e-9)


def test_straightforward_radau_agrees_on_a_short_run():
    """The benchmark's baseline path (numpy RHS, Radau) and the fast path give the same run to 1e-6."""
    loop = ClosedLoop.from_scenario("lin", "paper")
    a = simulate_continuous(loop, 0.5, method="Radau", fast=False)
    b = simulate_continuous(loop, 0.5)
    np.testing.assert_allclose(a.x, b.x, atol=1e-6)
    np.testing.assert_allclose(a.u, b.u, atol=1e-6)


@pytest.mark.slow
def test_sampled_1ms_agrees_with_continuous(paper_runs):
    """(23) sampled at 1 ms stays close to the continuous loop; (24) too, with the ZOH delay of its fast observer."""
    tol = {"lin": (3e-4, 0.05, 0.01), "hg": (0.02, 2.5, 0.3)}
    for c in rp.CONTROLLERS:
        cont = paper_runs[c]
        samp = simulate_sampled(c, "paper", 3.0, 1e-3)
        assert summarize_run(samp)["success"]
        idx = np.round(samp.t / 1e-3).astype(int)
        np.testing.assert_allclose(cont.t[idx], samp.t, atol=1e-9)
        ty, tu, tr = tol[c]
        assert np.max(np.abs(cont.y[idx] - samp.y)) < ty
        assert np.max(np.abs(cont.u[idx] - samp.u)) < tu
        assert np.max(np.abs(cont.ratio[idx] - samp.ratio)) < tr


def test_run_stops_cleanly_at_a_funnel_violation():
    """Over the long horizon (24) loses e2's funnel at about 3.94 s: the event stops the run there."""
    run = simulate_continuous(ClosedLoop.from_scenario("hg", "paper"), 8.0)
    s = summarize_run(run)
    assert run.stopped and run.extra["status"] == 1
    assert 3.9 < s["t_end"] < 4.0 and s["first_violation_time"] == s["t_end"]
    assert not s["success"]
    assert max(s["max_ratio"]) == pytest.approx(1.0, abs=1e-6)


@pytest.mark.slow
def test_cli_writes_figures_and_summary(tmp_path, capsys):
    import argparse

    pytest.importorskip("matplotlib", reason="needs the plots extra (matplotlib): pip install 'funnel-arm[plots]'")
    parser = argparse.ArgumentParser()
    from funnel_arm.commands import reproduce as cmd

    cmd.add_arguments(parser)
    args = parser.parse_args(["--horizon", "0.5", "--out", str(tmp_path)])
    assert cmd.run(args) == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert set(summary) == {"lin", "hg"}
    for v in summary.values():
        assert tuple(v) == rp.SUMMARY_KEYS and len(v["max_ratio"]) == 3
        assert v["t_end"] == 0.5 and v["success"] is True and v["nfev"] > 0
    for name in ("fig4a_e0.png", "fig4b_angles.png", "fig4c_u.png", "fig5_output.png"):
        assert (tmp_path / name).stat().st_size > 1000
    args = parser.parse_args(["--mode", "sampled", "--dt", "0.01", "--horizon", "0.3", "--controllers", "lin"])
    assert cmd.run(args) == 0
    assert "sampled, dt = 0.01" in capsys.readouterr().out
    with pytest.raises(ValueError, match="--controllers"):
        cmd.run(parser.parse_args(["--controllers", "pid"]))


def test_closed_loop_rejects_bad_input():
    with pytest.raises(ValueError, match="controller"):
        ClosedLoop.from_scenario("naive", "paper")
    with pytest.raises(ValueError, match="gain_cap"):
        ClosedLoop.from_scenario("lin", "paper", gain_cap=math.inf)
    with pytest.raises(ValueError, match="horizon"):
        simulate_continuous(ClosedLoop.from_scenario("lin", "paper"), -1.0)
