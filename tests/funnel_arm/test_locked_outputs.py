"""Second hardening round: locked run and output directories, outputs never replaced by worse ones, inputs
checked before any work (N1-N12 except N7, the safety filters' own checks).

Every test here failed on the code before this round. The tests that start whole ``funnel-arm`` processes
(two sweeps into one directory, SIGKILL of a parent) are in ``test_hardening2_processes.py``.
"""

from __future__ import annotations

import csv
import json
import math
import os
import signal
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from funnel_arm.cli import main
from tests.conftest import require, results_of

ROOT = Path(__file__).resolve().parents[2]
TINY_ROB = ["--policies", "lqr", "--criteria", "dt", "--seeds", "2", "--horizon", "0.2", "--workers", "0"]
TINY_ROB += ["--no-map", "--no-plots", "--levels", "dt=0.01"]  # a later --levels replaces this one


def _one_line(rc: int, err: str, *words: str) -> str:
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1 and "Traceback" not in err, (rc, err)
    for w in words:
        assert w in lines[0], (w, lines[0])
    return lines[0]


def _read(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def _holder(directory: Path) -> subprocess.Popen:
    """A separate process that holds the lock of ``directory`` until it is killed."""
    code = (
        "import sys, time\nfrom runner.files import DirLock\nDirLock(sys.argv[1]).acquire()\n"
        "print('locked', flush=True)\ntime.sleep(120)\n"
    )
    p = subprocess.Popen([sys.executable, "-c", code, str(directory)], cwd=ROOT, stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "locked"
    return p


# -- N1: a run or output directory has one writer ------------------------------------------------------------
def test_n1_a_locked_output_directory_is_refused_naming_the_holder_and_a_stale_lock_is_taken_over(tmp_path, capsys):
    out = tmp_path / "res"
    holder = _holder(out)
    try:
        rc = main(["evaluate", "--policy", "lqr", "--horizon", "0.1", "--out", str(out)])
        _one_line(rc, capsys.readouterr().err, "--out", "locked", f"pid {holder.pid}")
        assert not out.exists()
    finally:
        holder.kill()  # SIGKILL: the lock file stays behind, its lock does not
        holder.wait()
    assert (tmp_path / ".res.lock").is_file()
    assert main(["evaluate", "--policy", "lqr", "--horizon", "0.1", "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert "took over the lock" in err and f"pid {holder.pid}" in err
    assert (out / "evaluation.json").is_file() and not (tmp_path / ".res.lock").exists()


def test_n1_train_and_sweep_refuse_a_directory_another_process_writes(tmp_path, capsys, make_tiny_hyperparams):
    from runner.files import DirLock

    hp = make_tiny_hyperparams(tmp_path, "ppo")
    run_dir = tmp_path / "run"
    with DirLock(run_dir):  # another writer (flock locks of two open files conflict, even in one process)
        rc = main(["train", "--algo", "ppo", "--timesteps", "64", "--hyperparams", str(hp), "--out", str(run_dir)])
        _one_line(rc, capsys.readouterr().err, "--out", "locked", f"pid {os.getpid()}")
    assert not (run_dir / "tb").exists() and not (run_dir / "model.json").exists()
    with DirLock(tmp_path / "runs"):
        argv = ["sweep", "--algos", "ppo", "--seeds", "0", "--timesteps", "64", "--hyperparams", f"ppo={hp}"]
        rc = main([*argv, "--out", str(tmp_path / "runs"), "--workers", "0"])
        _one_line(rc, capsys.readouterr().err, "--out", "locked")
    assert not (tmp_path / "runs" / "ppo").exists()


def test_n1_a_filesystem_without_locks_never_leaves_the_user_stuck(tmp_path, monkeypatch, capsys):
    import errno
    import fcntl

    from runner.files import DirLock

    def no_locks(fd, op):
        raise OSError(errno.ENOLCK, "No locks available")

    monkeypatch.setattr(fcntl, "flock", no_locks)
    lock = DirLock(tmp_path / "d").acquire()
    assert not lock.held and "cannot be locked (No locks available)" in capsys.readouterr().err
    lock.release()


@pytest.mark.slow
def test_n1_workers_end_with_their_parent(tmp_path):
    """A worker process of the executor ends within seconds when the process that started it is killed."""
    code = (
        "import os, sys, time\nsys.path.insert(0, sys.argv[1])\n"
        "from funnel_arm.experiments.executor import Job, iter_results\n"
        "for r in iter_results([Job(time.sleep, (60,))], workers=1):\n    pass\n"
    )
    parent = subprocess.Popen([sys.executable, "-c", code, str(ROOT)], cwd=ROOT)
    try:
        kids = _wait_for_children(parent.pid, 2)  # the worker and multiprocessing's resource tracker
    finally:
        parent.kill()
        parent.wait()
    _assert_all_gone(kids, 5.0)


def _children(pid: int) -> list[int]:
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                fields = (d / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid:
                out.append(int(d.name))
    return out


def _descendants(pid: int) -> list[int]:
    todo, seen = [pid], []
    while todo:
        for c in _children(todo.pop()):
            seen.append(c)
            todo.append(c)
    return seen


def _wait_for_children(pid: int, n: int, timeout: float = 60.0) -> list[int]:
    import time

    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        kids = _descendants(pid)
        if len(kids) >= n:
            time.sleep(0.5)  # let them start their work
            return _descendants(pid)
        time.sleep(0.1)
    raise AssertionError(f"process {pid} did not start {n} workers in {timeout} s")


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state not in ("Z", "X")


def _assert_all_gone(pids: list[int], within: float) -> None:
    import time

    t0 = time.monotonic()
    while time.monotonic() - t0 < within and any(_alive(p) for p in pids):
        time.sleep(0.1)
    left = [p for p in pids if _alive(p)]
    for p in left:  # do not leave them running after a failure
        os.kill(p, signal.SIGKILL)
    assert not left, f"processes still running {within} s after their parent was killed: {left}"


# -- N2, N3, N11: robustness outputs --------------------------------------------------------------------------
def test_n2_failed_jobs_never_replace_a_complete_output_and_a_rerun_runs_only_what_is_missing(
    tmp_path, monkeypatch, capsys
):
    import funnel_arm.experiments.robustness as rb

    out = tmp_path / "rob"
    argv = ["robustness", "--out", str(out), *TINY_ROB, "--levels", "dt=0.01,0.02,0.05"]
    assert main(argv) == 0
    good = (out / "robustness.csv").read_bytes()
    assert len(_read(out / "robustness.csv")) == 3
    real, calls = rb.run_cell, []

    def broken(ref, env, seeds, scenario, horizon):
        calls.append(env.get("dt"))
        if env.get("dt") == 0.02:
            raise RuntimeError("broken agent")
        return real(ref, env, seeds, scenario, horizon)

    monkeypatch.setattr(rb, "run_cell", broken)
    argv2 = ["robustness", "--out", str(out), *TINY_ROB, "--levels", "dt=0.01,0.02,0.05,0.1"]
    capsys.readouterr()
    assert main(argv2) == 1
    err = capsys.readouterr().err
    assert (out / "robustness.csv").read_bytes() == good  # the complete output is untouched
    partial = tmp_path / "rob.partial"
    assert str(partial) in err and "unchanged" in err and "broken agent" in err
    assert [r["value"] for r in _read(partial / "robustness.csv")] == ["0.01", "0.05", "0.1"]
    monkeypatch.setattr(rb, "run_cell", lambda *a: (calls.append(a[1].get("dt")), real(*a))[1])
    calls.clear()
    assert main(argv2) == 0
    assert calls == [0.02]  # only the missing job ran again
    assert [r["value"] for r in _read(out / "robustness.csv")] == ["0.01", "0.02", "0.05", "0.1"]
    assert not partial.exists() and not list(out.glob("jobs*"))
    fresh = tmp_path / "fresh"
    assert main(["robustness", "--out", str(fresh), *TINY_ROB, "--levels", "dt=0.01,0.02,0.05,0.1"]) == 0
    assert results_of(fresh / "robustness.csv") == results_of(out / "robustness.csv")  # the cache is exact


def test_n3_robustness_replaces_its_output_directory_whole(tmp_path, capsys):
    out = tmp_path / "rob"
    argv = ["robustness", "--out", str(out), *TINY_ROB, "--levels", "dt=0.01"]
    assert main(argv) == 0
    (out / "map.csv").write_text("policy\nold\n")  # what an earlier run with the map and the figures left
    (out / "criterion_dt.png").write_bytes(b"old")
    assert main(argv) == 0
    assert sorted(p.name for p in out.iterdir()) == ["breaking.csv", "robustness.csv", "scores.csv"]
    (out / "notes.txt").write_text("mine")
    capsys.readouterr()
    _one_line(main(argv), capsys.readouterr().err, "--out", "notes.txt")
    assert (out / "notes.txt").read_text() == "mine"
    _one_line(main(["robustness", "--out", "", *TINY_ROB]), capsys.readouterr().err, "--out", "empty")


@pytest.mark.parametrize("kind", ["file", "inside a file", "read-only"])
def test_n11_robustness_checks_out_before_any_job(kind, tmp_path, monkeypatch, capsys):
    import funnel_arm.experiments.robustness as rb

    calls = []
    monkeypatch.setattr(rb, "run_cell", lambda *a: calls.append(a))
    if kind == "file":
        out = tmp_path / "f"
        out.write_text("x")
    elif kind == "inside a file":
        (tmp_path / "f").write_text("x")
        out = tmp_path / "f" / "rob"
    else:
        if os.geteuid() == 0:
            pytest.skip("root can write into a read-only directory")
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o500)
        out = ro / "rob"
    rc = main(["robustness", "--out", str(out), *TINY_ROB])
    _one_line(rc, capsys.readouterr().err, "--out")
    assert calls == []


def test_n11_a_lost_ray_cluster_is_named_and_the_finished_jobs_are_kept(tmp_path, monkeypatch, capsys):
    import funnel_arm.experiments.executor as ex
    import funnel_arm.experiments.robustness as rb

    class Gone(Exception):
        pass

    class FakeRay:
        """Runs the first job, then the head node is gone."""

        def __init__(self):
            self.done = 0
            self.jobs = {}

        def remote(self, **kw):
            def submit(i, job):
                self.jobs[i] = job
                return i

            return lambda fn: type("R", (), {"remote": staticmethod(submit)})

        def wait(self, refs, num_returns):
            if self.done >= 1:
                raise Gone("GCS at 10.0.0.1:6379 does not answer")
            self.done += 1
            return [refs[0]], refs[1:]

        def get(self, ref):
            return ex._call(ref, self.jobs[ref], limit_threads=False)

    monkeypatch.setattr(ex, "_ray_connect", lambda address, from_env=False: FakeRay())
    out = tmp_path / "rob"
    argv = ["robustness", "--out", str(out), *TINY_ROB, "--levels", "dt=0.01,0.02,0.05", "--ray-address", "h:1"]
    assert main(argv) == 1
    err = capsys.readouterr().err
    assert "Ray cluster at h:1 was lost" in err and "Gone" in err and str(tmp_path / "rob.partial") in err
    assert not out.exists() and len(list((tmp_path / "rob.partial" / "jobs").glob("*.json"))) == 1
    real, calls = rb.run_cell, []
    monkeypatch.setattr(rb, "run_cell", lambda *a: (calls.append(a[1]["dt"]), real(*a))[1])
    assert main(argv[:-2]) == 0  # the cluster is back (here: local processes); only the missing jobs run
    assert sorted(calls) == [0.02, 0.05] and len(_read(out / "robustness.csv")) == 3


def test_n11_cluster_lost_from_the_executor(monkeypatch):
    import funnel_arm.experiments.executor as ex

    class FakeRay:
        def remote(self, **kw):
            return lambda fn: type("R", (), {"remote": staticmethod(lambda i, job: i)})

        def wait(self, refs, num_returns):
            raise ConnectionError("connection reset")

    with pytest.raises(ex.ClusterLost, match="Ray cluster at 1.2.3.4:6379 was lost.*ConnectionError"):
        list(ex._iter_ray([ex.Job(abs, (1,))], FakeRay(), "1.2.3.4:6379"))


# -- N4: Ctrl-C inside an optimizer step ---------------------------------------------------------------------
def _cut_adam_init(action, after: int = 10):
    """A trace function that calls ``action()`` in Adam's lazy state initialisation, right after the
    ``exp_avg`` of the ``after``-th parameter is created (before its ``exp_avg_sq``)."""
    seen = {"n": 0, "fired": False}

    def local(frame, event, arg):
        if event == "line" and not seen["fired"]:
            st = frame.f_locals.get("state")
            if isinstance(st, dict) and "exp_avg" in st and "exp_avg_sq" not in st:
                seen["n"] += 1
                if seen["n"] == after:
                    seen["fired"] = True
                    action()
        return local

    def tracer(frame, event, arg):
        if frame.f_code.co_name == "_init_group" and frame.f_code.co_filename.endswith("adam.py"):
            return local
        return None

    return tracer, seen


def _train_cut(tmp_path, hp, action, ckpt_freq):
    from train.run_config import TrainConfig
    from train.trainer import train

    tracer, seen = _cut_adam_init(action)
    sys.settrace(tracer)
    try:
        with pytest.raises(KeyboardInterrupt):
            train(
                TrainConfig(
                    algo="ppo",
                    scenario="random",
                    timesteps=512,
                    seed=0,
                    hyperparams=hp,
                    eval_freq=0,
                    checkpoint_freq=ckpt_freq,
                ),
                tmp_path / "run",
                progress_bar=False,
            )
    finally:
        sys.settrace(None)
    assert seen["fired"]
    return tmp_path / "run"


@pytest.mark.slow
def test_n4_a_sigint_inside_the_first_optimizer_step_takes_effect_after_it(
    tmp_path, make_tiny_hyperparams, capsys, ctrl_c_raises
):
    from train.run_config import TrainConfig
    from train.trainer import train

    hp = make_tiny_hyperparams(tmp_path, "ppo")
    run = _train_cut(tmp_path, hp, lambda: os.kill(os.getpid(), signal.SIGINT), ckpt_freq=0)
    assert "checkpoint saved" in capsys.readouterr().err
    stem = train(
        TrainConfig(algo="ppo", scenario="random", timesteps=512, seed=0, hyperparams=hp, eval_freq=0),
        run,
        resume=True,
        progress_bar=False,
    )
    assert json.loads(stem.with_suffix(".json").read_text())["timesteps_done"] >= 512


@pytest.mark.slow
def test_n4_an_interrupt_that_cuts_a_step_keeps_the_last_complete_checkpoint(tmp_path, make_tiny_hyperparams, capsys):
    from train.run_config import TrainConfig
    from train.trainer import train

    hp = make_tiny_hyperparams(tmp_path, "ppo")

    def cut():
        raise KeyboardInterrupt

    run = _train_cut(tmp_path, hp, cut, ckpt_freq=64)
    err = capsys.readouterr().err
    assert "inside an optimizer step" in err and "last complete checkpoint (128 steps" in err
    stem = train(
        TrainConfig(algo="ppo", scenario="random", timesteps=512, seed=0, hyperparams=hp, eval_freq=0),
        run,
        resume=True,
        progress_bar=False,
    )
    assert json.loads(stem.with_suffix(".json").read_text())["timesteps_done"] >= 512


def test_n4_a_damaged_optimizer_state_is_refused_by_name(tmp_path, make_tiny_hyperparams, capsys):
    import train.trainer as tt
    from train.run_config import TrainConfig

    hp = make_tiny_hyperparams(tmp_path, "ppo")
    real = tt.save_checkpoint

    def save_damaged(model, venv, ckpt, state):  # what the code before this round saved after such a Ctrl-C
        opt = model.policy.optimizer
        for p in list(opt.state)[5:]:
            opt.state[p].pop("exp_avg_sq", None)
        real(model, venv, ckpt, state)

    tt.save_checkpoint = save_damaged
    try:
        tt.train(
            TrainConfig(
                algo="ppo", scenario="random", timesteps=256, seed=0, hyperparams=hp, eval_freq=0, checkpoint_freq=0
            ),
            tmp_path / "run",
            progress_bar=False,
        )
    finally:
        tt.save_checkpoint = real
    (tmp_path / "run" / "model.json").unlink()
    argv = ["train", "--algo", "ppo", "--timesteps", "512", "--hyperparams", str(hp), "--out", str(tmp_path / "run")]
    rc = main([*argv, "--resume", "--eval-freq", "0", "--no-progress"])
    _one_line(rc, capsys.readouterr().err, "model.zip", "damaged optimizer state", "exp_avg_sq")


# -- N5, N10, N12: aggregate's inputs -------------------------------------------------------------------------
def _runs_csv(path: Path, rows: list[dict], bom: bool = False) -> Path:
    from funnel_arm.experiments.sweep import RUNS_COLUMNS

    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="", encoding="utf-8-sig" if bom else "utf-8") as fh:
        w = csv.DictWriter(fh, fieldnames=list(RUNS_COLUMNS), extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: "" if r.get(k) is None else r[k] for k in RUNS_COLUMNS})
    return path


def _good_rows() -> list[dict]:
    rows = [
        {
            "algo": "funnel-lin",
            "seed": None,
            "scenario": "random",
            "episodes": 3,
            "rms_error": 0.3,
            "success_rate": 1.0,
            "violation_fraction": 0.0,
        }
    ]
    for s in range(3):
        rows.append(
            {
                "algo": "ppo",
                "seed": s,
                "scenario": "random",
                "episodes": 3,
                "rms_error": 0.1 * (s + 1),
                "success_rate": 0.5,
                "violation_fraction": 0.1,
                "timesteps": 100,
                "wall_time_s": 5.0,
            }
        )
    return rows


@pytest.mark.parametrize(
    ("change", "words"),
    [
        (lambda rows: rows.append(dict(rows[2], rms_error=9.0)), ["line 6", "ppo seed 1 on random", "twice"]),
        (lambda rows: rows[1].update(rms_error=-1.0), ["line 3", "rms_error must lie in [0, inf]"]),
        (lambda rows: rows[1].update(success_rate=2.5), ["line 3", "success_rate must lie in [0, 1]"]),
        (lambda rows: rows[1].update(violation_fraction=-0.5), ["line 3", "violation_fraction"]),
        (lambda rows: rows[1].update(episodes=0), ["line 3", "episodes must be an integer >= 1"]),
    ],
)
def test_n5_aggregate_refuses_duplicates_and_values_out_of_range(change, words, tmp_path, capsys):
    require("stats")
    rows = _good_rows()
    change(rows)
    path = _runs_csv(tmp_path / "in" / "runs.csv", rows)
    rc = main(["aggregate", "--runs-csv", str(path), "--out", str(tmp_path / "agg"), "--no-plots", "--reps", "100"])
    _one_line(rc, capsys.readouterr().err, "--runs-csv", str(path), *words)
    assert not (tmp_path / "agg").exists()


@pytest.mark.parametrize("name", ["runs.csv", "evals.csv"])
def test_n5_a_file_cut_mid_line_is_refused(name, tmp_path, capsys):
    require("stats")
    path = _runs_csv(tmp_path / "in" / "runs.csv", _good_rows())
    if name == "evals.csv":
        (tmp_path / "in" / "evals.csv").write_text(
            "algo,seed,timesteps,success_rate,rms_error\nppo,0,100,0.5,0.1\nppo,0"
        )
    else:
        text = path.read_text()
        path.write_text(text[: text.rindex("\n", 0, len(text) - 1) + 9])  # the last row cut after a few characters
    rc = main(["aggregate", "--runs-csv", str(path), "--out", str(tmp_path / "agg"), "--no-plots", "--reps", "100"])
    _one_line(rc, capsys.readouterr().err, str(tmp_path / "in" / name), "cut short")


@pytest.mark.parametrize(
    ("name", "text", "words"),
    [
        ("episodes.csv", "algo,seed,rms_error\nppo,0,0.1\n", ["episodes.csv", "no column 'scenario'"]),
        ("evals.csv", "seed,timesteps,success_rate,rms_error\n0,100,0.5,0.1\n", ["evals.csv", "no column 'algo'"]),
        ("episodes.csv", b"algo,seed,scenario,rms_error\n\xff\xfe,0,random,0.1\n", ["episodes.csv", "not a UTF-8"]),
        ("evals.csv", "algo,seed,timesteps,success_rate,rms_error\nppo,0,100,1.5,0.1\n", ["evals.csv", "line 2"]),
    ],
)
def test_n10_aggregate_names_a_bad_file_beside_runs_csv(name, text, words, tmp_path, capsys):
    require("stats")
    path = _runs_csv(tmp_path / "in" / "runs.csv", _good_rows())
    target = tmp_path / "in" / name
    target.write_bytes(text) if isinstance(text, bytes) else target.write_text(text)
    rc = main(["aggregate", "--runs-csv", str(path), "--out", str(tmp_path / "agg"), "--no-plots", "--reps", "100"])
    _one_line(rc, capsys.readouterr().err, "--runs-csv", *words)


def test_n12_a_runs_csv_with_a_byte_order_mark_is_read(tmp_path):
    require("stats")
    from funnel_arm.experiments.aggregate import read_runs_csv

    plain = read_runs_csv(_runs_csv(tmp_path / "a" / "runs.csv", _good_rows()))
    bom = read_runs_csv(_runs_csv(tmp_path / "b" / "runs.csv", _good_rows(), bom=True))
    assert repr(bom) == repr(plain) and len(plain) == 4  # repr: NaN (no training facts) equals itself


# -- N6, N12: compare --runs ----------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("extra", "words"),
    [
        (["--filter", "predictive"], ["--runs", "--filter"]),
        (["--residual", "funnel-lin"], ["--runs", "--residual"]),
        (["--residual-bound", "1"], ["--runs", "--residual-bound"]),
        (["--scenarios"], ["--scenarios", "give at least one"]),
    ],
)
def test_n6_compare_runs_refuses_what_it_would_ignore(extra, words, tmp_path, capsys, rl_extra):
    require("stats")
    runs = tmp_path / "runs"
    runs.mkdir()
    rc = main(["compare", "--runs", str(runs), "--out", str(tmp_path / "res"), *extra])
    line = _one_line(rc, capsys.readouterr().err, *words)
    assert "runs.csv" not in line and not (tmp_path / "res").exists()


# -- N8: bounds ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("argv", "words"),
    [
        (["--criteria", "delay", "--levels", "delay=1e9"], ["--levels", "[0, 10000]"]),
        (["--criteria", "mismatch_m", "--levels", "mismatch_m=1e-300"], ["--levels", "plant_scale", "[0.001, 1000]"]),
        (["--levels", "dt=1e-9"], ["--levels", "dt = 1e-09 s", "at most 100000"]),
        (["--seeds", "100000000"], ["--seeds", "[1, 10000]"]),
        (["--horizon", "1e9"], ["--dt/--horizon", "at most 100000"]),
    ],
)
def test_n8_robustness_bounds_are_checked_up_front(argv, words, tmp_path, capsys, monkeypatch):
    import funnel_arm.experiments.robustness as rb

    monkeypatch.setattr(rb, "run_cell", lambda *a: pytest.fail("a job ran"))
    base = [a for a in TINY_ROB if a not in ("--horizon", "0.2")]
    if "--criteria" in argv:
        i = base.index("--criteria")
        base = base[:i] + base[i + 2 :]
    rc = main(["robustness", "--out", str(tmp_path / "o"), *base, *argv])
    _one_line(rc, capsys.readouterr().err, *words)


