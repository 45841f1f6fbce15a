"""Issue 10, training and saved agents: no run mixes with an earlier one, eval.csv survives kills and
resumes, hyperparameters and flags are checked before any work, agents that do not fit are named."""

from __future__ import annotations

import csv
import json
import os
import shutil

import gymnasium as gym
import numpy as np
import pytest

for _mod in ("stable_baselines3", "torch", "yaml"):
    pytest.importorskip(_mod, reason=f"needs the rl extra ({_mod}): pip install 'funnel-arm[rl]'")

import train.callbacks as train_callbacks  # noqa: E402
import train.runs as train_store  # noqa: E402
from train.run_config import TrainConfig  # noqa: E402
from train.trainer import train  # noqa: E402


class Killed(BaseException):
    """Stands for SIGKILL: nothing of the trainer's own clean-up runs."""


def _timesteps(path):
    with open(path, newline="") as fh:
        return [int(r["timesteps"]) for r in csv.DictReader(fh)]


@pytest.mark.slow
def test_killed_run_resumes_with_eval_csv_cut_to_the_checkpoint(tmp_path, monkeypatch, make_tiny_hyperparams):
    hp = make_tiny_hyperparams(tmp_path, "sac")
    out = tmp_path / "run"
    kw = dict(hyperparams=hp, eval_freq=100, eval_episodes=1, checkpoint_freq=200)
    real = train_callbacks.evaluate_now

    def killed_at_400(model, *args, **kwargs):
        if model.num_timesteps >= 400:
            raise Killed
        return real(model, *args, **kwargs)

    monkeypatch.setattr(train_callbacks, "evaluate_now", killed_at_400)
    with pytest.raises(Killed):
        train(TrainConfig(algo="sac", scenario="random", timesteps=600, seed=0, **kw), out, progress_bar=False)
    assert json.loads((out / "checkpoint" / "state.json").read_text())["timesteps_done"] == 200
    assert _timesteps(out / "eval.csv") == [100, 200, 300]  # the row at 300 is after the checkpoint
    with open(out / "eval.csv", "a") as fh:  # and a row cut by the kill
        fh.write("400,random,1,0.1")
    # a fresh run never mixes with it
    with pytest.raises(ValueError, match="already holds a training run"):
        train(TrainConfig(algo="sac", scenario="random", timesteps=600, seed=5, **kw), out, progress_bar=False)
    monkeypatch.setattr(train_callbacks, "evaluate_now", real)
    train(TrainConfig(algo="sac", scenario="random", timesteps=600, seed=0, **kw), out, resume=True, progress_bar=False)
    assert _timesteps(out / "eval.csv") == [100, 200, 300, 400, 500, 600]


def test_a_fresh_run_refuses_anything_of_an_earlier_run(tmp_path, make_tiny_hyperparams, cli, user_error):
    hp = make_tiny_hyperparams(tmp_path, "sac")
    for entry in ("eval.csv", "best.zip", "tb"):
        out = tmp_path / f"run-{entry}"
        out.mkdir()
        (out / entry).mkdir() if entry == "tb" else (out / entry).write_text("old")
        rc, stdout, err = cli(["train", "--out", str(out), "--hyperparams", str(hp), "--timesteps", "50"])
        user_error(rc, err, "--out", entry, "--resume")
        assert sorted(p.name for p in out.iterdir()) == [entry]


def test_eval_csv_is_written_whole(tmp_path, monkeypatch):
    """Every evaluation rewrites eval.csv atomically: a kill while writing leaves the previous file."""
    rows = [{c: 1 for c in train_store.EVAL_COLUMNS}]
    path = tmp_path / "eval.csv"
    train_store.write_eval_rows(path, rows)
    before = path.read_bytes()

    def crash(*args, **kwargs):
        raise Killed

    monkeypatch.setattr(os, "replace", crash)  # the one atomic writer, runner.files.atomic_write, uses it
    with pytest.raises(Killed):
        train_store.write_eval_rows(path, rows * 2)
    assert path.read_bytes() == before and [p.name for p in tmp_path.iterdir()] == ["eval.csv"]


@pytest.mark.parametrize(
    ("entry", "words"),
    [
        ({"learning_rate": "fast"}, ["learning_rate", "number > 0"]),
        ({"gamma": 2}, ["gamma"]),
        ({"batch_size": 0}, ["batch_size"]),
        ({"not_a_key": 1}, ["unknown hyperparameter 'not_a_key'", "SAC"]),
        ({"n_timesteps": "lots"}, ["n_timesteps"]),
        ({"policy_kwargs": "dict(net_arch=[16, 16]"}, ["policy_kwargs"]),
    ],
)
def test_bad_hyperparameters_are_named_before_any_work(entry, words, tmp_path, make_tiny_hyperparams, cli, user_error):
    hp = make_tiny_hyperparams(tmp_path, "sac", **entry)
    out = tmp_path / "run"
    rc, stdout, err = cli(["train", "--out", str(out), "--hyperparams", str(hp), "--timesteps", "50"])
    user_error(rc, err, *words)
    assert not out.exists()


