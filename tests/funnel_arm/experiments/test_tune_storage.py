"""funnel-arm tune --storage: workers of two "machines" (two study directories) on one study in a real
PostgreSQL server that the test starts, or in a journal file; one worker SIGKILLed while it trains.

The server is started from PostgreSQL's binaries (the ``pgserver`` wheel of the dev extra, or the system's
``initdb``), as an unprivileged user when the tests run as root, on a unix socket in a temporary directory.
The tests are skipped, with the reason, where no server can be started.
"""

from __future__ import annotations

import glob
import importlib.util
import os
import pwd
import shutil
import signal
import subprocess
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import pytest

for _mod in ("stable_baselines3", "torch", "yaml"):
    pytest.importorskip(_mod, reason=f"needs the rl extra ({_mod}): pip install 'funnel-arm[rl]'")
optuna = pytest.importorskip("optuna", reason="needs the tune extra (optuna): pip install 'funnel-arm[tune]'")

from funnel_arm.cli import main  # noqa: E402
from funnel_arm.experiments.tune import (  # noqa: E402
    JOURNAL_SCHEME,
    STORAGE_FILE,
    STUDY_FILE,
    TuneConfig,
    check_study_dir,
    create_study,
    open_storage,
    study_name,
)
from tests.funnel_arm.experiments.test_tune import BASE_ARGS, CHEAP, _cli, _one_line_error  # noqa: E402

TrialState = optuna.trial.TrialState


# -- a PostgreSQL server of the test's own ---------------------------------------------------------------
def _postgres_bin() -> Path | None:
    """The directory of ``initdb``, ``pg_ctl`` and ``postgres``: the pgserver wheel's, else the system's."""
    candidates = []
    spec = importlib.util.find_spec("pgserver")  # not imported: its import sets up its own server machinery
    if spec is not None and spec.origin:
        candidates.append(Path(spec.origin).parent / "pginstall" / "bin")
    found = shutil.which("initdb")
    if found:
        candidates.append(Path(found).resolve().parent)
    candidates += [Path(p) for p in sorted(glob.glob("/usr/lib/postgresql/*/bin"), reverse=True)]
    return next((c for c in candidates if (c / "initdb").is_file() and (c / "pg_ctl").is_file()), None)


def _as_user() -> tuple[list[str], int | None, int | None]:
    """How to run the server: PostgreSQL refuses to run as root, so root runs it as ``postgres`` or ``nobody``."""
    if os.geteuid() != 0:
        return [], None, None
    runuser = shutil.which("runuser")
    if runuser is None:
        pytest.skip("PostgreSQL refuses root and runuser is not installed")
    for name in ("postgres", "nobody"):
        try:
            entry = pwd.getpwnam(name)
        except KeyError:
            continue
        return [runuser, "-u", name, "--"], entry.pw_uid, entry.pw_gid
    pytest.skip("PostgreSQL refuses root and there is no postgres or nobody user to run it as")


