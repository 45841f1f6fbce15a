"""The speed benchmark runs and prints sane figures (tiny step counts; no timing assertions)."""

from __future__ import annotations

import math
import re

import pytest

from benchmarks.bench_env import BenchResult, benchmark, format_report, main


def test_benchmark_returns_rates_of_every_repeat():
    res = benchmark(steps=40, repeats=2, seed=1)
    assert isinstance(res, BenchResult) and (res.steps, res.repeats) == (40, 2)
    assert len(res.funnel) == len(res.acrobot) == 2
    assert all(math.isfinite(r) and r > 0 for r in res.funnel + res.acrobot)
    fb, ab, rb = res.best
    assert fb == max(res.funnel) and ab == max(res.acrobot) and rb == pytest.approx(fb / ab)
    fm, am, rm = res.median
    assert min(res.funnel) <= fm <= fb and rm == pytest.approx(fm / am)


def test_report_prints_both_rates_and_the_ratio(capsys):
    assert main(["--steps", "30", "--repeats", "1", "--scenario", "random"]) == 0
    out = capsys.readouterr().out
    assert "FunnelArm-v0 (random)" in out and "30 steps x 1 repeats" in out
    rates = {
        m[0]: float(m[1].replace(",", "")) for m in re.findall(r"^(FunnelArm-v0|Acrobot-v1)\s+([\d,]+)", out, re.M)
    }
    assert set(rates) == {"FunnelArm-v0", "Acrobot-v1"} and all(r > 0 for r in rates.values())
    ratio = float(re.search(r"best ([\d.]+)x", out).group(1))
    assert ratio == pytest.approx(rates["FunnelArm-v0"] / rates["Acrobot-v1"], rel=1e-3, abs=0.0051)  # 2 decimals


def test_report_says_whether_the_goal_is_met():
    assert "goal >= 3x: met" in format_report(BenchResult(10, 1, "paper", (40_000.0,), (10_000.0,)))
    assert "NOT met" in format_report(BenchResult(10, 1, "paper", (20_000.0,), (10_000.0,)))


@pytest.mark.parametrize(("steps", "repeats", "name"), [(0, 1, "steps"), (10, 0, "repeats"), (2.5, 1, "steps")])
def test_bad_arguments(steps, repeats, name, capsys):
    with pytest.raises(ValueError, match=name):
        benchmark(steps=steps, repeats=repeats)
    if isinstance(steps, int):  # the flags are checked by the parser: exit 2, naming the flag
        with pytest.raises(SystemExit) as exit_info:
            main(["--steps", str(steps), "--repeats", str(repeats)])
        assert exit_info.value.code == 2
        assert name in capsys.readouterr().err


def test_cli_has_the_bench_subcommand():
    from funnel_arm.cli import build_parser

    args = build_parser().parse_args(["bench", "--steps", "5", "--repeats", "1"])
    assert (args.steps, args.repeats, args.scenario) == (5, 1, "paper") and callable(args._run)
