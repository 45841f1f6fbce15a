"""Fuzz every ``funnel-arm`` command's flags (hypothesis): a clean exit 2 with one line on stderr, or success.

Never another exception (a traceback). Each case is cheap: tiny horizons, step counts and timings where
the values are valid, everything else fails validation before any work. The number of cases per command
is its ``max_examples`` (``pytest --hypothesis-show-statistics`` prints them).
"""

from __future__ import annotations

import contextlib
import io
import tempfile
import warnings
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from funnel_arm.cli import main

pytestmark = pytest.mark.slow  # most tests of this file take more than a few seconds

ROOT = Path(__file__).resolve().parents[2]


def fuzz(n: int) -> settings:
    """``n`` cases, no deadline (a valid case may train or integrate for a moment)."""
    return settings(
        max_examples=n, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow]
    )


TINY_SAC = """FunnelArm-v0:
  n_timesteps: 100
  policy: MlpPolicy
  n_envs: 1
  normalize: "{'norm_obs': True, 'norm_reward': False}"
  buffer_size: 500
  learning_starts: 20
  batch_size: 16
  policy_kwargs: "dict(net_arch=[8])"
  env_wrapper:
    - train.wrappers.FunnelArmTraining:
        terminate_on_violation: True
"""

BAD_FLOATS = ["0", "-1", "nan", "inf", "-inf", "x", "", "1e400"]
BAD_INTS = ["-1", "1.5", "x", "", "0x10"]


def run_cli(argv: list[str]) -> tuple[int, str, str]:
    """``funnel-arm ARGV`` in-process: (exit code, stdout, stderr); warnings silenced."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            rc = main(argv)
        except SystemExit as exc:
            rc = exc.code
    return rc, out.getvalue(), err.getvalue()


def check_clean(argv: list[str]) -> None:
    """Success, or exit code 2 with exactly one line on stderr that starts with the program's name."""
    rc, _, err = run_cli(argv)
    if rc == 0:
        return
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1 and lines[0].startswith("funnel-arm"), (argv, rc, err)


def value(name: str, good: list[str], bad: list[str], odds: int = 12) -> st.SearchStrategy[list[str]]:
    """``[name, v]``: ``v`` one of ``bad`` once in ``odds`` cases, else one of ``good``."""
    pool = [good[i % len(good)] for i in range((odds - 1) * len(bad))] + list(bad)  # good first: shrinks to them
    return st.sampled_from(pool).map(lambda v: [name, v])


def flag(name: str, good: list[str], bad: list[str], odds: int = 12) -> st.SearchStrategy[list[str]]:
    """``[]`` (the flag left out) a quarter of the time, else :func:`value`."""
    return st.one_of(
        value(name, good, bad, odds), value(name, good, bad, odds), value(name, good, bad, odds), st.just([])
    )


def argv_of(*parts: st.SearchStrategy[list[str]]) -> st.SearchStrategy[list[str]]:
    return st.tuples(*parts).map(lambda ps: [a for p in ps for a in p])


def _outs(tmp: Path, kind: str) -> str:
    """An --out value: a new directory, a file, a path under a file, or a directory with a foreign file."""
    if kind == "new":
        return str(tmp / "out")
    f = tmp / "a-file"
    f.write_text("x")
    if kind == "file":
        return str(f)
    if kind == "under-file":
        return str(f / "sub")
    d = tmp / "foreign"
    d.mkdir(exist_ok=True)
    (d / "notes.txt").write_text("mine")
    return str(d)


OUT_KINDS = st.sampled_from(["new", "new", "file", "under-file", "foreign"])


@pytest.fixture(autouse=True)
def _repo_root(monkeypatch):
    monkeypatch.chdir(ROOT)  # examples.my_controller is importable from the repository root


