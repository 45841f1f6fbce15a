"""Bad input is named by what it is, before any work: the control period's range, a damaged agent among
robustness policies, a plant grid on scenarios without a box of plants.
"""

from __future__ import annotations

import shutil

import gymnasium as gym
import pytest

import funnel_env  # noqa: F401 - registers FunnelArm-v0
from tests.conftest import assert_user_error, require

ROOT = funnel_env.__file__.rsplit("/", 2)[0]


@pytest.mark.parametrize("dt", [1e-9, 1e-7, 2.0])
def test_a_control_period_out_of_range_names_dt_and_its_range(dt):
    from funnel_env.config import MAX_DT, MIN_DT

    with pytest.raises(ValueError, match=rf"^dt must lie in \[{MIN_DT:g}, {MAX_DT:g}\] s") as info:
        gym.make("FunnelArm-v0", dt=dt)
    assert "horizon" not in str(info.value)


def test_a_long_horizon_at_a_small_dt_still_names_the_horizon():
    with pytest.raises(ValueError, match="horizon must be at most"):
        gym.make("FunnelArm-v0", dt=1e-6, horizon=100.0)


def test_a_damaged_agent_among_robustness_policies_is_named_before_any_job(tmp_path, cli, monkeypatch):
    require("rl")  # the agent is loaded (and found damaged) by stable-baselines3's code
    import funnel_arm.experiments.robustness as rb

    shutil.copy(f"{ROOT}/train/agents/sac.json", tmp_path / "bad.json")
    (tmp_path / "bad.zip").write_text("garbage")
    monkeypatch.setattr(rb, "run_cell", lambda *a: pytest.fail("a job ran"))
    argv = ["robustness", "--policies", "lqr", str(tmp_path / "bad.zip"), "--criteria", "delay", "--levels", "2"]
    argv += ["--seeds", "1", "--horizon", "0.2", "--no-map", "--no-plots", "--workers", "0"]
    rc, _, err = cli([*argv, "--out", str(tmp_path / "rob")])
    assert_user_error(rc, err, "--policies", "bad", "bad.zip")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.json", "bad.zip"]


@pytest.mark.parametrize("scenarios", [["paper"], ["paper", "random", "long"]])
def test_a_plant_grid_on_scenarios_without_a_box_is_refused_naming_the_flag(scenarios, tmp_path, cli):
    argv = ["attack", "--filter", "none", "--adversaries", "adv-bang", "--scenarios", *scenarios]
    rc, _, err = cli([*argv, "--plant-grid", "3", "--out", str(tmp_path / "att")])
    assert_user_error(rc, err, "--plant-grid", "mismatch")
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize(
    "argv, words",
    [
        (["evaluate", "--policy", "lqr", "--horizon", "0.1", "--out", ""], ["--out", "empty"]),
        (["oracle", "--policy", "lqr", "--horizon", "0.1", "--out", ""], ["--out", "empty"]),
        (["oracle", "--policy", "lqr", "--horizon", "0.1", "--out", "FILE"], ["--out", "FILE", "not a directory"]),
    ],
    ids=["evaluate empty", "oracle empty", "oracle a file"],
)
def test_an_empty_or_file_out_is_refused_before_any_episode(argv, words, tmp_path, cli, monkeypatch):
    import funnel_arm.experiments.oracle as orc
    import runner.rollout

    monkeypatch.chdir(tmp_path)
    (tmp_path / "FILE").write_text("mine")
    monkeypatch.setattr(runner.rollout, "run_episodes", lambda *a, **k: pytest.fail("an episode ran"))
    monkeypatch.setattr(orc, "policy_episode", lambda *a, **k: pytest.fail("an episode ran"))
    rc, _, err = cli(argv)
    assert_user_error(rc, err, *words)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["FILE"] and (tmp_path / "FILE").read_text() == "mine"