def test_n8_imperfections_are_bounded():
    from funnel_env.imperfections import Imperfections

    with pytest.raises(ValueError, match=r"input_delay must be an integer in \[0, 10000\]"):
        Imperfections(input_delay=10**8)
    with pytest.raises(ValueError, match=r"plant_scale\['m'\] must lie in \[0.001, 1000\]"):
        Imperfections(plant_scale={"m": 1e-300})
    assert Imperfections(input_delay=10_000, plant_scale={"m": 1e-3, "c": 1e3}).input_delay == 10_000


def test_n8_seed_parsing_is_linear():
    """A million seeds are refused at once (the bound is checked before the list is built); the guard only stops a
    hang (the quadratic version took hours)."""
    from funnel_arm.experiments.sweep import MAX_SWEEP_SEEDS, parse_seeds

    def hung(signum, frame):
        raise AssertionError("parse_seeds('0-999999') did not finish in 60 s")

    old = signal.signal(signal.SIGALRM, hung)
    signal.alarm(60)
    try:
        with pytest.raises(ValueError, match=f"at most {MAX_SWEEP_SEEDS} seeds"):
            parse_seeds("0-499999,500000-999999")
        seeds = parse_seeds(f"0-{MAX_SWEEP_SEEDS // 2 - 1},{MAX_SWEEP_SEEDS // 2}-{MAX_SWEEP_SEEDS - 1}")
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)
    assert len(seeds) == MAX_SWEEP_SEEDS and seeds[0] == 0 and seeds[-1] == MAX_SWEEP_SEEDS - 1
    with pytest.raises(ValueError, match="seed 7 is given twice"):
        parse_seeds("0-10,7")


