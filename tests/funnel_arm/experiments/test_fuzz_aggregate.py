"""Fuzz ``funnel-arm aggregate`` with the contents of ``runs.csv`` (and ``episodes.csv``, ``evals.csv`` beside it):
a clean exit 0 or 2 (one line on stderr naming the file), never a traceback, and ``--out`` never left
half-written. The number of cases is ``max_examples``.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from tests.conftest import require
from tests.funnel_arm.test_fuzz_cli import fuzz, run_cli

require("stats")

from funnel_arm.experiments.sweep import RUNS_COLUMNS  # noqa: E402 - after the skip

pytestmark = pytest.mark.slow  # most tests of this file take more than a few seconds

ALGOS = ["ppo", "ppo", "sac", "funnel-lin", "", " ppo"]
SEEDS = ["0", "1", "2", "", "-1", "x", "1.5"]
SCENARIOS = ["random", "random", "paper", "mismatch", ""]
NUMBERS = ["0.1", "0.5", "1", "0", "0.25", "", "nan", "-1", "2.5", "inf", "x", "1e308", "-0"]

CELL = {"algo": ALGOS, "seed": SEEDS, "scenario": SCENARIOS, "episodes": ["3", "1", "0", "2.5", "", "x"]}


GOOD_NUMBERS = ["0.1", "0.5", "1", "0", "0.25", "", "nan"]


def _row(draw: st.DrawFn, columns: list[str], i: int) -> list[str]:
    """Row ``i``: mostly well-formed (distinct seeds, values in range), once in eight anything from the pools."""
    if draw(st.integers(0, 7)) == 0:
        return [draw(st.sampled_from(CELL.get(c, NUMBERS))) for c in columns]
    algo = draw(st.sampled_from(["ppo", "sac", "funnel-lin"] if i == 0 else ["ppo", "sac"]))
    good = {"algo": algo, "seed": "" if algo == "funnel-lin" else str(i), "episodes": "3"}
    good["scenario"] = draw(st.sampled_from(["random", "paper", "mismatch"]))
    return [good[c] if c in good else draw(st.sampled_from(GOOD_NUMBERS)) for c in columns]


@st.composite
def runs_csv(draw: st.DrawFn) -> str:
    columns = list(RUNS_COLUMNS)
    if draw(st.integers(0, 11)) == 0:
        columns.remove(draw(st.sampled_from(columns)))  # a column missing
    lines = [",".join(columns)]
    for i in range(draw(st.integers(1, 8))):
        lines.append(",".join(_row(draw, columns, i)))
    if len(lines) > 2 and draw(st.integers(0, 7)) == 0:
        lines.append(lines[draw(st.integers(1, len(lines) - 1))])  # a duplicated row
    text = "\n".join(lines) + "\n"
    if draw(st.integers(0, 7)) == 0:
        text = text[: draw(st.integers(0, len(text)))]  # cut anywhere
    if draw(st.integers(0, 7)) == 0:
        text = "\ufeff" + text  # a byte-order mark
    return text


@st.composite
def side_csv(draw: st.DrawFn, columns: tuple[str, ...], pools: dict[str, list[str]]) -> str | bytes | None:
    kind = draw(st.integers(0, 6))
    if kind <= 2:
        return None
    if kind == 3:
        return b"algo,seed\n\xff\xfe\n"  # not UTF-8
    cols = list(columns) if kind != 4 else list(columns[1:])
    lines = [",".join(cols)]
    for _ in range(draw(st.integers(0, 6))):
        lines.append(",".join(draw(st.sampled_from(pools.get(c, NUMBERS))) for c in cols))
    text = "\n".join(lines) + "\n"
    return text[: draw(st.integers(0, len(text)))] if kind == 5 else text


EPISODES = side_csv(
    ("algo", "seed", "scenario", "episode_seed", "rms_error", "completed"),
    {**CELL, "episode_seed": ["2000000", "2000001"], "completed": ["True", "False", ""]},
)
EVALS = side_csv(
    ("algo", "seed", "timesteps", "success_rate", "rms_error"), {**CELL, "timesteps": ["100", "200", "0", "-5", "x"]}
)


@fuzz(60)
@given(runs=runs_csv(), episodes=EPISODES, evals=EVALS)
def test_fuzz_aggregate_runs_csv(runs, episodes, evals):
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp) / "in"
        d.mkdir()
        (d / "runs.csv").write_text(runs, encoding="utf-8")
        for name, text in (("episodes.csv", episodes), ("evals.csv", evals)):
            if text is not None:
                (d / name).write_bytes(text) if isinstance(text, bytes) else (d / name).write_text(text)
        out = Path(tmp) / "agg"
        argv = ["aggregate", "--runs-csv", str(d / "runs.csv"), "--out", str(out), "--no-plots", "--reps", "100"]
        rc, _, err = run_cli(argv)
        lines = err.strip().splitlines()
        assert rc == 0 or (rc == 2 and len(lines) == 1 and lines[0].startswith("funnel-arm")), (argv, rc, err)
        if rc == 2:
            assert not out.exists() and str(d) in err  # the message names the file; nothing written
        else:
            assert (out / "aggregate.csv").is_file()
        assert not [p for p in Path(tmp).iterdir() if p.name.startswith(".")]  # no lock or staging left