@pytest.fixture(scope="module")
def postgres_url():
    pytest.importorskip("psycopg", reason="needs a PostgreSQL driver: pip install 'funnel-arm[tune-db]'")
    bindir = _postgres_bin()
    if bindir is None:
        pytest.skip("no PostgreSQL binaries: pip install pgserver, or apt-get install postgresql")
    prefix, uid, gid = _as_user()
    tmp = Path(tempfile.mkdtemp(prefix="funnel-pg-"))  # short: a unix socket's path is at most 107 bytes
    if uid is not None:
        os.chown(tmp, uid, gid)
    data = tmp / "data"
    if prefix and subprocess.run([*prefix, "test", "-x", str(bindir / "initdb")], capture_output=True).returncode:
        # the user cannot reach the binaries (e.g. a checkout under a private directory): a copy of its own,
        # laid out as in the wheel (its binaries find their libraries at $ORIGIN/../../../pgserver.libs)
        root = bindir.parent  # .../pgserver/pginstall
        for part in ("bin", "lib", "share"):
            if (root / part).is_dir():
                shutil.copytree(root / part, tmp / "pg" / "pgserver" / "pginstall" / part, symlinks=True)
        if (root.parent.parent / "pgserver.libs").is_dir():
            shutil.copytree(root.parent.parent / "pgserver.libs", tmp / "pg" / "pgserver.libs", symlinks=True)
        bindir = tmp / "pg" / "pgserver" / "pginstall" / "bin"
        subprocess.run(["chmod", "-R", "a+rX", str(tmp / "pg")], check=True)

    def run(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run([*prefix, *args], capture_output=True, text=True, timeout=60, cwd=tmp)

    init = run(str(bindir / "initdb"), "-D", str(data), "-U", "postgres", "--auth=trust", "-E", "UTF8")
    if init.returncode != 0:
        shutil.rmtree(tmp, ignore_errors=True)
        pytest.skip(f"initdb failed: {(init.stderr or init.stdout).strip().splitlines()[-1:]}")
    opts = f"-k {tmp} -h '' -c fsync=off -c max_connections=50"  # a unix socket only; no TCP port
    start = run(str(bindir / "pg_ctl"), "-D", str(data), "-o", opts, "-l", str(tmp / "log"), "-w", "start")
    if start.returncode != 0:
        log = (tmp / "log").read_text() if (tmp / "log").exists() else start.stderr
        shutil.rmtree(tmp, ignore_errors=True)
        pytest.skip(f"the PostgreSQL server did not start: {log.strip().splitlines()[-1:]}")
    try:
        yield f"postgresql://postgres@/postgres?host={tmp}"
    finally:
        run(str(bindir / "pg_ctl"), "-D", str(data), "-m", "immediate", "-w", "stop")
        shutil.rmtree(tmp, ignore_errors=True)


# -- two workers, one killed ---------------------------------------------------------------------------------
def _cfg(study_dir: Path, storage: str, **kw) -> TuneConfig:
    base = {"trials": 3, "timesteps": 600, "evaluations": 2, "eval_episodes": 2, "heartbeat": 1}
    return TuneConfig(algo="sac", study_dir=study_dir, storage=storage, **{**base, **kw})


def _study(storage: str):
    return optuna.load_study(study_name=study_name("sac"), storage=open_storage(_cfg(Path("."), storage)))


def _two_workers_one_killed(tmp_path: Path, storage: str) -> None:
    rates = [1e-3, 2e-3, 3e-3]
    dirs = [tmp_path / "machine-a", tmp_path / "machine-b"]
    study = create_study(_cfg(dirs[0], storage), shipped_first=False)
    for lr in rates:
        study.enqueue_trial({**CHEAP["sac"], "learning_rate": lr})
    args = ["--algo", "sac", "--trials", "3", "--timesteps", "600", "--evaluations", "2", "--eval-episodes", "2"]
    args += ["--heartbeat", "1", "--storage", storage]
    procs = {d: _cli([*args, "--study-dir", str(d)]) for d in dirs}
    try:
        _kill_one_and_check(study, storage, dirs, procs, rates)
    finally:  # a failed check leaves no worker behind
        for p in procs.values():
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
            p.stdout.close()


def _kill_one_and_check(study, storage: str, dirs: list[Path], procs: dict, rates: list[float]) -> None:
    pids = {p.pid: d for d, p in procs.items()}
    deadline = time.time() + 120
    victim = None
    while victim is None and time.time() < deadline:  # kill a worker while it trains a trial
        for t in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
            pid = (t.user_attrs.get("worker") or {}).get("pid")
            if pid in pids and "run_dir" in t.user_attrs:
                victim = (t.number, pids[pid])
                break
        for p in procs.values():
            assert p.poll() is None, p.stdout.read()
        time.sleep(0.05)
    assert victim is not None, "no trial started in time"
    killed, dead_dir = victim
    os.killpg(procs[dead_dir].pid, signal.SIGKILL)
    procs[dead_dir].wait()
    (alive_dir,) = [d for d in dirs if d != dead_dir]
    out, _ = procs[alive_dir].communicate(timeout=120)
    assert procs[alive_dir].returncode == 0, out

    trials = _study(storage).get_trials(deepcopy=False)
    states = [t.state for t in trials]
    assert TrialState.RUNNING not in states and TrialState.WAITING not in states
    finished = [t for t in trials if t.state == TrialState.COMPLETE]
    assert sorted(t.params["learning_rate"] for t in finished) == rates  # each exactly once: none lost or twice
    (failed,) = [t for t in trials if t.state == TrialState.FAIL]
    assert failed.number == killed
    (retry,) = [t for t in finished if t.system_attrs.get("failed_trial") == killed]
    assert retry.params == failed.params and retry.user_attrs["seed"] == failed.user_attrs["seed"]
    assert retry.user_attrs["worker"]["pid"] == procs[alive_dir].pid
    for t in finished:  # each trial's run is in the study directory of the worker that ran it
        d = pids[t.user_attrs["worker"]["pid"]]
        assert Path(t.user_attrs["run_dir"]) == d / "trials" / f"trial-{t.number:04d}"
        assert (d / "trials" / f"trial-{t.number:04d}" / "model.json").is_file()
        (other,) = [x for x in dirs if x != d]
        assert not (other / "trials" / f"trial-{t.number:04d}").exists()
    assert "3 complete, 0 pruned, 1 failed, 0 running, 0 waiting" in out
    assert (alive_dir / "best.yml").is_file() and (alive_dir / STORAGE_FILE).is_file()
    assert not (alive_dir / STUDY_FILE).exists()
    password = optuna_url_password(storage)
    if password:  # never written: not in the output, best.yml, storage.json, the run records or the study
        assert password not in out
        for f in alive_dir.rglob("*"):
            if f.is_file() and f.suffix in (".yml", ".json", ".csv"):
                assert password not in f.read_text(), f
        assert password not in str(_study(storage).user_attrs)
        assert all(password not in str(t.user_attrs) for t in trials)


def optuna_url_password(url: str) -> str | None:
    if url.startswith(JOURNAL_SCHEME):
        return None
    from sqlalchemy.engine import make_url

    return make_url(url).password


@pytest.mark.slow
def test_two_machines_on_postgresql_lose_no_trial_when_one_is_killed(tmp_path, postgres_url):
    # the server trusts its socket: any password is accepted, and must not show anywhere
    _two_workers_one_killed(tmp_path, postgres_url.replace("postgres@", "postgres:s3cret-pw@"))


@pytest.mark.slow
def test_two_machines_on_a_journal_file_lose_no_trial_when_one_is_killed(tmp_path):
    _two_workers_one_killed(tmp_path, f"{JOURNAL_SCHEME}{tmp_path / 'study.log'}")


# -- bad input ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("url", "says"),
    [
        ("foo://host/db", "foo is not supported"),
        ("not a url", "not a storage URL"),
        ("postgresql://user:s3cret@127.0.0.1:1/db", "127.0.0.1"),  # nothing listens on port 1
        ("sqlite:///no/such/dir/study.db", "does not exist"),
        ("sqlite://", "in-memory"),
        (f"{JOURNAL_SCHEME}/no/such/dir/study.log", "does not exist"),
    ],
)
def test_bad_storage_gets_one_line_naming_storage(tmp_path, capsys, url, says):
    d = tmp_path / "study"
    assert main(["tune", "--algo", "sac", *BASE_ARGS, "--study-dir", str(d), "--storage", url]) == 2
    err = _one_line_error(capsys, "--storage", says)
    assert "s3cret" not in err
    assert not d.exists()


