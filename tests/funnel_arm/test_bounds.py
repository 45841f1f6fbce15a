"""Counts are bounded before any work: episode counts of every command, the seeds of a sweep.

The library refuses a count out of range naming its parameter; the command line names the flag, in one line.
"""

from __future__ import annotations

import pytest

from tests.conftest import assert_user_error

HUGE = "1000000000"


@pytest.mark.parametrize(
    "argv, flag",
    [
        (["oracle", "--episodes", HUGE, "--out", "X"], "--episodes"),
        (["oracle", "--policy", "lqr", "--episodes", HUGE, "--out", "X"], "--episodes"),
        (["evaluate", "--policy", "lqr", "--episodes", HUGE], "--episodes"),
        (["compare", "--episodes-random", HUGE, "--out", "X"], "--episodes-random"),
        (["compare", "--episodes-mismatch", HUGE, "--out", "X"], "--episodes-mismatch"),
        (["attack", "--filter", "none", "--episodes-random", HUGE, "--out", "X"], "--episodes-random"),
        (["attack", "--filter", "none", "--episodes-mismatch", HUGE, "--out", "X"], "--episodes-mismatch"),
        (["attack", "--filter", "none", "--batch", HUGE, "--out", "X"], "--batch"),
    ],
    ids=lambda v: " ".join(v) if isinstance(v, list) else v,
)
def test_episode_counts_are_bounded_naming_the_flag(argv, flag, tmp_path, cli, monkeypatch):
    from runner.seeds import MAX_EPISODES

    monkeypatch.chdir(tmp_path)
    rc, _, err = cli(argv)
    assert_user_error(rc, err, flag, f"{MAX_EPISODES}")
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("seeds", ["0-999999", "0-29999", "0-500,600-1200"])
def test_sweep_seeds_are_bounded_naming_the_flag(seeds, tmp_path, cli, monkeypatch, rl_extra):
    from funnel_arm.experiments import sweep

    monkeypatch.setattr(sweep, "sweep", lambda *a, **k: pytest.fail("the sweep was planned"))
    rc, _, err = cli(["sweep", "--algos", "ppo", "--seeds", seeds, "--out", str(tmp_path / "X")])
    assert_user_error(rc, err, "--seeds", f"{sweep.MAX_SWEEP_SEEDS}")
    assert not list(tmp_path.iterdir())


def test_the_library_bounds_counts_naming_the_parameter(tmp_path):
    from funnel_arm.experiments.oracle import run_policy_many, solve_many
    from funnel_arm.experiments.sweep import MAX_SWEEP_SEEDS, parse_seeds
    from runner.rollout import resolve_policy, run_episodes
    from runner.seeds import MAX_EPISODES

    too_many = range(MAX_EPISODES + 1)
    with pytest.raises(ValueError, match=rf"seeds.*{MAX_EPISODES}"):
        run_episodes(resolve_policy("lqr"), "paper", too_many, horizon=0.1)
    with pytest.raises(ValueError, match=rf"seeds.*{MAX_EPISODES}"):
        solve_many("paper", list(too_many), tmp_path / "o", horizon=0.1, workers=0)
    with pytest.raises(ValueError, match=rf"seeds.*{MAX_EPISODES}"):
        run_policy_many("lqr", "paper", list(too_many), tmp_path / "p", horizon=0.1, workers=0)
    with pytest.raises(ValueError, match=rf"seeds.*{MAX_SWEEP_SEEDS}"):
        parse_seeds(f"0-{MAX_SWEEP_SEEDS}")
    assert len(parse_seeds(f"0-{MAX_SWEEP_SEEDS - 1}")) == MAX_SWEEP_SEEDS
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("command", ["train", "sweep"])
def test_the_number_of_training_envs_is_bounded_naming_the_flag(command, tmp_path, cli, monkeypatch, rl_extra):
    from funnel_arm.experiments import sweep
    from funnel_env.vector import MAX_ARM_STEPS

    monkeypatch.setattr(sweep, "sweep", lambda *a, **k: pytest.fail("the sweep was planned"))
    argv = [command, "--n-envs", "100000000", "--timesteps", "64", "--out", str(tmp_path / "X")]
    rc, _, err = cli(argv + (["--algos", "ppo", "--seeds", "0"] if command == "sweep" else []))
    assert_user_error(rc, err, "--n-envs", f"{MAX_ARM_STEPS}")
    assert not list(tmp_path.iterdir())


BEYOND_INT64 = "10101010101010101010"


@pytest.mark.parametrize(
    "argv, flag",
    [
        (["train", "--timesteps", BEYOND_INT64, "--out", "X"], "--timesteps"),
        (["sweep", "--algos", "sac", "--seeds", "0", "--timesteps", BEYOND_INT64, "--out", "X"], "--timesteps"),
        (["tune", "--algo", "sac", "--trials", "1", "--timesteps", BEYOND_INT64, "--study-dir", "X"], "--timesteps"),
        (["compare", "--retrain", "--retrain-timesteps", BEYOND_INT64, "--out", "X"], "--retrain-timesteps"),
    ],
    ids=lambda v: " ".join(v) if isinstance(v, list) else v,
)
def test_training_steps_are_bounded_naming_the_flag(argv, flag, tmp_path, cli, monkeypatch, rl_extra):
    """A step count no run could reach (here beyond int64) is refused before a study, run or stage is made."""
    from train.config import MAX_TIMESTEPS

    monkeypatch.chdir(tmp_path)
    rc, _, err = cli(argv)
    assert_user_error(rc, err, flag, f"[1, {MAX_TIMESTEPS}]")
    assert not list(tmp_path.iterdir())


def test_a_hyperparameter_file_beyond_the_step_bound_is_refused(tmp_path):
    from train.config import MAX_TIMESTEPS, split_hyperparams

    with pytest.raises(ValueError, match=rf"n_timesteps must be in \[1, {MAX_TIMESTEPS}\]"):
        split_hyperparams({"policy": "MlpPolicy", "n_timesteps": MAX_TIMESTEPS + 1})


@pytest.mark.parametrize("command", [["evaluate", "--policy", "lqr"], ["compare"]], ids=["evaluate", "compare"])
def test_no_oracle_and_solve_oracle_exclude_each_other(command, tmp_path, cli, monkeypatch):
    monkeypatch.chdir(tmp_path)
    rc, _, err = cli([*command, "--no-oracle", "--solve-oracle", "--out", "X"])
    assert_user_error(rc, err, "--solve-oracle", "--no-oracle")
    assert not list(tmp_path.iterdir())
