"""Whole ``funnel-arm`` processes (second hardening round): two sweeps into one directory, and SIGKILL of a
sweep or robustness parent, which must leave no process behind."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.funnel_arm.test_locked_outputs import _assert_all_gone, _descendants, _wait_for_children

pytestmark = pytest.mark.slow  # most tests of this file take more than a few seconds

ROOT = Path(__file__).resolve().parents[2]
CLI = [sys.executable, "-m", "funnel_arm.cli"]


def _start(argv: list[str], logs: Path) -> subprocess.Popen:
    """``funnel-arm ARGV`` in a new process; its stdout and stderr go to files (``p.out``, ``p.err``), not pipes:
    a worker left behind would hold a pipe open, and reading it would wait for that worker."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    logs.mkdir(parents=True, exist_ok=True)
    with open(logs / "stdout", "w") as out, open(logs / "stderr", "w") as err:
        p = subprocess.Popen([*CLI, *argv], cwd=ROOT, stdout=out, stderr=err, text=True, env=env)
    p.out, p.err = logs / "stdout", logs / "stderr"
    return p


def test_two_sweeps_into_one_out_exactly_one_trains(tmp_path, make_tiny_hyperparams):
    """N1: started together with different budgets, one sweep trains, the other exits 2 naming the lock."""
    hp = make_tiny_hyperparams(tmp_path, "ppo")
    out = tmp_path / "runs"
    common = ["sweep", "--algos", "ppo", "--seeds", "0", "--hyperparams", f"ppo={hp}", "--out", str(out)]
    common += ["--workers", "0", "--n-envs", "2", "--eval-freq", "256", "--eval-episodes", "1"]
    procs = {steps: _start([*common, "--timesteps", str(steps)], tmp_path / f"log{steps}") for steps in (512, 768)}
    for p in procs.values():
        p.wait(timeout=600)
    done = {steps: (p, p.out.read_text(), p.err.read_text()) for steps, p in procs.items()}
    codes = sorted(p.returncode for p, _, _ in done.values())
    assert codes == [0, 2], {s: (p.returncode, err) for s, (p, _, err) in done.items()}
    (winner, (wp, wout, _)), (loser, (_, _, lerr)) = sorted(done.items(), key=lambda kv: kv[1][0].returncode)
    assert "1 runs trained" in wout
    lines = lerr.strip().splitlines()
    assert len(lines) == 1 and "locked" in lines[0] and f"pid {wp.pid}" in lines[0] and str(out) in lines[0], lerr
    run = out / "ppo" / "seed-0"
    for f in ("model.json", "best.json", "checkpoint/state.json"):  # nothing of the loser's budget anywhere
        assert json.loads((run / f).read_text())["timesteps_total"] == winner, f
    assert json.loads((run / "model.json").read_text())["timesteps_done"] >= winner
    assert not (out.parent / ".runs.lock").exists()


def _kill_test(argv: list[str], workers: int, ready: callable, logs: Path) -> None:
    parent = _start(argv, logs)
    try:
        _wait_for_children(parent.pid, workers + 1)  # the workers and multiprocessing's resource tracker
        t0 = time.monotonic()
        while not ready() and time.monotonic() - t0 < 120:
            time.sleep(0.2)
        assert ready(), parent.err.read_text()
        kids = _descendants(parent.pid)
        assert len(kids) >= workers + 1
    finally:
        parent.send_signal(signal.SIGKILL)
        parent.wait()
    _assert_all_gone(kids, 5.0)


def test_sigkill_of_a_robustness_parent_leaves_no_process_behind(tmp_path):
    """N9: its two workers and the resource tracker end within 5 s."""
    out = tmp_path / "rob"
    argv = ["robustness", "--out", str(out), "--policies", "lqr", "funnel-lin", "--criteria", "obs_noise"]
    argv += ["--seeds", "20", "--workers", "2", "--no-map", "--no-plots"]
    _kill_test(argv, 2, lambda: True, tmp_path / "logs")
    assert not out.exists()  # nothing complete: --out was never written


def test_sigkill_of_a_sweep_parent_leaves_no_process_behind(tmp_path, make_tiny_hyperparams):
    """N1: the training workers die with the sweep and stop writing into the run directories."""
    hp = make_tiny_hyperparams(tmp_path, "ppo")
    out = tmp_path / "runs"
    argv = ["sweep", "--algos", "ppo", "--seeds", "0-1", "--hyperparams", f"ppo={hp}", "--out", str(out)]
    argv += ["--workers", "2", "--timesteps", "1000000", "--eval-freq", "0", "--checkpoint-freq", "256"]
    started = lambda: all((out / "ppo" / f"seed-{s}" / "tb").exists() for s in (0, 1))  # noqa: E731
    _kill_test(argv, 2, started, tmp_path / "logs")
    time.sleep(1.0)
    before = {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file()}
    time.sleep(3.0)
    assert before == {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file()}  # nobody writes any more