# -- evaluate -------------------------------------------------------------------------------------------------
EVAL_ARGS = argv_of(
    value(
        "--policy",
        ["lqr", "funnel-lin", "funnel-naive", "funnel-hg", "examples.my_controller:make"],
        ["bogus", "x:y", "a:", "examples.my_controller:nope", "train/agents"],
    ),
    flag("--scenario", ["paper", "random", "mismatch", "long"], ["moon", ""]),
    flag("--episodes", ["1", "2", "3"], ["0", *BAD_INTS]),
    flag("--seed", ["0", "7", "2000000"], BAD_INTS),
    flag("--dt", ["0.01", "0.02", "0.005"], ["0.007", *BAD_FLOATS]),
    value("--horizon", ["0.1", "0.2", "0.06"], ["0.015", *BAD_FLOATS]),
)


@fuzz(100)
@given(argv=EVAL_ARGS, out=st.one_of(st.none(), OUT_KINDS))
def test_fuzz_evaluate(argv, out):
    with tempfile.TemporaryDirectory() as tmp:
        extra = [] if out is None else ["--out", _outs(Path(tmp), out)]
        check_clean(["evaluate", *argv, *extra])


# -- compare --------------------------------------------------------------------------------------------------
def _some(name: str, good: list[str], bad: list[str]) -> st.SearchStrategy[list[str]]:
    """``[]``, ``[name]`` (no values), or ``[name, *values]`` (1-3 values, rarely a bad one)."""
    vals = st.lists(st.sampled_from(good * 4 + bad), min_size=1, max_size=3).map(lambda vs: [name, *vs])
    return st.one_of(st.just([]), vals, vals, vals, st.just([name]))


COMPARE_ARGS = argv_of(
    _some("--policies", ["lqr", "funnel-lin", "funnel-hg", "funnel-naive"], ["nope", "x:y"]),
    st.sampled_from([[], [], ["--policy", "examples.my_controller:make"], ["--policy", "no.such:f"]]),
    st.sampled_from([["--agents"]] * 7 + [["--agents", "no/such/agent.zip"]]),
    _some("--scenarios", ["paper", "long", "random", "mismatch"], ["moon"]),
    flag("--episodes-random", ["1", "2"], ["0", *BAD_INTS]),
    flag("--episodes-mismatch", ["1", "2"], ["0", *BAD_INTS]),
    flag("--dt", ["0.01", "0.02"], ["0.007", *BAD_FLOATS]),
    value("--horizon", ["0.1", "0.2"], ["0.015", *BAD_FLOATS]),
    st.sampled_from(
        [[]] * 6
        + [["--retrain"], ["--retrain", "--retrain-timesteps", "0"], ["--retrain", "--retrain-timesteps", "5"]]
        + [["--retrain-timesteps", "5"]]
    ),
)


@fuzz(80)
@given(argv=COMPARE_ARGS, out=OUT_KINDS)
def test_fuzz_compare(argv, out):
    with tempfile.TemporaryDirectory() as tmp:
        check_clean(["compare", *argv, "--no-plots", "--out", _outs(Path(tmp), out)])


# -- reproduce ------------------------------------------------------------------------------------------------
REPRODUCE_ARGS = argv_of(
    flag("--mode", ["continuous", "sampled", "sampled"], ["fast"]),
    flag("--dt", ["0.01", "0.02", "0.005"], ["0.007", *BAD_FLOATS]),
    value("--horizon", ["0.05", "0.1", "0.06"], BAD_FLOATS),
    flag("--scenario", ["paper", "random", "mismatch"], ["moon"]),
    flag("--seed", ["0", "3"], BAD_INTS),
    flag("--controllers", ["lin", "hg", "lin,hg", "naive,lqr", "lqr"], ["pid", "", ",", "lin,lin"]),
    flag("--rhs", ["fast", "numpy"], ["slow"]),
    flag("--method", ["LSODA", "BDF", "RK45"], ["FOO"]),
    flag("--rtol", ["1e-6", "1e-9"], BAD_FLOATS),
    flag("--atol", ["1e-9", "1e-12"], BAD_FLOATS),
    flag("--u-max", ["5", "2.5"], BAD_FLOATS),
    flag("--gain-cap", ["1000", "10", "1.5"], ["1", "0.5", *BAD_FLOATS]),
)