# -- N12: messages -----------------------------------------------------------------------------------------------
def test_n12_sweep_checks_hyperparameter_values_before_any_job(tmp_path, capsys, make_tiny_hyperparams):
    hp = make_tiny_hyperparams(tmp_path, "ppo", learning_rate=-1.0)
    argv = ["sweep", "--algos", "ppo", "--seeds", "0-1", "--hyperparams", f"ppo={hp}", "--out", str(tmp_path / "r")]
    rc = main([*argv, "--workers", "0", "--timesteps", "64"])
    _one_line(rc, capsys.readouterr().err, "--hyperparams", str(hp), "learning_rate must be a number > 0")
    assert not (tmp_path / "r" / "ppo").exists()


def test_n12_an_interrupted_sweep_run_advises_rerunning_the_sweep(tmp_path, make_tiny_hyperparams, monkeypatch, capsys):
    import train.callbacks as tc  # the periodic checkpoints are the callback's
    from funnel_arm.experiments.sweep import SweepSettings, sweep

    hp = make_tiny_hyperparams(tmp_path, "ppo")
    real = tc.save_checkpoint
    calls = []

    def save_then_interrupt(*args, **kwargs):
        real(*args, **kwargs)
        calls.append(1)
        if len(calls) == 1:
            raise KeyboardInterrupt

    monkeypatch.setattr(tc, "save_checkpoint", save_then_interrupt)
    with pytest.raises(KeyboardInterrupt):
        settings = SweepSettings(256, 0, 128, 2, {"ppo": hp}, 1)
        sweep(tmp_path / "runs", "ppo", "0", settings, workers=0, progress=None)
    err = capsys.readouterr().err
    assert "run the same funnel-arm sweep command again" in err and "--resume" not in err


