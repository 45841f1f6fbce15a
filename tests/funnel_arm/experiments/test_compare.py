"""``funnel-arm compare`` on a small configuration writes every file with the right columns."""

from __future__ import annotations

import csv

import pytest

from funnel_arm.cli import main
from funnel_arm.experiments.compare import SCENARIO_ORDER, scenario_seeds
from funnel_arm.experiments.evaluate import TABLE_COLUMNS
from runner.agents import shipped_agents
from runner.seeds import TRAIN_SEED_LIMIT


@pytest.fixture(scope="module")
def tiny_agent(tmp_path_factory, make_tiny_agent):
    """A TD3 agent after 150 steps (its quality does not matter here)."""
    return make_tiny_agent(tmp_path_factory.mktemp("agent"), "td3", 150, 1, "tiny-td3")


@pytest.mark.slow
def test_compare_small_configuration_writes_all_files(tiny_agent, tmp_path, capsys):
    out = tmp_path / "results"
    argv = ["compare", "--out", str(out), "--policies", "funnel-lin", "lqr", "--agents", str(tiny_agent) + ".zip"]
    argv += ["--episodes-random", "3", "--episodes-mismatch", "2", "--horizon", "0.5", "--solve-oracle"]
    assert main(argv) == 0
    with open(out / "benchmark.csv") as fh:
        reader = csv.DictReader(fh)
        rows = list(reader)
    assert tuple(reader.fieldnames) == TABLE_COLUMNS
    issue_columns = (
        "policy scenario episodes rms_error max_abs_error final_abs_error violation_fraction "
        "first_violation_time success_rate max_abs_u effort min_beta_margin"
    ).split()
    assert list(reader.fieldnames[:12]) == issue_columns and reader.fieldnames[12:14] == ["t_end", "rms_over_oracle"]
    assert [(r["policy"], r["scenario"]) for r in rows] == [
        (p, s) for s in SCENARIO_ORDER for p in ("funnel-lin", "lqr", "tiny-td3", "oracle")
    ]
    for r in rows:  # the oracle (solved into results/oracle for this short horizon) is below every policy
        assert float(r["rms_over_oracle"]) >= 1.0 - 1e-9 and (r["policy"] != "oracle" or r["rms_over_oracle"] == "1.0")
    episodes = {r["scenario"]: int(r["episodes"]) for r in rows}
    assert episodes == {"paper": 1, "long": 1, "random": 3, "mismatch": 2}
    for r in rows:
        assert float(r["rms_error"]) >= 0 and 0 <= float(r["success_rate"]) <= 1
    md = (out / "benchmark.md").read_text()
    assert "| " + " | ".join(TABLE_COLUMNS) + " |" in md and md.count("\n| tiny-td3 |") == 4
    with open(out / "episodes.csv") as fh:
        ep = list(csv.DictReader(fh))
    assert len(ep) == 3 * (1 + 1 + 3 + 2) and {int(e["seed"]) for e in ep} >= {TRAIN_SEED_LIMIT * 2}
    for r in rows:  # the cost per step of every policy (tests/funnel_arm/test_cost.py)
        assert r["policy"] == "oracle" or 0 < float(r["cpu_us_median"]) <= float(r["cpu_us_p99"])
    for png in ("paper_trajectories.png", "random_distribution.png", "realtime.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "benchmark.csv" in capsys.readouterr().out


def test_evaluation_seeds_are_held_out():
    for sc in SCENARIO_ORDER:
        assert min(scenario_seeds(sc, 100, 20)) >= TRAIN_SEED_LIMIT
    assert len(scenario_seeds("random", 100, 20)) == 100


@pytest.mark.slow
def test_shipped_agents_load(rl_extra):
    from runner.agents import load_agent

    for z in shipped_agents():
        agent = load_agent(z)
        assert agent.config["seed"] < TRAIN_SEED_LIMIT and agent.config["command"].startswith("funnel-arm train")


@pytest.mark.slow
def test_a_shipped_agent_meets_the_bar_on_paper(rl_extra):
    """At least one shipped agent tracks the paper scenario without leaving the funnel, with beta in B."""
    from runner.rollout import resolve_policy, run_episodes

    agents = shipped_agents()
    assert agents, "no shipped agents in train/agents/"
    results = {z.stem: run_episodes(resolve_policy(str(z)), "paper", [0]).episodes[0] for z in agents}
    passed = [n for n, ep in results.items() if ep["success"] and ep["violations"] == 0 and ep["min_beta_margin"] > 0]
    assert "sac" in passed, results
    shielded = {n for n in results if n.endswith("_filtered")}  # every agent behind a shield keeps them
    assert {"sac_robust_filtered", "ppo_robust_filtered"} <= shielded and shielded <= set(passed), results


@pytest.mark.slow
def test_cli_help_does_not_import_torch():
    import subprocess
    import sys

    code = "import sys; from funnel_arm.cli import build_parser; build_parser(); print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


@pytest.mark.slow
def test_retrain_trains_the_agents_again_from_their_json(tiny_agent, tmp_path, capsys):
    out = tmp_path / "results"
    argv = [
        "compare",
        "--out",
        str(out),
        "--retrain",
        "--retrain-timesteps",
        "120",
        "--agents",
        str(tiny_agent) + ".zip",
    ]
    argv += ["--policies", "lqr", "--scenarios", "paper", "--no-plots"]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "retrained tiny-td3" in printed and "retraining 1 agents took" in printed
    import json

    meta = json.loads((out / "agents" / "tiny-td3" / "model.json").read_text())
    old = json.loads(tiny_agent.with_suffix(".json").read_text())
    assert meta["timesteps_done"] == 120 and meta["algo"] == "td3" and meta["seed"] == old["seed"]
    assert meta["hyperparams"]["buffer_size"] == old["hyperparams"]["buffer_size"]
    with open(out / "benchmark.csv") as fh:
        assert [r["policy"] for r in csv.DictReader(fh)] == ["lqr", "tiny-td3", "oracle"]
