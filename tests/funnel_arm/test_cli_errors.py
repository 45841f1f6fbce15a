"""Issue 10 outside the env: one error policy for the CLI, outputs that a failing command never damages,
flags checked before any work, user policies on the command line, and policies that check their input."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import funnel_env  # noqa: F401
from baselines import POLICIES, make_policy
from funnel_arm.cli import main
from funnel_env.env import OBS_INDEX
from runner.files import StagedDir
from tests.conftest import policy_params

ROOT = Path(__file__).resolve().parents[2]


def tree(path: Path) -> dict[str, bytes]:
    return {str(p.relative_to(path)): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()}


# -- the error policy -------------------------------------------------------------------------------
def test_parser_errors_are_one_line(cli, user_error):
    rc, _, err = cli(["evaluate", "--policy", "lqr", "--episodes", "many"])
    user_error(rc, err, "--episodes", "integer in [1, ")
    rc, _, err = cli(["nonsense"])
    user_error(rc, err, "nonsense")


def test_debug_shows_the_traceback():
    with pytest.raises(ValueError, match="multiple of dt"):
        main(["--debug", "evaluate", "--policy", "lqr", "--horizon", "0.015"])


@pytest.mark.parametrize(
    ("argv", "flag"),
    [
        (["--controllers", "foo"], "--controllers"),
        (["--controllers", ""], "--controllers"),
        (["--mode", "sampled", "--controllers", "lin,pid"], "--controllers"),
        (["--horizon", "-1"], "--horizon"),
        (["--horizon", "0"], "--horizon"),
        (["--horizon", "nan"], "--horizon"),
        (["--method", "FOO"], "--method"),
        (["--gain-cap", "0.5"], "--gain-cap"),
        (["--mode", "sampled", "--dt", "0"], "--dt"),
        (["--mode", "sampled", "--dt", "0.007"], "--dt"),
        (["--u-max", "0"], "--u-max"),
        (["--seed", "-1"], "--seed"),
        (["--mode", "fast"], "--mode"),
        (["--rtol", "inf"], "--rtol"),
    ],
)
def test_reproduce_flags_are_checked(argv, flag, cli, user_error):
    rc, out, err = cli(["reproduce", *argv])
    user_error(rc, err, flag)
    assert out == ""  # before any work


@pytest.mark.parametrize(
    ("argv", "flag"),
    [
        (["--dt", "0"], "--dt"),
        (["--dt", "nan"], "--dt"),
        (["--dt", "-1"], "--dt"),
        (["--horizon", "0.015"], "--horizon"),
        (["--horizon", "0"], "--horizon"),
        (["--seed", "-3"], "--seed"),
        (["--scenario", "moon"], "--scenario"),
    ],
)
def test_evaluate_dt_horizon_seed_are_checked(argv, flag, cli, user_error):
    rc, out, err = cli(["evaluate", "--policy", "lqr", *argv])
    user_error(rc, err, flag)
    assert out == ""


@pytest.mark.parametrize("cmd", ["evaluate", "compare", "reproduce"])
def test_out_that_is_a_file_fails_before_any_work(cmd, tmp_path, cli, user_error):
    f = tmp_path / "results.txt"
    f.write_text("keep me")
    argv = {
        "evaluate": ["evaluate", "--policy", "lqr"],
        "compare": ["compare", "--policies", "lqr", "--agents", "--scenarios", "paper", "--no-plots"],
        "reproduce": ["reproduce", "--horizon", "0.1"],
    }[cmd]
    for out in (f, f / "sub"):
        rc, stdout, err = cli([*argv, "--out", str(out)])
        user_error(rc, err, "--out", str(f), "not a directory")
        assert stdout == "" and f.read_text() == "keep me"


def test_out_that_cannot_be_written_fails_before_any_work(tmp_path, monkeypatch, cli, user_error):
    import tempfile

    def denied(*args, **kwargs):  # the tests run as root, where chmod does not stop writes
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(tempfile, "mkdtemp", denied)
    rc, out, err = cli(["evaluate", "--policy", "lqr", "--out", str(tmp_path / "r")])
    user_error(rc, err, "--out", "Permission denied")
    assert out == ""


def test_out_holding_foreign_files_is_refused(tmp_path, cli, user_error):
    (tmp_path / "notes.txt").write_text("mine")
    rc, out, err = cli(["evaluate", "--policy", "lqr", "--out", str(tmp_path)])
    user_error(rc, err, "--out", "notes.txt")
    assert (tmp_path / "notes.txt").read_text() == "mine" and out == ""


# -- staged outputs -----------------------------------------------------------------------------------
def test_staged_dir_replaces_only_when_complete(tmp_path):
    out = tmp_path / "res"
    with StagedDir(out, outputs=("*.csv",)) as st:
        (st.path / "a.csv").write_text("1")
        assert not out.exists()
    assert tree(out) == {"a.csv": b"1"}
    with pytest.raises(RuntimeError), StagedDir(out, outputs=("*.csv",)) as st:
        (st.path / "b.csv").write_text("2")
        raise RuntimeError("the command failed half-way")
    assert tree(out) == {"a.csv": b"1"}  # untouched
    with StagedDir(out, outputs=("*.csv",)) as st:
        (st.path / "b.csv").write_text("2")
    assert tree(out) == {"b.csv": b"2"}  # all new, nothing old beside it
    assert sorted(p.name for p in tmp_path.iterdir()) == ["res"]  # no temporary directory left


@pytest.mark.slow
def test_failing_compare_keeps_the_old_results(tmp_path, monkeypatch, cli, user_error):
    out = tmp_path / "results"
    base = ["compare", "--out", str(out), "--policies", "lqr", "funnel-lin", "--agents", "--horizon", "0.2"]
    rc, _, err = cli([*base, "--scenarios", "paper", "random", "--episodes-random", "2", "--no-plots"])
    assert rc == 0, err
    before = tree(out)
    for bad in (["--scenarios"], ["--policies", "--agents"], ["--scenarios", "moon"]):
        rc, _, err = cli(["compare", "--out", str(out), "--agents", "--no-plots", *bad])
        user_error(rc, err)
        assert tree(out) == before
    # a failure after some work: the old directory stays as it was, no half-written one beside it
    import funnel_arm.experiments.compare as cmp

    calls = []

    def fail_second(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise ValueError("policy lqr: predict returned actions of shape (3,) for 1 observations")
        return real(*args, **kwargs)

    real = cmp.run_episodes
    monkeypatch.setattr(cmp, "run_episodes", fail_second)
    rc, _, err = cli([*base, "--scenarios", "paper", "--no-plots"])
    user_error(rc, err, "predict returned")
    assert tree(out) == before and sorted(p.name for p in tmp_path.iterdir()) == ["results"]


def test_compare_retrain_timesteps_zero_is_rejected(tmp_path, cli, user_error):
    rc, out, err = cli(["compare", "--out", str(tmp_path / "r"), "--retrain", "--retrain-timesteps", "0"])
    user_error(rc, err, "--retrain-timesteps", ">= 1")
    assert not (tmp_path / "r").exists()


def test_agents_with_the_same_file_name_get_distinct_labels():
    from runner.agents import agent_labels

    assert agent_labels(["x/a/sac.zip", "x/b/sac.zip", "td3.zip"]) == ["a/sac", "b/sac", "td3"]
    assert agent_labels(["runs/a/model.zip", "runs/b/model.zip"]) == ["a", "b"]
    assert agent_labels(["p/a/run/model.zip", "q/b/run/model.zip"]) == ["a/run", "b/run"]


# -- policies check their observations ---------------------------------------------------------------
@pytest.mark.parametrize("name", policy_params(POLICIES))
@pytest.mark.parametrize(("entry", "value"), [("error", np.nan), ("error", np.inf), ("beta", -np.inf), ("t", np.nan)])
def test_non_finite_observation_is_named_and_does_not_poison(name, entry, value):
    env = gym.make("FunnelArm-v0", dt=0.002 if name == "funnel-hg" else 0.01)
    clean, poisoned = make_policy(name, env.unwrapped.task), make_policy(name, env.unwrapped.task)
    obs, _ = env.reset(seed=0)
    for k in range(30):
        if k == 10:
            bad = obs.copy()
            bad[OBS_INDEX[entry]] = value
            with pytest.raises(ValueError, match=rf"'{entry}'"):
                poisoned.act(bad)
            with pytest.raises(ValueError, match=rf"'{entry}'"):
                poisoned.predict(bad[None], episode_start=np.array([False]))
        a = clean.act(obs)
        np.testing.assert_array_equal(poisoned.act(obs), a)
        assert np.all(np.isfinite(a))
        obs, *_ = env.step(a)


def test_empty_batch_is_a_clear_error():
    pol = make_policy("funnel-lin", gym.make("FunnelArm-v0").unwrapped.task)
    with pytest.raises(ValueError, match=r"empty batch \(shape \(0, 17\)\)"):
        pol.act(np.zeros((0, 17)))
    with pytest.raises(ValueError, match="empty batch"):
        pol.predict(np.zeros((0, 17)))


# -- user policies --------------------------------------------------------------------------------------
@pytest.mark.slow
def test_evaluate_a_user_policy_from_the_examples(tmp_path, monkeypatch, cli):
    monkeypatch.chdir(ROOT)
    out = tmp_path / "ev"
    argv = ["evaluate", "--policy", "examples.my_controller:make", "--scenario", "random", "--episodes", "2"]
    rc, stdout, err = cli([*argv, "--horizon", "0.5", "--out", str(out)])
    assert rc == 0, err
    assert "examples.my_controller:make" in stdout
    assert sorted(tree(out)) == ["episodes.csv", "evaluation.csv", "evaluation.json"]


@pytest.mark.slow
def test_the_console_script_runs_a_user_policy_end_to_end(tmp_path):
    """As a user would: ``funnel-arm evaluate --policy examples.my_controller:make`` from the repository."""
    code = "import sys; from funnel_arm.cli import main; sys.exit(main(sys.argv[1:]))"
    argv = ["evaluate", "--policy", "examples.my_controller:make", "--horizon", "0.3", "--out", str(tmp_path / "o")]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    res = subprocess.run([sys.executable, "-c", code, *argv], capture_output=True, text=True, cwd=ROOT, env=env)
    assert res.returncode == 0, res.stderr
    assert (tmp_path / "o" / "evaluation.csv").is_file()


@pytest.mark.parametrize(
    ("ref", "words"),
    [
        ("examples.nope:make", ["cannot import", "examples.nope"]),
        ("examples.my_controller:nope", ["no attribute", "nope"]),
        ("examples.my_controller:OBS_INDEX", ["not callable"]),
        ("examples.my_controller:PD.predict", ["the factory raised"]),
        ("builtins:repr", ["no predict"]),
        ("a b:c", ["package.module:factory"]),
        ("examples.my_controller:", ["package.module:factory"]),
    ],
)
def test_bad_user_policies_are_named(ref, words, monkeypatch, cli, user_error):
    monkeypatch.chdir(ROOT)
    rc, out, err = cli(["evaluate", "--policy", ref])
    user_error(rc, err, "--policy", *words)
    assert out == ""


def test_user_policy_with_a_bad_action_shape_is_named(tmp_path, monkeypatch, cli, user_error):
    (tmp_path / "twoacts.py").write_text(
        "import numpy as np\n"
        "class P:\n"
        "    def predict(self, obs, state=None, episode_start=None, deterministic=True):\n"
        "        return np.zeros((len(obs), 2)), state\n"
        "def make(task):\n"
        "    return P()\n"
    )
    monkeypatch.chdir(tmp_path)
    rc, _, err = cli(["evaluate", "--policy", "twoacts:make", "--horizon", "0.1"])
    user_error(rc, err, "twoacts:make", "shape (1, 2)")


@pytest.mark.slow
def test_compare_takes_user_policies(tmp_path, monkeypatch, cli):
    monkeypatch.chdir(ROOT)
    out = tmp_path / "cmp"
    argv = ["compare", "--out", str(out), "--policies", "lqr", "--policy", "examples.my_controller:make"]
    rc, _, err = cli([*argv, "--agents", "--scenarios", "paper", "--horizon", "0.2", "--no-plots"])
    assert rc == 0, err
    assert "examples.my_controller:make" in (out / "benchmark.csv").read_text()


# -- one-way imports in train ------------------------------------------------------------------------------
def test_train_package_imports_are_one_way():
    code = (
        "import sys, runner.agents, runner.errors, runner.algos; "
        "print('train.trainer' in sys.modules, runner.agents.CheckpointError is runner.errors.CheckpointError)"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True)
    assert res.stdout.split() == ["False", "True"]
    for path in sorted((ROOT / "runner").glob("*.py")):  # the runner sits below training
        text = path.read_text()
        assert "from train" not in text and "import train" not in text, path
    for mod in ("config.py", "run_config.py", "runs.py"):
        text = (ROOT / "train" / mod).read_text()
        assert "from train.trainer" not in text and "import train.trainer" not in text


def test_a_bad_algorithm_name_is_a_plain_value_error():
    from runner.algos import algo_class
    from runner.errors import CheckpointError

    with pytest.raises(ValueError, match="algo must be one of") as info:
        algo_class("dqn")
    assert not isinstance(info.value, CheckpointError)


# -- missing extras ----------------------------------------------------------------------------------------
def _blocked(modules: list[str], argv: list[str], cwd: Path = ROOT) -> subprocess.CompletedProcess[str]:
    code = (
        "import sys\n"
        f"for m in {modules!r}: sys.modules[m] = None\n"
        "from funnel_arm.cli import main\n"
        "sys.exit(main(sys.argv[1:]))\n"
    )
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run([sys.executable, "-c", code, *argv], capture_output=True, text=True, cwd=cwd, env=env)


@pytest.mark.slow
@pytest.mark.parametrize(
    ("blocked", "argv", "extra"),
    [
        (["yaml", "stable_baselines3", "torch"], ["train", "--out", "{tmp}/run"], "rl"),
        (["yaml"], ["train", "--out", "{tmp}/run"], "rl"),
        (["torch", "stable_baselines3"], ["evaluate", "--policy", "train/agents/sac.zip"], "rl"),
        (["matplotlib"], ["compare", "--out", "{tmp}/c", "--policies", "lqr", "--agents"], "plots"),
        (["torch", "stable_baselines3"], ["compare", "--out", "{tmp}/c", "--policies", "lqr", "--no-plots"], "rl"),
        (["matplotlib"], ["reproduce", "--out", "{tmp}/r"], "plots"),
        (["numba"], ["bench-vector", "--backend", "numba"], "fast"),
    ],
)
def test_a_missing_extra_is_named_in_one_line(blocked, argv, extra, tmp_path, user_error):
    res = _blocked(blocked, [a.replace("{tmp}", str(tmp_path)) for a in argv])
    user_error(res.returncode, res.stderr, f"pip install 'funnel-arm[{extra}]'")
    assert res.stdout == "" and list(tmp_path.iterdir()) == []