def test_n12_levels_of_a_criterion_outside_criteria_are_refused(tmp_path, capsys):
    rc = main(["robustness", "--out", str(tmp_path / "o"), *TINY_ROB, "--levels", "delay=1,2"])
    _one_line(rc, capsys.readouterr().err, "--levels", "delay is not among the criteria", "--criteria")


def test_n12_residual_bound_is_bounded_and_evaluation_json_is_standard_json(tmp_path, capsys):
    from funnel_arm.experiments.evaluate import _json_safe

    rc = main(["evaluate", "--policy", "lqr", "--residual", "funnel-lin", "--residual-bound", "1e308"])
    _one_line(rc, capsys.readouterr().err, "--residual-bound", "(0, 1000]")
    text = json.dumps(_json_safe({"a": [math.inf, np.float64("nan"), 1.5], "b": np.int64(3)}), allow_nan=False)
    assert json.loads(text) == {"a": [None, None, 1.5], "b": 3}


def test_n12_a_bogus_ray_address_variable_is_named_as_such(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("RAY_ADDRESS", "no-such-host-xyz")
    rc = main(["robustness", "--out", str(tmp_path / "o"), *TINY_ROB])
    line = _one_line(rc, capsys.readouterr().err, "RAY_ADDRESS")
    assert "--ray-address" not in line


@pytest.mark.parametrize("action", ["1.0", True, np.array([True]), 1 + 0j, [object()]])
def test_n12_env_step_accepts_only_real_numbers(action):
    import gymnasium as gym

    import funnel_env  # noqa: F401

    env = gym.make("FunnelArm-v0").unwrapped
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action must be one finite number"):
        env.step(action)
    assert env.step(np.array([0.5]))[0].shape == (17,)


@pytest.mark.parametrize("actions", [np.array(["1.0", "2.0"]), np.array([True, False]), [[True], [False]]])
def test_n12_vector_step_accepts_only_real_numbers(actions):
    from funnel_env.vector import FunnelArmVectorEnv

    venv = FunnelArmVectorEnv(2)
    venv.reset(seed=0)
    with pytest.raises(ValueError, match="actions must be real numbers"):
        venv.step(actions)


def test_n12_policy_act_names_what_an_observation_is():
    import gymnasium as gym

    import funnel_env  # noqa: F401
    from baselines import make_policy

    policy = make_policy("lqr", gym.make("FunnelArm-v0").unwrapped.task)
    with pytest.raises(ValueError, match=r"observations must be numbers of shape \(17,\) or \(N, 17\), got str"):
        policy.act("abc")


class _UserPolicy:
    def __init__(self, what):
        self.what = what

    def predict(self, obs, state=None, episode_start=None, deterministic=True):
        n = len(obs)
        if self.what == "nan":
            return np.full((n, 1), np.nan), None
        if self.what == "complex":
            return np.full((n, 1), 0.5 + 1j), None
        raise ZeroDivisionError("the user's bug")


@pytest.mark.parametrize(
    ("what", "words"),
    [
        ("nan", ["--policy 'mine'", "non-finite actions at step 0"]),
        ("complex", ["--policy 'mine'", "complex actions"]),
        ("raises", ["--policy 'mine'", "predict raised ZeroDivisionError: the user's bug"]),
    ],
)
def test_n12_a_user_policys_bad_actions_name_the_policy(what, words):
    from funnel_arm.cli import error_line
    from funnel_env.errors import ParamError
    from runner.errors import UserPolicyError
    from runner.rollout import PolicySpec, run_episodes

    spec = PolicySpec("mine", factory=lambda task: _UserPolicy(what))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a ComplexWarning would be an error here
        with pytest.raises(ParamError) as exc:
            run_episodes(spec, "paper", [0], horizon=0.1)
    assert exc.value.param == "factory"  # the library names its parameter; the command line, its flag
    line = error_line(exc.value, {"factory": "--policy"})
    for w in words:
        assert w in line, line
        assert w.replace("--policy", "factory") in str(exc.value), str(exc.value)
    if what == "raises":
        assert isinstance(exc.value.__cause__, ZeroDivisionError)  # --debug shows the user's traceback
        assert isinstance(exc.value, UserPolicyError)
        assert line.endswith("(funnel-arm --debug ... shows the traceback)")
    else:
        assert "--debug" not in line
