"""Output directories are safe to write: a stage is never a link or another user's, clearing a stage removes only
what the command writes, ``--out`` may be a link or ``.``, stale stages are swept, a full disk ends in one line
naming the file, and SIGTERM stops a command as Ctrl-C does.
"""

from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.conftest import assert_user_error

ROOT = Path(__file__).resolve().parents[2]
TINY_ROB = ["--policies", "lqr", "--criteria", "delay", "--levels", "2", "--seeds", "1", "--horizon", "0.2"]
TINY_ROB += ["--no-map", "--no-plots", "--workers", "0"]
TINY_EVAL = ["evaluate", "--policy", "lqr", "--horizon", "0.1", "--no-oracle"]


# -- the stage ------------------------------------------------------------------------------------------------
def test_a_stage_that_is_a_symlink_is_refused_and_its_target_is_untouched(tmp_path, cli):
    victim = tmp_path / "victim"
    victim.mkdir()
    (victim / "a.txt").write_text("mine")
    (tmp_path / "robV.partial").symlink_to(victim)
    rc, _, err = cli(["robustness", *TINY_ROB, "--out", str(tmp_path / "robV")])
    assert_user_error(rc, err, "--out", "robV.partial", "link")
    assert sorted(p.name for p in victim.iterdir()) == ["a.txt"] and (victim / "a.txt").read_text() == "mine"
    assert not (tmp_path / "robV").exists()


def test_a_stage_that_is_not_the_users_is_refused(tmp_path, cli, monkeypatch):
    stage = tmp_path / "rob.partial"
    stage.mkdir()
    (stage / "robustness.csv").write_text("theirs")
    uid = os.geteuid()
    monkeypatch.setattr(os, "geteuid", lambda: uid + 1)  # the stage now belongs to someone else
    rc, _, err = cli(["robustness", *TINY_ROB, "--out", str(tmp_path / "rob")])
    assert_user_error(rc, err, "--out", "rob.partial", "owned by")
    assert (stage / "robustness.csv").read_text() == "theirs"


def test_clearing_a_resumed_stage_removes_only_what_the_command_writes(tmp_path, cli):
    stage = tmp_path / "rob.partial"
    (stage / "sub").mkdir(parents=True)
    (stage / "sub" / "data.txt").write_text("mine")
    (stage / "notes.txt").write_text("mine")
    rc, _, err = cli(["robustness", *TINY_ROB, "--out", str(tmp_path / "rob")])
    assert_user_error(rc, err, "--out", "rob.partial")
    assert (stage / "notes.txt").read_text() == "mine" and (stage / "sub" / "data.txt").read_text() == "mine"


def test_stale_stages_whose_lock_is_free_are_swept(tmp_path, cli):
    out = tmp_path / "res"
    for name in (".res.partial-abc12345", ".res.old-xyz_7890"):
        (tmp_path / name).mkdir()
        (tmp_path / name / "evaluation.csv").write_text("left by a killed run")
    other = tmp_path / ".other.partial-abc123"  # another output's stage: not ours to sweep
    other.mkdir()
    rc, _, err = cli([*TINY_EVAL, "--out", str(out)])
    assert rc == 0, err
    assert sorted(p.name for p in tmp_path.iterdir()) == [".other.partial-abc123", "res"]


# -- --out --------------------------------------------------------------------------------------------------------
def test_out_a_symlink_keeps_the_link_and_writes_into_its_target(tmp_path, cli):
    target = tmp_path / "target"
    target.mkdir()
    link = tmp_path / "LINK"
    link.symlink_to(target)
    for _ in range(2):  # the second run replaces the first one's results
        rc, _, err = cli([*TINY_EVAL, "--out", str(link)])
        assert rc == 0, err
        assert link.is_symlink() and os.readlink(link) == str(target)
        assert (target / "evaluation.json").is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["LINK", "target"]


@pytest.mark.parametrize(
    "argv",
    [
        TINY_EVAL,
        ["compare", "--policies", "lqr", "--agents", "--scenarios", "paper", "--horizon", "0.1", "--no-plots"],
        ["robustness", *TINY_ROB],
    ],
    ids=["evaluate", "compare", "robustness"],
)
def test_out_dot_is_refused_before_any_work(argv, tmp_path, cli, monkeypatch):
    import runner.rollout

    cwd = tmp_path / "here"
    cwd.mkdir()
    monkeypatch.chdir(cwd)

    def no_work(*a, **k):
        raise AssertionError("an episode ran")

    monkeypatch.setattr(runner.rollout, "run_episodes", no_work)
    rc, _, err = cli([*argv, "--out", "."])
    assert_user_error(rc, err, "--out", "current directory")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["here"] and not list(cwd.iterdir())


# -- a full disk ----------------------------------------------------------------------------------------------------
def _no_space(*a, **k):
    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