@pytest.mark.parametrize(
    ("argv", "words"),
    [
        (["--env-kwarg", "bogus=1"], ["--env-kwarg", "bogus"]),
        (["--env-kwarg", "x0=[0,"], ["--env-kwarg", "x0=[0,", "YAML"]),
        (["--env-kwarg", "dt=0"], ["--env-kwarg", "dt"]),
        (["--env-kwarg", "novalue"], ["--env-kwarg", "KEY=VALUE"]),
        (["--eval-freq", "-1"], ["--eval-freq", ">= 0"]),
        (["--checkpoint-freq", "-1"], ["--checkpoint-freq", ">= 0"]),
        (["--eval-episodes", "0"], ["--eval-episodes", ">= 1"]),
        (["--timesteps", "0"], ["--timesteps"]),
        (["--seed", "1000000"], ["--seed"]),
        (["--scenario", "moon"], ["--scenario"]),
        (["--hyperparams", "no-such.yml"], ["--hyperparams", "no-such.yml"]),
    ],
)
def test_train_flags_are_checked_before_any_work(argv, words, tmp_path, cli, user_error):
    out = tmp_path / "run"
    rc, stdout, err = cli(["train", "--out", str(out), "--timesteps", "50", *argv])
    user_error(rc, err, *words)
    assert not out.exists() and stdout == ""


def test_train_function_rejects_bad_frequencies(tmp_path):
    for kw in ({"eval_freq": -1}, {"checkpoint_freq": -1}, {"eval_episodes": 0}):
        with pytest.raises(ValueError, match=next(iter(kw))):
            TrainConfig(algo="sac", scenario="random", timesteps=50, seed=0, **kw)
    assert not (tmp_path / "r").exists()


def test_train_out_that_is_a_file(tmp_path, cli, user_error):
    f = tmp_path / "f"
    f.write_text("x")
    rc, _, err = cli(["train", "--out", str(f), "--timesteps", "50"])
    user_error(rc, err, "--out", "not a directory")


@pytest.fixture(scope="module")
def two_action_agent(tmp_path_factory):
    """A SAC model for 17 observations and two actions (not FunnelArm-v0's one torque)."""
    from stable_baselines3 import SAC

    class TwoActions(gym.Env):
        observation_space = gym.spaces.Box(-np.inf, np.inf, (17,), np.float64)
        action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)

    from runner.agents import save_agent

    d = tmp_path_factory.mktemp("two")
    save_agent(
        SAC("MlpPolicy", TwoActions(), policy_kwargs={"net_arch": [8]}, buffer_size=10),
        None,
        d / "wide",
        {"algo": "sac"},
    )
    return d / "wide.zip"


def test_an_agent_with_two_actions_is_named_before_any_work(two_action_agent, tmp_path, cli, user_error):
    rc, out, err = cli(["evaluate", "--policy", str(two_action_agent)])
    user_error(rc, err, "wide.zip", "action space")
    assert out == ""
    argv = ["compare", "--out", str(tmp_path / "c"), "--policies", "lqr", "--agents", str(two_action_agent)]
    rc, out, err = cli([*argv, "--no-plots"])
    user_error(rc, err, "wide.zip", "action space")
    assert out == "" and not (tmp_path / "c").exists()  # lqr did not run first


@pytest.mark.slow
def test_compare_labels_agents_with_the_same_file_name_apart(tmp_path, make_tiny_agent, cli):
    (tmp_path / "src").mkdir()
    stem = make_tiny_agent(tmp_path / "src", "td3", 120, 1, "run")
    paths = []
    for folder in ("a", "b"):
        (tmp_path / folder).mkdir()
        for suffix in (".zip", ".json"):
            if stem.with_suffix(suffix).exists():
                shutil.copy(stem.with_suffix(suffix), tmp_path / folder / f"sac{suffix}")
        paths.append(str(tmp_path / folder / "sac.zip"))
    out = tmp_path / "cmp"
    rc, _, err = cli(
        ["compare", "--out", str(out), "--policies", "--agents", *paths, "--scenarios", "paper", "--no-plots"]
    )
    assert rc == 0, err
    with open(out / "benchmark.csv") as fh:
        assert [r["policy"] for r in csv.DictReader(fh)] == ["a/sac", "b/sac", "oracle"]
