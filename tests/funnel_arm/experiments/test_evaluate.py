"""Evaluation of scripted policies and saved agents: one loop, the same metrics as a plain episode loop."""

from __future__ import annotations

import csv
import json

import gymnasium as gym
import numpy as np
import pytest

import funnel_env  # noqa: F401
from baselines import make_policy
from funnel_arm.cli import main
from funnel_arm.experiments.evaluate import TABLE_COLUMNS
from funnel_env.metrics import EpisodeRecorder
from runner.agents import load_agent
from runner.rollout import PolicySpec, resolve_policy, run_episodes


@pytest.fixture(scope="module")
def tiny_agent(tmp_path_factory, make_tiny_agent):
    """A SAC agent after 200 steps (its quality does not matter here)."""
    return make_tiny_agent(tmp_path_factory.mktemp("agent"), "sac", 200, 0, "run")


def _sequential(policy_factory, scenario, seed, **env_kwargs):
    env = gym.make("FunnelArm-v0", scenario=scenario, **env_kwargs)
    policy = policy_factory(env.unwrapped.task)
    obs, _ = env.reset(seed=seed)
    rec = EpisodeRecorder(env.unwrapped.dt, env.unwrapped.horizon)
    done = False
    while not done:
        action, _ = policy.predict(obs[None], deterministic=True)
        obs, _, term, trunc, info = env.step(action[0])
        rec.add(info)
        done = term or trunc
    return rec.summary()


def test_batched_evaluation_matches_one_episode_at_a_time():
    seeds = [2_000_000, 2_000_001, 2_000_002]
    batch = run_episodes(PolicySpec("funnel-lin"), "random", seeds)
    assert len(batch.episodes) == 3
    for s, ep in zip(seeds, batch.episodes, strict=True):
        ref = _sequential(lambda task: make_policy("funnel-lin", task), "random", s)
        assert ep["steps"] == ref["steps"] == 300
        for k in ("rms_error", "max_abs_error", "effort", "min_beta_margin", "max_funnel_ratio", "tv_per_s"):
            assert ep[k] == pytest.approx(ref[k], rel=1e-9, abs=1e-12)
    # different seeds are different episodes
    assert len({round(ep["rms_error"], 12) for ep in batch.episodes}) == 3


@pytest.mark.slow
def test_saved_agent_evaluates_like_its_policy(tiny_agent):
    spec = resolve_policy(str(tiny_agent.with_suffix(".zip")))
    assert spec.agent is not None and spec.env_kwargs == {"normalize_action": True}
    batch = run_episodes(spec, "paper", [0], record=True)
    agent = load_agent(tiny_agent)
    ref = _sequential(lambda task: agent, "paper", 0, normalize_action=True)
    assert batch.episodes[0]["rms_error"] == pytest.approx(ref["rms_error"], rel=1e-6)
    assert batch.obs.shape[1] == batch.episodes[0]["steps"] + 1 or np.isnan(batch.obs[0, -1, 0])
    assert np.all(np.abs(batch.u[0][: batch.episodes[0]["steps"]]) <= 5.0 + 1e-12)


@pytest.mark.slow
def test_evaluate_cli_writes_table_csv_json(tiny_agent, tmp_path, capsys):
    rc = main(
        [
            "evaluate",
            "--policy",
            str(tiny_agent) + ".zip",
            "--scenario",
            "random",
            "--episodes",
            "3",
            "--out",
            str(tmp_path),
        ]
    )
    assert rc == 0
    printed = capsys.readouterr().out
    assert "rms_error" in printed and "random" in printed
    with open(tmp_path / "evaluation.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert tuple(rows[0].keys()) == TABLE_COLUMNS and rows[0]["episodes"] == "3"
    doc = json.loads((tmp_path / "evaluation.json").read_text())
    assert doc["seeds"] == [2_000_000, 2_000_001, 2_000_002] and doc["summary"]["episodes"] == 3
    with open(tmp_path / "episodes.csv") as fh:
        assert len(list(csv.DictReader(fh))) == 3


def test_evaluate_cli_scripted_policy_and_bad_names(tmp_path, capsys):
    assert main(["evaluate", "--policy", "funnel-lin", "--scenario", "paper"]) == 0
    out = capsys.readouterr().out
    line = next(ln for ln in out.splitlines() if ln.startswith("funnel-lin"))
    assert line.split()[1] == "paper"
    assert main(["evaluate", "--policy", "no-such-policy"]) == 2
    assert "funnel-lin" in capsys.readouterr().err  # the message lists the allowed names
    assert main(["evaluate", "--policy", "lqr", "--scenario", "moon"]) == 2
    assert "scenario" in capsys.readouterr().err


def test_the_evaluate_study_owns_its_staged_output(tmp_path):
    """``evaluate`` (the library call of ``funnel-arm evaluate``) writes its files into ``out`` when complete."""
    from funnel_arm.experiments.evaluate import EVALUATE_OUTPUTS, evaluate
    from funnel_env.errors import ParamError

    res = evaluate("lqr", "random", [2_000_000, 2_000_001], horizon=0.2, out=tmp_path / "ev", oracle="none")
    assert res.out == tmp_path / "ev" and [r["policy"] for r in res.rows] == ["lqr"]
    assert res.rows[0]["episodes"] == 2 and res.batch.seeds == [2_000_000, 2_000_001]
    assert sorted(p.name for p in res.out.iterdir()) == sorted(EVALUATE_OUTPUTS[:3])
    assert evaluate("lqr", "paper", [0], horizon=0.1, oracle="none").out is None  # no out: nothing written
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep")
    for kwargs, param in (({"oracle": "maybe"}, "oracle"), ({"scenario": "moon"}, "scenario"), ({}, "out")):
        with pytest.raises(ParamError) as exc:
            evaluate("lqr", **{"horizon": 0.1, "out": tmp_path / "mine", **kwargs})
        assert exc.value.param == param, exc.value
    assert (tmp_path / "mine" / "notes.txt").read_text() == "keep"
