"""The vector benchmark runs and prints its figures and ratios (tiny timings; no timing assertions)."""

from __future__ import annotations

import re

import pytest

from benchmarks.bench_vector import VectorBenchResult, benchmark, format_report, main
from tests.conftest import require


@pytest.mark.slow
def test_benchmark_times_every_size_and_the_numpy_backend_beside_numba():
    require("fast")
    res = benchmark(sizes=(1, 3), sync_n=2, seconds=0.01, repeats=2, backend="auto")
    assert res.backend == "numba" and res.sync_n == 2
    assert len(res.sync) == len(res.vector_at_sync_n) == len(res.numpy_at_sync_n) == len(res.single) == 2
    assert set(res.rates) == {1, 3} and all(len(v) == 2 and min(v) > 0 for v in res.rates.values())
    assert set(res.peak_mib) == {1, 3}


@pytest.mark.slow
def test_numpy_backend_has_no_second_row(capsys):
    assert main(["--sizes", "2", "--sync-n", "2", "--seconds", "0.01", "--repeats", "1", "--backend", "numpy"]) == 0
    out = capsys.readouterr().out
    assert "backend numpy" in out and "numpy backend / sync" not in out
    sync, vec = (
        float(m.replace(",", "")) for m in re.findall(r"^(?:SyncVectorEnv\S*|FunnelArmVectorEnv)\s+([\d,]+)", out, re.M)
    )
    ratio = float(re.search(r"ratio vector / sync: best ([\d.]+)x", out).group(1))
    assert ratio == pytest.approx(vec / sync, abs=0.051)


def test_report_says_whether_each_goal_is_met():
    res = VectorBenchResult("paper", 256, "numba", sync=[20_000.0], vector_at_sync_n=[1.2e6], numpy_at_sync_n=[6e5])
    res.single, res.rates, res.peak_mib = [40_000.0], {4096: [2.5e6]}, {4096: 7.0}
    text = format_report(res)
    assert "median 60.0x (goal >= 50x: met)" in text and "numpy backend / sync: best 30.0x" in text
    assert "(goal >= 2e+06: met)" in text
    res.vector_at_sync_n, res.rates = [8e5], {4096: [1.5e6]}
    text = format_report(res)
    assert "goal >= 50x: NOT met" in text and "(goal >= 2e+06: NOT met)" in text


@pytest.mark.parametrize("argv", [["--repeats", "0"], ["--seconds", "0"], ["--backend", "cuda"]])
def test_bad_arguments_exit_2_naming_them(argv, capsys):
    with pytest.raises(SystemExit) as exit_info:  # checked by the parser: exit 2, naming the flag
        main(["--sizes", "2", "--sync-n", "2", *argv])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert any(name in err for name in ("repeats", "seconds", "backend"))
