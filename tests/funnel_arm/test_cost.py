"""A controller's cost per step (CPU time) and its torque's chatter (``tv_per_s``) in every table."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import pytest

from funnel_arm.cli import main
from funnel_env.metrics import TIMING_COLUMNS, EpisodeRecorder, aggregate, cpu_stats
from tests import cli_snapshot  # the snapshot script's masks
from tests.conftest import results_of


def _rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def _check_cost(rows: list[dict[str, str]], policies: set[str]) -> None:
    """Every policy's row has finite positive CPU times (p99 >= median) and a finite torque variation."""
    assert {r["policy"] for r in rows} >= policies
    for r in rows:
        if r["policy"] == "oracle":  # not a feedback controller: no cost per step
            assert r["cpu_us_median"] == r["cpu_us_p99"] == ""
            continue
        med, p99, tv = float(r["cpu_us_median"]), float(r["cpu_us_p99"]), float(r["tv_per_s"])
        assert math.isfinite(med) and 0 < med <= p99 < math.inf, r
        assert math.isfinite(tv) and tv > 0, r


# -- tv_per_s ----------------------------------------------------------------------------------------------
def _single_env_episode(policy: str, scenario: str, seed: int, horizon: float) -> tuple[dict, np.ndarray, float]:
    from baselines import make_policy
    from funnel_env.env import FunnelArmEnv

    env = FunnelArmEnv(scenario, horizon=horizon)
    obs, _ = env.reset(seed=seed)
    pi = make_policy(policy, env.task)
    rec = EpisodeRecorder(env.dt, env.horizon)
    us = []
    while True:
        obs, _, term, trunc, info = env.step(pi.act(obs))
        rec.add(info)
        us.append(info["u"])
        if term or trunc:
            break
    return rec.summary(), np.array(us), env.dt


def test_tv_per_s_is_the_total_variation_of_the_recorded_torque_per_second():
    ep, u, dt = _single_env_episode("funnel-lin", "random", 2_000_003, 1.0)
    direct = sum(abs(b - a) for a, b in zip(u[:-1], u[1:], strict=True)) / (len(u) * dt)
    assert len(u) == 100 and direct > 0
    assert ep["tv_per_s"] == pytest.approx(direct, rel=1e-12)
    from funnel_env.metrics import summarize

    one = summarize([dt], [0.0], [0.1], [0.2], [3.0], dt, dt)  # one step: no variation
    assert one["tv_per_s"] == 0.0
    zigzag = summarize(dt * np.arange(1, 5), np.zeros(4), np.zeros(4) + 0.1, np.zeros(4) + 0.2, [1, -1, 1, -1], dt, 1)
    assert zigzag["tv_per_s"] == pytest.approx(6.0 / (4 * dt))


def test_tv_per_s_agrees_between_the_single_env_and_the_vector_env():
    from runner.rollout import resolve_policy, run_episodes

    seeds = [2_000_000, 2_000_005, 2_000_011]
    batch = run_episodes(resolve_policy("funnel-lin"), "random", seeds, horizon=1.0)
    for s, ep in zip(seeds, batch.episodes, strict=True):
        single = _single_env_episode("funnel-lin", "random", s, 1.0)[0]
        assert ep["tv_per_s"] > 0 and ep["tv_per_s"] == pytest.approx(single["tv_per_s"], rel=1e-6), s


def test_the_shipped_oracle_rows_get_tv_per_s_from_their_torques():
    """The shipped oracle.csv predates the metric: its rows get it from torques.npz, equal to a replay's."""
    from funnel_arm.experiments.oracle import ORACLE_DIR, _read_torques, oracle_episodes, torque_key
    from funnel_env.env import FunnelArmEnv

    seed = 2_000_000
    row = oracle_episodes("random", [seed], compute_missing=False)[seed]
    u = _read_torques(ORACLE_DIR)[torque_key("random", seed, 0.01, 3.0)]
    env = FunnelArmEnv("random")
    env.reset(seed=seed)
    rec = EpisodeRecorder(env.dt, env.horizon)
    for uk in u:
        rec.add(env.step(np.array([uk]))[4])
    replay = rec.summary()
    assert replay["rms_error"] == pytest.approx(row["rms_error"], rel=1e-6)  # the same episode
    assert row["tv_per_s"] > 0 and row["tv_per_s"] == pytest.approx(replay["tv_per_s"], rel=1e-9)