@fuzz(80)
@given(argv=REPRODUCE_ARGS, out=st.one_of(st.none(), st.none(), OUT_KINDS))
def test_fuzz_reproduce(argv, out):
    with tempfile.TemporaryDirectory() as tmp:
        extra = [] if out is None else ["--out", _outs(Path(tmp), out)]
        check_clean(["reproduce", *argv, *extra])


# -- train ----------------------------------------------------------------------------------------------------
ENV_KWARGS_GOOD = ["horizon=0.2", "u_max=3", "tracking_weight=2", "x0=[0, 0, 0, 0]", "terminate_on_violation=false"]
ENV_KWARGS_BAD = ["bogus=1", "x0=[0,", "x0=abcd", "dt=0", "u_max=-1", "novalue", "=1", "normalize_action=no"]

TRAIN_ARGS = argv_of(
    flag("--algo", ["sac", "sac", "td3"], ["ppo", "dqn"]),
    flag("--scenario", ["random", "paper"], ["moon"]),
    value("--timesteps", ["1", "30", "60"], ["0", *BAD_INTS]),
    flag("--seed", ["0", "3"], ["1000000", *BAD_INTS]),
    flag("--n-envs", ["1", "2"], ["0", *BAD_INTS]),
    flag("--eval-freq", ["0", "20"], ["-1", "x"]),
    flag("--eval-episodes", ["1", "2"], ["0", "-2"]),
    flag("--checkpoint-freq", ["0", "25"], ["-1"]),
    st.lists(
        st.sampled_from(ENV_KWARGS_GOOD * 3 + ENV_KWARGS_BAD),
        max_size=2,
    ).map(lambda kws: [a for kw in kws for a in ("--env-kwarg", kw)]),
    st.sampled_from([[], [], [], ["--resume"]]),
)


@fuzz(40)
@given(argv=TRAIN_ARGS, hp=st.sampled_from(["tiny"] * 6 + ["missing", "bad-yaml", "bad-key"]), out=OUT_KINDS)
def test_fuzz_train(argv, hp, out):
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        text = {"tiny": TINY_SAC, "bad-yaml": "FunnelArm-v0: [", "bad-key": TINY_SAC + "  bogus_key: 1\n"}
        hp_path = tmp / "hp.yml"
        if hp in text:
            hp_path.write_text(text[hp])
        argv = ["train", *argv, "--hyperparams", str(hp_path), "--no-progress", "--out", _outs(tmp, out)]
        check_clean(argv)


# -- bench, bench-vector --------------------------------------------------------------------------------------
BENCH_ARGS = argv_of(
    value("--steps", ["1", "20"], ["0", *BAD_INTS]),
    value("--repeats", ["1", "2"], ["0", *BAD_INTS]),
    flag("--seed", ["0", "5"], BAD_INTS),
    flag("--scenario", ["paper", "random"], ["moon", ""]),
)


@fuzz(40)
@given(argv=BENCH_ARGS)
def test_fuzz_bench(argv):
    check_clean(["bench", *argv])


BENCH_VECTOR_ARGS = argv_of(
    value("--repeats", ["1"], ["0", *BAD_INTS]),
    value("--seconds", ["0.001"], BAD_FLOATS),
    value("--sync-n", ["1", "2"], ["0", *BAD_INTS]),
    st.lists(st.sampled_from(["1", "2", "1", "2", "0", "x"]), min_size=1, max_size=2).map(lambda s: ["--sizes", *s]),
    flag("--seed", ["0"], BAD_INTS),
    flag("--scenario", ["paper"], ["moon"]),
    flag("--backend", ["auto", "numpy", "numba"], ["cuda"]),
)


@fuzz(8)
@given(argv=BENCH_VECTOR_ARGS)
def test_fuzz_bench_vector(argv):
    check_clean(["bench-vector", *argv])
