"""Fuzz ``funnel-arm robustness`` (hypothesis): a clean exit 0 or 2 (one line on stderr), never a traceback, and
an earlier complete ``--out`` never replaced by an incomplete one.

Each valid case is tiny (one criterion, at most 2 seeds, a horizon of a few steps, no map, no figures, jobs
in this process); invalid ones fail before any job. The number of cases is ``max_examples``.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from tests.conftest import results_of
from tests.funnel_arm.test_fuzz_cli import BAD_FLOATS, BAD_INTS, argv_of, check_clean, flag, fuzz, value

pytestmark = pytest.mark.slow  # most tests of this file take more than a few seconds

LEVELS = {  # per criterion: good levels, then bad ones
    "dt": (["0.01,0.02", "0.02", "0.1"], ["1e-9", "0.007", "0", "x"]),
    "delay": (["0,1", "3", "10000"], ["1e9", "1.5", "-1", "10001"]),
    "obs_noise": (["0,0.01", "0.1"], ["nan", "-0.1"]),
    "mismatch_m": (["0.5,2", "0.001", "1000"], ["1e-300", "0", "1e300", "inf"]),
    "mismatch_l": (["0.5", "2"], ["1e-4", "-1"]),
    "actuator": (["0.5,2", "1"], ["3", "0"]),
    "torque_noise": (["0,1", "30"], ["-1"]),
    "disturbance": (["0,5", "70"], ["inf", "-2"]),
}
GENERIC_BAD = ["x", "=1", "wind=1", "0", "-1", "dt=", "delay=1,"]


@st.composite
def criterion_and_levels(draw: st.DrawFn) -> list[str]:
    """``--criteria C --levels ...``: mostly levels of C (one in eight bad), rarely another criterion's or junk."""
    name = draw(st.sampled_from(sorted(LEVELS)))
    good, bad = LEVELS[name]
    entries = []
    for _ in range(draw(st.integers(1, 2))):
        k = draw(st.integers(0, 15))
        if k == 0:
            entries.append(draw(st.sampled_from(GENERIC_BAD)))
        elif k == 1:
            other = draw(st.sampled_from(sorted(LEVELS)))
            entries.append(f"{other}={LEVELS[other][0][0]}")
        elif k == 2:
            entries.append(f"{name}={draw(st.sampled_from(bad))}")
        elif k == 3:
            entries.append(draw(st.sampled_from(["1", "2"])))  # that many of the default levels
        else:
            entries.append(f"{name}={draw(st.sampled_from(good))}")
    crit = draw(st.sampled_from([name] * 12 + ["wind", ""]))
    return ["--criteria", crit, "--levels", *entries]


ROBUSTNESS_ARGS = argv_of(
    value("--policies", ["lqr", "funnel-lin", "funnel-naive"], ["nope", "train/agents"]),
    criterion_and_levels(),
    flag("--seeds", ["1", "2"], ["0", "100000000", *BAD_INTS]),
    value("--horizon", ["0.2", "0.1", "0.2"], ["1e9", "0.015", *BAD_FLOATS], odds=30),
    flag("--dt", ["0.01", "0.02"], ["0.007", "1e-9", *BAD_FLOATS], odds=30),
    flag("--scenario", ["random", "paper", "mismatch"], ["moon", ""]),
    value("--workers", ["0"], ["-1", "x"], odds=20),
)


def _out(tmp: Path, kind: str) -> str:
    f = tmp / "a-file"
    f.write_text("x")
    return {"new": str(tmp / "rob"), "file": str(f), "under-file": str(f / "rob"), "empty": ""}[kind]


@fuzz(60)
@given(argv=ROBUSTNESS_ARGS, out=st.sampled_from(["new", "new", "new", "file", "under-file", "empty"]))
def test_fuzz_robustness(argv, out):
    with tempfile.TemporaryDirectory() as tmp:
        argv = ["robustness", "--out", _out(Path(tmp), out), *argv, "--no-map", "--no-plots"]
        check_clean(argv)
        if out == "new" and (Path(tmp) / "rob").is_dir():
            before = results_of(Path(tmp) / "rob" / "robustness.csv")
            check_clean(argv)  # the same command again: the same complete output (but the CPU times)
            assert results_of(Path(tmp) / "rob" / "robustness.csv") == before