def test_a_full_disk_at_the_lock_file_is_one_line_naming_it(tmp_path, cli, monkeypatch):
    monkeypatch.setattr(os, "pwrite", _no_space)
    rc, _, err = cli([*TINY_EVAL, "--out", str(tmp_path / "res")])
    assert_user_error(rc, err, ".res.lock", "No space left")
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_a_full_disk_at_a_table_is_one_line_naming_the_file(tmp_path, cli, monkeypatch):
    monkeypatch.setattr(os, "fsync", _no_space)
    rc, _, err = cli([*TINY_EVAL, "--out", str(tmp_path / "res")])
    assert_user_error(rc, err, "evaluation.csv", "No space left")
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_a_full_disk_during_training_is_one_line_and_resume_starts_the_run_again(
    tmp_path, cli, monkeypatch, make_tiny_hyperparams
):
    import zipfile

    hp = make_tiny_hyperparams(tmp_path, "ppo")
    run = tmp_path / "run"
    argv = ["train", "--algo", "ppo", "--timesteps", "128", "--hyperparams", str(hp), "--eval-freq", "64"]
    argv += ["--eval-episodes", "1", "--checkpoint-freq", "64", "--out", str(run)]
    with monkeypatch.context() as m:
        m.setattr(zipfile.ZipFile, "writestr", _no_space)  # SB3's save of the first checkpoint
        rc, _, err = cli(argv)
    assert_user_error(rc, err, str(run), ".zip", "No space left")
    assert not (run / "checkpoint" / "state.json").exists()
    rc, _, err = cli([*argv, "--resume"])  # nothing to continue: --resume starts it again
    assert rc == 0, err
    assert (run / "model.zip").is_file() and (run / "checkpoint" / "state.json").is_file()


def test_a_full_disk_during_a_later_checkpoint_keeps_the_previous_one_whole(
    tmp_path, cli, monkeypatch, make_tiny_hyperparams
):
    hp = make_tiny_hyperparams(tmp_path, "ppo")
    run = tmp_path / "run"
    argv = ["train", "--algo", "ppo", "--timesteps", "512", "--hyperparams", str(hp), "--eval-freq", "0"]
    argv += ["--checkpoint-freq", "128", "--out", str(run)]
    real, seen = os.replace, {"model": 0, "first": None}

    def replace(src, dst, *a, **k):  # the disk fills after the second checkpoint's model.zip
        dst = Path(dst)
        if "checkpoint" in dst.parent.name:
            if dst.name == "model.zip":
                seen["model"] += 1
            elif seen["model"] == 2:
                _no_space()
        real(src, dst, *a, **k)
        if dst.name == "state.json" and seen["first"] is None:
            seen["first"] = (dst.parent / "model.zip").read_bytes()

    with monkeypatch.context() as m:
        m.setattr(os, "replace", replace)
        rc, _, err = cli(argv)
    assert_user_error(rc, err, str(run / "checkpoint"), "No space left")
    assert seen["first"] is not None
    ckpt = run / "checkpoint"
    assert (ckpt / "model.zip").read_bytes() == seen["first"]  # model and state of one checkpoint, not a mix
    assert json.loads((ckpt / "state.json").read_text())["timesteps_done"] == 128
    assert sorted(p.name for p in run.iterdir()) == ["checkpoint", "tb"]
    rc, _, err = cli([*argv, "--resume"])
    assert rc == 0, err


# -- signals ----------------------------------------------------------------------------------------------------------
def _stages(directory: Path, name: str) -> list[str]:
    return sorted(p.name for p in directory.iterdir() if p.name.startswith(f".{name}.partial-"))


@pytest.mark.slow
def test_sigterm_stops_a_command_like_ctrl_c_and_leaves_no_stage(tmp_path):
    out = tmp_path / "res"
    argv = [sys.executable, "-m", "funnel_arm", "evaluate", "--policy", "lqr", "--scenario", "long", "--episodes"]
    argv += ["2000", "--no-oracle", "--out", str(out)]
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    p = subprocess.Popen(argv, cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 60
        while not _stages(tmp_path, "res") and time.time() < deadline and p.poll() is None:
            time.sleep(0.05)
        assert _stages(tmp_path, "res"), "the command never staged its output"
        p.send_signal(signal.SIGTERM)
        rc = p.wait(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert rc == 128 + signal.SIGTERM, p.stderr.read()
    assert "Traceback" not in p.stderr.read()
    assert sorted(q.name for q in tmp_path.iterdir()) == []


@pytest.mark.slow
def test_sigterm_to_the_parent_alone_stops_its_workers_at_once(tmp_path):
    """SIGTERM reaches the parent only (timeout, docker), not its workers as a terminal's Ctrl-C does: the
    workers' jobs are cancelled, not waited for."""
    code = (
        "import signal, time\nfrom funnel_arm.experiments.executor import Job, iter_results\n"
        "signal.signal(signal.SIGTERM, signal.default_int_handler)\n"
        "jobs = [Job(time.sleep, (300,), params={'k': k}) for k in range(4)]\n"
        "try:\n    for r in iter_results(jobs, workers=2):\n        pass\n"
        "except KeyboardInterrupt:\n    print('stopped', flush=True)\n"
    )
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    p = subprocess.Popen([sys.executable, "-c", code], cwd=tmp_path, env=env, stdout=subprocess.PIPE, text=True)
    try:
        time.sleep(8)  # the workers have started their jobs
        p.send_signal(signal.SIGTERM)
        out, _ = p.communicate(timeout=120)  # the jobs would take 300 s
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert "stopped" in out and p.returncode == 0