# -- the CPU time per step -------------------------------------------------------------------------------
def test_cpu_times_are_per_step_and_environment_and_pooled_over_the_batch():
    from runner.rollout import resolve_policy, run_episodes

    b = run_episodes(resolve_policy("lqr"), "random", [2_000_000, 2_000_001], horizon=0.5)
    assert b.cpu_us is not None and b.cpu_us.shape == (2 * 50,) and np.all(b.cpu_us > 0)
    s = b.summary()
    assert s["cpu_us_median"] == pytest.approx(np.median(b.cpu_us))
    assert s["cpu_us_p99"] == pytest.approx(np.percentile(b.cpu_us, 99))
    for ep in b.episodes:
        assert 0 < ep["cpu_us_median"] <= ep["cpu_us_p99"]
    assert cpu_stats([np.nan]) == dict.fromkeys(TIMING_COLUMNS)


def test_the_shield_is_part_of_a_shielded_policy_s_cost():
    from baselines.safety import SafetySpec
    from baselines.safety.wrappers import SafeVectorEnv
    from runner.rollout import make_eval_env

    venv = SafeVectorEnv(make_eval_env("paper", 2, horizon=0.1), SafetySpec(filter_name="predictive"))
    venv.reset(seed=[0, 1])
    assert venv.shield_cpu_ns == 0
    venv.step(np.zeros((2, 1)))
    assert venv.shield_cpu_ns > 0


def test_a_shipped_row_has_cpu_times_only_if_its_file_has_them(tmp_path):
    from funnel_arm.experiments.oracle import shipped_mpc_episodes

    eps = shipped_mpc_episodes("paper", [2_000_000])
    assert eps, "the shipped MPC results have the paper episode"
    s = aggregate(eps)
    have = all(e.get("cpu_us_median") is not None for e in eps)
    assert (s["cpu_us_median"] is not None) == have and (s["tv_per_s"] is not None) == all(
        e.get("tv_per_s") is not None for e in eps
    )
    (tmp_path / "episodes.csv").write_text(
        "policy,scenario,seed,dt,horizon,cpu_us_median,cpu_us_p99,rms_error\n"
        "mpc,paper,2000000,0.01,3.0,900.0,2500.0,0.001\n".replace(
            ",rms_error",
            ",rms_error,steps,t_end,completed,"
            "max_abs_error,final_abs_error,violations,violation_fraction,first_violation_time,max_funnel_ratio,"
            "min_beta_margin,left_B,effort,max_abs_u,success",
        ).replace(",0.001\n", ",0.001,300,3.0,True,0.01,0.0,0,0.0,,0.5,0.2,False,1.0,1.0,True\n")
    )
    s = aggregate(shipped_mpc_episodes("paper", [2_000_000], tmp_path))
    assert (s["cpu_us_median"], s["cpu_us_p99"], s["tv_per_s"]) == (900.0, 2500.0, None)


def test_a_policy_s_episodes_file_has_its_cpu_times(tmp_path):
    """``funnel-arm oracle --policy NAME`` (how the shipped MPC rows are made) writes the CPU times per step."""
    from funnel_arm.experiments.oracle import read_episodes, run_policy_many, shipped_mpc_episodes

    run_policy_many("lqr", "paper", [2_000_000], tmp_path, horizon=0.3, workers=0)
    (row,) = read_episodes(tmp_path)
    assert 0 < row["cpu_us_median"] <= row["cpu_us_p99"] and row["tv_per_s"] > 0
    assert shipped_mpc_episodes("paper", [2_000_000], tmp_path) is None  # not an MPC row


# -- every table -------------------------------------------------------------------------------------------
def test_evaluate_reports_the_cost_of_a_policy(tmp_path, capsys):
    out = tmp_path / "ev"
    argv = ["evaluate", "--policy", "funnel-lin", "--scenario", "random", "--episodes", "3", "--horizon", "0.5"]
    assert main([*argv, "--no-oracle", "--out", str(out)]) == 0
    _check_cost(_rows(out / "evaluation.csv"), {"funnel-lin"})
    eps = _rows(out / "episodes.csv")
    assert len(eps) == 3 and all(0 < float(e["cpu_us_median"]) <= float(e["cpu_us_p99"]) for e in eps)
    assert "cpu_us_median" in capsys.readouterr().out