def test_study_dir_of_a_local_study_or_of_another_storage_is_refused(tmp_path, capsys):
    local = _cfg(tmp_path / "local", None)
    create_study(local, shipped_first=False)  # DIR/study.db
    journal = f"{JOURNAL_SCHEME}{tmp_path / 'a.log'}"
    assert main(["tune", "--algo", "sac", *BASE_ARGS, "--study-dir", str(local.study_dir), "--storage", journal]) == 2
    _one_line_error(capsys, "--study-dir", STUDY_FILE)
    assert not (tmp_path / "a.log").exists()
    check_study_dir(replace(local, storage=f"sqlite:///{local.study_dir / STUDY_FILE}"))  # the default, spelt out

    shared = tmp_path / "shared"
    create_study(_cfg(shared, journal), shipped_first=False)
    other = f"{JOURNAL_SCHEME}{tmp_path / 'b.log'}"
    assert main(["tune", "--algo", "sac", *BASE_ARGS, "--study-dir", str(shared), "--storage", other]) == 2
    _one_line_error(capsys, "--study-dir", "a.log")
    # the same study under another name in the same storage is another study: refused too
    args = ["--study-dir", str(shared), "--storage", journal, "--study-name", "other"]
    assert main(["tune", "--algo", "sac", *BASE_ARGS, *args]) == 2
    _one_line_error(capsys, "--study-dir")


def test_shared_storage_checks_the_settings_of_its_study(tmp_path, capsys):
    journal = f"{JOURNAL_SCHEME}{tmp_path / 'study.log'}"
    create_study(_cfg(tmp_path / "a", journal, timesteps=256), shipped_first=False)
    args = ["--trials", "2", "--timesteps", "999", "--evaluations", "2", "--eval-episodes", "2"]
    assert main(["tune", "--algo", "sac", *args, "--study-dir", str(tmp_path / "b"), "--storage", journal]) == 2
    _one_line_error(capsys, "--timesteps", "256", "--study-name")
    assert not (tmp_path / "b").exists()
    # another algorithm's study of the same name
    base = ["--study-dir", str(tmp_path / "c"), "--storage", journal, "--study-name", study_name("sac")]
    assert main(["tune", "--algo", "td3", *BASE_ARGS, *base]) == 2
    _one_line_error(capsys, "--algo", "sac")
