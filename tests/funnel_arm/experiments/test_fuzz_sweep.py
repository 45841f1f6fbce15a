"""Fuzz ``funnel-arm sweep`` (hypothesis): a clean exit 0 or 2 (one line on stderr), never a traceback.

The training itself is replaced by a stub (each run is then "trained" at once): what is fuzzed is every
check before the jobs (flags, seeds, algorithms, hyperparameter files, run directories, the lock). The jobs
run in this process (``--workers 0``). The number of cases is ``max_examples``.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from tests.conftest import require
from tests.funnel_arm.test_fuzz_cli import BAD_INTS, argv_of, check_clean, flag, fuzz, value

pytestmark = pytest.mark.slow  # most tests of this file take more than a few seconds

require("rl")

HP_TEXT = {
    "good": "FunnelArm-v0:\n  n_timesteps: 100\n  policy: MlpPolicy\n  n_envs: 1\n  learning_rate: 0.001\n",
    "bad-value": "FunnelArm-v0:\n  n_timesteps: 100\n  policy: MlpPolicy\n  n_envs: 1\n  learning_rate: -1\n",
    "unknown": "FunnelArm-v0:\n  n_timesteps: 100\n  policy: MlpPolicy\n  n_envs: 1\n  bogus: 3\n",
    "not-yaml": "FunnelArm-v0: [\n",
    "no-entry": "Other-v0:\n  policy: MlpPolicy\n",
}

SWEEP_ARGS = argv_of(
    value(
        "--algos",
        ["ppo", "sac", "td3", "ppo,sac", "sac+res", "td3+filter", "ppo+res+filter"],
        ["a2c", "ppo,ppo", "", " , ", "sac+filter+res", "ppo+"],
    ),
    value("--seeds", ["0", "0-1", "3,5", "0-2,7", " 1 "], ["", "4-2", "-1", "1000000", "a", "1,1", "0-1,1", "0-"]),
    flag("--timesteps", ["64", "128"], ["0", *BAD_INTS]),
    flag("--eval-freq", ["0", "64"], BAD_INTS),
    flag("--eval-episodes", ["1", "2"], ["0", *BAD_INTS]),
    flag("--checkpoint-freq", ["0", "64"], BAD_INTS),
    flag("--n-envs", ["1", "2"], ["0", *BAD_INTS]),
    value("--workers", ["0"], ["-1", "x"], odds=20),
)


@pytest.fixture(autouse=True)
def _no_training(monkeypatch):
    import funnel_arm.experiments.sweep as sw

    monkeypatch.setattr(sw, "train_run", lambda cfg, out, resume, command=None: {"timesteps_done": cfg.total})


@fuzz(150)
@given(
    argv=SWEEP_ARGS,
    hp=st.one_of(
        st.none(), st.tuples(st.sampled_from(["ppo", "sac", "td3", "nope", ""]), st.sampled_from(sorted(HP_TEXT)))
    ),
    out=st.sampled_from(["new", "new", "file", "under-file", "foreign", "locked"]),
)
def test_fuzz_sweep(argv, hp, out):
    from runner.files import DirLock

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        (tmp / "a-file").write_text("x")
        where = {"file": tmp / "a-file", "under-file": tmp / "a-file" / "runs", "foreign": tmp / "foreign"}
        root = where.get(out, tmp / "runs")
        if out == "foreign":
            (root / "a2c").mkdir(parents=True)
            (root / "ppo" / "seed-0").mkdir(parents=True)
            (root / "ppo" / "seed-0" / "model.json").write_text("{")
        extra = []
        if hp is not None:
            path = tmp / "hp.yml"
            path.write_text(HP_TEXT[hp[1]])
            extra = ["--hyperparams", f"{hp[0]}={path}"]
        argv = ["sweep", *argv, *extra, "--out", str(root)]
        if out == "locked":
            with DirLock(root):
                check_clean(argv)
        else:
            check_clean(argv)