@pytest.mark.slow
def test_compare_reports_the_cost_of_every_policy(tmp_path, rl_extra):
    out = tmp_path / "cmp"
    argv = [
        "compare",
        "--out",
        str(out),
        "--policies",
        "funnel-lin",
        "lqr",
        "--agents",
        "train/agents/ppo.zip",
        "train/agents/sac_filtered.zip",
        "--episodes-random",
        "2",
        "--episodes-mismatch",
        "2",
        "--horizon",
        "0.3",
        "--no-oracle",
    ]
    assert main(argv) == 0
    rows = _rows(out / "benchmark.csv")
    assert len(rows) == 4 * 4
    _check_cost(rows, {"funnel-lin", "lqr", "ppo", "sac_filtered"})
    md = (out / "benchmark.md").read_text()
    assert "cpu_us_median" in md and "measured live" in md


def test_robustness_reports_the_cost_of_every_policy(tmp_path):
    out = tmp_path / "rob"
    argv = [
        "robustness",
        "--out",
        str(out),
        "--policies",
        "lqr",
        "funnel-lin",
        "--criteria",
        "dt",
        "torque_noise",
        "--levels",
        "dt=0.01,0.02",
        "torque_noise=0.1",
        "--seeds",
        "2",
        "--horizon",
        "0.2",
        "--workers",
        "0",
        "--no-plots",
        "--no-map",
    ]
    assert main(argv) == 0
    rows = _rows(out / "robustness.csv")
    assert len(rows) == 2 * 3
    _check_cost(rows, {"lqr", "funnel-lin"})


# -- the identity checks ignore the timings, and only them ----------------------------------------------------
def _table(path: Path, cpu: float, rms: float) -> Path:
    from funnel_arm.experiments.evaluate import TABLE_COLUMNS
    from runner.files import write_csv

    row = dict.fromkeys(TABLE_COLUMNS, 1.0) | {"policy": "lqr", "scenario": "paper", "rms_error": rms}
    row |= {"cpu_us_median": cpu, "cpu_us_p99": 2 * cpu}
    write_csv(path, [row], TABLE_COLUMNS)
    return path


def test_identity_checks_ignore_the_timing_columns_and_nothing_else(tmp_path):
    from funnel_arm.experiments.evaluate import format_table

    base = _table(tmp_path / "a.csv", 10.0, 0.01)
    timing = _table(tmp_path / "b.csv", 12.5, 0.01)
    result = _table(tmp_path / "c.csv", 10.0, 0.02)
    assert base.read_bytes() != timing.read_bytes()  # the files differ in their timings ...
    assert results_of(base) == results_of(timing)  # ... which the checks leave out
    assert results_of(base) != results_of(result)  # but not a result
    assert not set(TIMING_COLUMNS) & set(results_of(base)[0])
    # the snapshot script: in CSV files and in printed and Markdown tables
    text = {p: p.read_text() for p in (base, timing, result)}
    assert cli_snapshot._mask_csv(text[base]) == cli_snapshot._mask_csv(text[timing])
    assert cli_snapshot._mask_csv(text[base]) != cli_snapshot._mask_csv(text[result])
    for md in (False, True):
        printed = {p: format_table(_rows(p), markdown=md) for p in (base, timing, result)}
        masked = {p: cli_snapshot._mask_text(t, tmp_path) for p, t in printed.items()}
        assert printed[base] != printed[timing] and masked[base] == masked[timing], md
        assert masked[base] != masked[result], md


def test_compare_takes_the_shipped_rows_of_both_mpcs(tmp_path):
    """The default comparison reads ``mpc`` and ``mpc-funnel`` from ``docs/results/mpc``, with their CPU times."""
    from funnel_arm.experiments.compare import SCENARIO_ORDER, CompareConfig, _compare

    rows = _compare(tmp_path, [], CompareConfig(), None, shipped_mpc=True)
    got = {(r["policy"], r["scenario"]) for r in rows}
    assert {(p, s) for p in ("mpc", "mpc-funnel") for s in SCENARIO_ORDER} <= got
    for r in rows:
        if r["policy"] in ("mpc", "mpc-funnel"):
            assert r["success_rate"] == 1.0 and float(r["rms_over_oracle"]) >= 1.0
            assert 0 < r["cpu_us_median"] <= r["cpu_us_p99"]  # the shipped files carry their CPU times
