"""funnel-arm tune: the objective, the search spaces, best.yml, pruning, resume after SIGKILL, two workers, errors.

The studies here run tiny budgets with queued cheap trials (``study.enqueue_trial``), so that the
mechanics (locking, heartbeats, retries, the SQLite study) are tested, not the hyperparameters.
"""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
import time
import warnings
from pathlib import Path

import pytest

for _mod in ("stable_baselines3", "torch", "yaml"):
    pytest.importorskip(_mod, reason=f"needs the rl extra ({_mod}): pip install 'funnel-arm[rl]'")
optuna = pytest.importorskip("optuna", reason="needs the tune extra (optuna): pip install 'funnel-arm[tune]'")

from funnel_arm.cli import main  # noqa: E402
from funnel_arm.experiments.sweep import SweepSettings, plan_sweep  # noqa: E402
from funnel_arm.experiments.tune import (  # noqa: E402
    BEST_FILE,
    SHIPPED_PARAMS,
    STUDY_FILE,
    TuneConfig,
    create_study,
    objective_value,
    python_literal,
    sample_hyperparams,
    study_name,
    trial_objective,
    tune,
)
from runner.seeds import ALGOS  # noqa: E402
from train.config import load_hyperparams, parse_kwargs_string, split_hyperparams  # noqa: E402

ROOT = Path(__file__).resolve().parents[3]

# cheap settings: SAC collects its steps without gradient updates (learning_starts > budget)
CHEAP_SAC = {
    "gamma": 0.99,
    "batch_size": 64,
    "buffer_size": 10_000,
    "learning_starts": 10_000,
    "train_freq": 1,
    "update_ratio": 1.0,
    "tau": 0.01,
    "net_arch": "small",
}
CHEAP = {
    "sac": {**CHEAP_SAC, "learning_rate": 1e-3},
    "td3": {
        **CHEAP_SAC,
        "learning_starts": 0,
        "train_freq": 4,
        "update_ratio": 0.25,
        "learning_rate": 1e-3,
        "noise_std": 0.1,
    },
    "ppo": {
        **{k: v for k, v in SHIPPED_PARAMS["ppo"].items() if k not in ("n_envs", "n_steps", "batch_size", "n_epochs")},
        "n_envs": 4,
        "n_steps": 64,
        "batch_size": 64,
        "n_epochs": 5,
        "net_arch": "tiny",
    },
}


def _cfg(tmp_path: Path, algo: str = "sac", **kw) -> TuneConfig:
    base = {"trials": 2, "timesteps": 256, "evaluations": 2, "eval_episodes": 2, "heartbeat": 1}
    return TuneConfig(algo=algo, study_dir=tmp_path / "study", **{**base, **kw})


def _queue(cfg: TuneConfig, learning_rates: list[float]) -> None:
    study = create_study(cfg, shipped_first=False)
    for lr in learning_rates:
        study.enqueue_trial({**CHEAP[cfg.algo], "learning_rate": lr})


def _trials(study_dir: Path, algo: str = "sac") -> list:
    storage = optuna.storages.RDBStorage(f"sqlite:///{study_dir / STUDY_FILE}")
    return optuna.load_study(study_name=study_name(algo), storage=storage).get_trials(deepcopy=False)


def _cli(args: list[str], **kw) -> subprocess.Popen:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    return subprocess.Popen(
        [sys.executable, "-m", "funnel_arm.cli", "tune", *args],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,  # its own process group: SIGKILL reaches every worker
        **kw,
    )


# -- objective, search spaces, zoo format ------------------------------------------------------------
def test_objective_ranks_success_first_then_rms():
    assert objective_value({"success_rate": 1.0, "rms_error": 0.05}) > objective_value(
        {"success_rate": 0.95, "rms_error": 0.01}
    )
    assert objective_value({"success_rate": 1.0, "rms_error": 0.02}) > objective_value(
        {"success_rate": 1.0, "rms_error": 0.03}
    )
    assert objective_value({"success_rate": 1.0, "rms_error": 0.02}) == pytest.approx(0.98)
    assert objective_value({"success_rate": 0.0, "rms_error": float("nan")}) == -1.0
    assert objective_value({"success_rate": 0.0, "rms_error": 7.0}) == -1.0


def test_python_literal_reads_back_as_zoo_strings():
    for value in ({"log_std_init": -1.25, "ortho_init": False, "net_arch": {"pi": [64], "vf": [64, 64]}}, [400, 300]):
        assert parse_kwargs_string(python_literal(value)) == value
    assert python_literal({"net_arch": [64, 64]}) == "dict(net_arch=[64, 64])"


@pytest.mark.parametrize("algo", ALGOS)
def test_shipped_setting_is_a_point_of_the_search_space(algo):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # FixedTrial warns about a value outside its distribution
        entry = sample_hyperparams(algo, optuna.trial.FixedTrial(SHIPPED_PARAMS[algo]), 1000)
    shipped = load_hyperparams(algo)
    for key, value in shipped.items():
        if key == "n_timesteps":
            assert entry[key] == 1000
        elif key == "policy_kwargs":
            assert parse_kwargs_string(entry[key]) == parse_kwargs_string(value)
        elif key == "ent_coef" and algo == "ppo":
            assert entry[key] == pytest.approx(value, abs=1e-7)
        elif isinstance(value, float):
            assert entry[key] == pytest.approx(value), key
        else:
            assert entry[key] == value, key
    split_hyperparams(entry)  # and the entry is one that train reads


@pytest.mark.parametrize("schedule", ["constant", "linear"])
def test_ppo_learning_rate_schedule_is_sampled_and_read_by_train(schedule):
    params = {**SHIPPED_PARAMS["ppo"], "lr_schedule": schedule, "learning_rate": 3e-4}
    entry = sample_hyperparams("ppo", optuna.trial.FixedTrial(params), 1000)
    lr = split_hyperparams(entry)["algo_kwargs"]["learning_rate"]
    if schedule == "constant":
        assert entry["learning_rate"] == lr == 3e-4
    else:
        assert entry["learning_rate"] == "lin_0.0003"
        assert lr(1.0) == pytest.approx(3e-4) and lr(0.5) == pytest.approx(1.5e-4) and lr(0.0) == 0.0


# -- studies in this process ---------------------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.parametrize("algo", ALGOS)
def test_best_yml_is_zoo_format_and_trains(tmp_path, algo, capsys):
    cfg = _cfg(tmp_path, algo, trials=1)
    _queue(cfg, [1e-3])
    result = tune(cfg)
    assert result["counts"]["complete"] == 1
    best = cfg.study_dir / BEST_FILE
    (trial,) = _trials(cfg.study_dir, algo)
    assert load_hyperparams(algo, best) == trial.user_attrs["hyperparams"]
    record = json.loads((cfg.study_dir / "trials" / "trial-0000" / "model.json").read_text())
    assert record["wall_time_s"] > 0 and record["seed"] == trial.user_attrs["seed"] == 0
    assert record["timesteps_done"] >= cfg.timesteps
    assert len(trial.intermediate_values) == cfg.evaluations
    assert trial.value == pytest.approx(trial.intermediate_values[cfg.evaluations])
    assert "best trials" in capsys.readouterr().out
    out = tmp_path / "run"
    args = ["--hyperparams", str(best), "--timesteps", "128", "--out", str(out), "--no-progress"]
    assert main(["train", "--algo", algo, *args]) == 0
    assert json.loads((out / "model.json").read_text())["hyperparams"] == load_hyperparams(algo, best)
    (plan,) = plan_sweep(tmp_path / "sweep", algo, "0", SweepSettings(hyperparams={algo: best}))  # sweep reads it too
    assert plan.config.hyperparams == str(best) and plan.action == "train"


@pytest.mark.slow
def test_pruned_trial_stops_at_its_evaluation(tmp_path):
    cfg = _cfg(tmp_path, trials=1, timesteps=400, evaluations=4)
    _queue(cfg, [1e-3])
    result = tune(cfg, pruner=optuna.pruners.ThresholdPruner(lower=2.0))  # J <= 1 < 2: pruned at once
    (trial,) = _trials(cfg.study_dir)
    assert trial.state == optuna.trial.TrialState.PRUNED
    assert list(trial.intermediate_values) == [1]
    assert trial.user_attrs["timesteps_done"] == 100  # training stopped at the first evaluation
    assert result["best_file"] is None and not (cfg.study_dir / BEST_FILE).exists()
    assert "PRUNED" in (cfg.study_dir / "trials.csv").read_text()


def _last_objective(run_dir: Path) -> float:
    import csv

    with open(run_dir / "eval.csv", newline="") as fh:
        return objective_value(list(csv.DictReader(fh))[-1])


@pytest.mark.slow
def test_a_trial_of_several_seeds_scores_its_worst_seed(tmp_path):
    cfg = _cfg(tmp_path, trials=2, seeds_per_trial=2, seed=5)
    _queue(cfg, [1e-3, 2e-3])
    tune(cfg)
    trials = _trials(cfg.study_dir)
    assert [t.user_attrs["seeds"] for t in trials] == [[5, 6], [7, 8]]  # seed + k K + j
    for t in trials:
        tdir = cfg.study_dir / "trials" / f"trial-{t.number:04d}"
        values = [_last_objective(tdir / f"seed-{s}") for s in t.user_attrs["seeds"]]
        for s in t.user_attrs["seeds"]:
            assert json.loads((tdir / f"seed-{s}" / "model.json").read_text())["seed"] == s
        assert t.value == pytest.approx(min(values))
        assert [r["value"] for r in t.user_attrs["runs"]] == pytest.approx(values)
        # the pruner sees run j's evaluations as steps j K + 1 .. (j + 1) K
        assert sorted(t.intermediate_values) == [1, 2, 3, 4]
        assert t.intermediate_values[4] == pytest.approx(values[1])
    csv_text = (cfg.study_dir / "trials.csv").read_text()
    assert "5 6" in csv_text and "7 8" in csv_text
    assert "trained on seeds" in (cfg.study_dir / BEST_FILE).read_text()


def test_trial_objective_takes_the_worst_run_and_the_slowest_time_to_success():
    runs = [
        {
            "value": 0.97,
            "success_rate": 1.0,
            "rms_error": 0.03,
            "wall_time_s": 10.0,
            "timesteps_done": 100,
            "time_to_success": {"timesteps": 50, "wall_time_s": 5.0},
        },
        {
            "value": 0.60,
            "success_rate": 0.65,
            "rms_error": 0.05,
            "wall_time_s": 12.5,
            "timesteps_done": 100,
            "time_to_success": {"timesteps": 80, "wall_time_s": 9.0},
        },
    ]
    r = trial_objective(runs)
    assert (r["value"], r["success_rate"], r["rms_error"]) == (0.60, 0.65, 0.05)
    assert r["wall_time_s"] == 22.5 and r["time_to_success"] == {"timesteps": 80, "wall_time_s": 9.0}
    runs[0]["time_to_success"] = None  # one seed never reached 95 %: the setting did not
    assert trial_objective(runs)["time_to_success"] is None
    with pytest.raises(ValueError, match="at least one run"):
        trial_objective([])


@pytest.mark.slow
def test_new_study_runs_the_shipped_setting_first(tmp_path):
    cfg = _cfg(tmp_path)
    study = create_study(cfg)
    (queued,) = study.get_trials(deepcopy=False)
    assert queued.state == optuna.trial.TrialState.WAITING and queued.user_attrs["shipped"]
    assert queued.system_attrs["fixed_params"] == SHIPPED_PARAMS["sac"]
    create_study(cfg)  # opening it again queues nothing more
    assert len(_trials(cfg.study_dir)) == 1


# -- processes: kill and resume, two workers --------------------------------------------------------------
def _states(db: Path) -> list[str]:
    """The trials' states, a running trial that trains (heartbeat sent, run directory made) as ``RUNNING+TRAINING``."""
    query = (
        "SELECT state, EXISTS (SELECT 1 FROM trial_heartbeats h WHERE h.trial_id = t.trial_id) "
        "AND EXISTS (SELECT 1 FROM trial_user_attributes a WHERE a.trial_id = t.trial_id AND a.key = 'run_dir') "
        "FROM trials t ORDER BY number"
    )
    try:
        con = sqlite3.connect(f"{db.resolve().as_uri()}?mode=ro", uri=True)
        try:
            return [s + ("+TRAINING" if s == "RUNNING" and hb else "") for s, hb in con.execute(query)]
        finally:
            con.close()
    except sqlite3.Error:
        return []


@pytest.mark.slow
def test_study_resumes_after_sigkill_without_losing_finished_trials(tmp_path):
    cfg = _cfg(tmp_path, trials=3, timesteps=1000)
    _queue(cfg, [1e-3, 2e-3, 3e-3])
    args = ["--algo", "sac", "--trials", "3", "--timesteps", "1000", "--evaluations", "2", "--eval-episodes", "2"]
    args += ["--heartbeat", "1", "--study-dir", str(cfg.study_dir)]
    proc = _cli(args)
    db = cfg.study_dir / STUDY_FILE
    deadline = time.time() + 240
    while time.time() < deadline:
        states = _states(db)
        if "COMPLETE" in states and "RUNNING+TRAINING" in states:  # killed while it trains
            break
        assert proc.poll() is None, proc.stdout.read()
        time.sleep(0.1)
    else:
        pytest.fail("no trial completed in time")
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    before = {t.number: (t.state, t.value, t.params) for t in _trials(cfg.study_dir)}
    done_before = {n: v for n, v in before.items() if v[0] == optuna.trial.TrialState.COMPLETE}
    killed = [n for n, v in before.items() if v[0] == optuna.trial.TrialState.RUNNING]
    assert done_before and len(killed) == 1

    proc = _cli(args)
    out, _ = proc.communicate(timeout=300)
    assert proc.returncode == 0, out
    after = {t.number: t for t in _trials(cfg.study_dir)}
    for n, (state, value, params) in done_before.items():  # finished trials kept as they were
        assert after[n].state == state and after[n].value == value and after[n].params == params
    states = [t.state for t in after.values()]
    finished = [t for t in after.values() if t.state == optuna.trial.TrialState.COMPLETE]
    assert len(finished) == 3 and optuna.trial.TrialState.RUNNING not in states
    (failed,) = [t for t in after.values() if t.state == optuna.trial.TrialState.FAIL]
    assert failed.number == killed[0]
    (retry,) = [t for t in finished if t.system_attrs.get("failed_trial") == killed[0]]
    assert retry.params == failed.params and retry.user_attrs["seed"] == failed.user_attrs["seed"]
    assert sorted(t.params["learning_rate"] for t in finished) == [1e-3, 2e-3, 3e-3]  # none lost, none twice


@pytest.mark.slow
def test_two_workers_share_a_study_without_duplicated_or_lost_trials(tmp_path):
    rates = [1e-3, 2e-3, 3e-3, 4e-3]
    cfg = _cfg(tmp_path, trials=4, timesteps=600)
    _queue(cfg, rates)
    args = ["--algo", "sac", "--trials", "4", "--timesteps", "600", "--evaluations", "2", "--eval-episodes", "2"]
    args += ["--heartbeat", "1", "--study-dir", str(cfg.study_dir), "--workers", "2"]
    proc = _cli(args)
    out, _ = proc.communicate(timeout=300)
    assert proc.returncode == 0, out
    trials = _trials(cfg.study_dir)
    assert [t.state for t in trials] == [optuna.trial.TrialState.COMPLETE] * 4
    assert sorted(t.number for t in trials) == [0, 1, 2, 3]
    assert sorted(t.params["learning_rate"] for t in trials) == rates
    assert sorted(t.user_attrs["seed"] for t in trials) == [0, 1, 2, 3]
    assert len({t.user_attrs["worker"]["pid"] for t in trials}) == 2  # both workers ran trials
    for t in trials:
        assert (cfg.study_dir / "trials" / f"trial-{t.number:04d}" / "model.json").is_file()
    assert "4 complete, 0 pruned, 0 failed, 0 running, 0 waiting" in out


@pytest.mark.slow
def test_trial_whose_worker_died_before_its_first_heartbeat_is_run_again(tmp_path):
    cfg = _cfg(tmp_path, trials=2)
    _queue(cfg, [1e-3, 2e-3])
    orphan = create_study(cfg).ask()  # as a worker killed between creating the trial and running it
    tune(cfg)
    trials = {t.number: t for t in _trials(cfg.study_dir)}
    assert trials[orphan.number].state == optuna.trial.TrialState.FAIL
    finished = [t for t in trials.values() if t.state == optuna.trial.TrialState.COMPLETE]
    assert sorted(t.params["learning_rate"] for t in finished) == [1e-3, 2e-3]
    assert [t.system_attrs.get("failed_trial") for t in finished].count(orphan.number) == 1


# -- bad input ----------------------------------------------------------------------------------------------
def _one_line_error(capsys, *flags: str) -> str:
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "Traceback" not in err, err
    for flag in flags:
        assert flag in err, err
    return err


BASE_ARGS = ["--trials", "2", "--timesteps", "256", "--evaluations", "2", "--eval-episodes", "2"]


def test_unknown_algorithm_and_trials_below_one_are_rejected(tmp_path, capsys):
    d = tmp_path / "study"
    with pytest.raises(SystemExit) as exc:
        main(["tune", "--algo", "dqn", *BASE_ARGS, "--study-dir", str(d)])
    assert exc.value.code == 2
    _one_line_error(capsys, "--algo", "dqn")
    with pytest.raises(SystemExit) as exc:
        main(["tune", "--algo", "sac", "--trials", "0", "--timesteps", "256", "--study-dir", str(d)])
    assert exc.value.code == 2
    _one_line_error(capsys, "--trials")
    with pytest.raises(SystemExit) as exc:  # argparse: below 1
        main(["tune", "--algo", "sac", *BASE_ARGS, "--seeds-per-trial", "0", "--study-dir", str(d)])
    assert exc.value.code == 2
    _one_line_error(capsys, "--seeds-per-trial")
    assert main(["tune", "--algo", "sac", *BASE_ARGS, "--seeds-per-trial", "101", "--study-dir", str(d)]) == 2
    _one_line_error(capsys, "--seeds-per-trial", "[1, 100]")
    assert not d.exists()


@pytest.mark.slow
def test_study_of_another_algorithm_or_budget_is_not_touched(tmp_path, capsys):
    cfg = _cfg(tmp_path)
    create_study(cfg)
    db = cfg.study_dir / STUDY_FILE
    snapshot = db.read_bytes()
    d = str(cfg.study_dir)
    assert main(["tune", "--algo", "ppo", *BASE_ARGS, "--study-dir", d]) == 2
    _one_line_error(capsys, "--algo", "sac")
    args = ["--trials", "2", "--timesteps", "999", "--evaluations", "2", "--eval-episodes", "2"]
    assert main(["tune", "--algo", "sac", *args, "--study-dir", d]) == 2
    _one_line_error(capsys, "--timesteps", "256")
    assert main(["tune", "--algo", "sac", *BASE_ARGS, "--seeds-per-trial", "3", "--study-dir", d]) == 2
    _one_line_error(capsys, "--seeds-per-trial", "1")  # the study's value
    assert db.read_bytes() == snapshot
    assert sorted(p.name for p in cfg.study_dir.iterdir()) == [".trials.lock", STUDY_FILE]


def test_study_dir_that_is_a_file_or_not_a_study_is_rejected(tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("x")
    assert main(["tune", "--algo", "sac", *BASE_ARGS, "--study-dir", str(f)]) == 2
    _one_line_error(capsys, "--study-dir")
    d = tmp_path / "other"
    d.mkdir()
    (d / STUDY_FILE).write_bytes(b"not a database at all" * 100)
    assert main(["tune", "--algo", "sac", *BASE_ARGS, "--study-dir", str(d)]) == 2
    _one_line_error(capsys, "--study-dir")
    assert (d / STUDY_FILE).read_bytes() == b"not a database at all" * 100
    assert f.read_text() == "x"


def test_missing_optuna_names_the_extra(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "optuna", None)  # import optuna now fails
    d = tmp_path / "study"
    assert main(["tune", "--algo", "sac", *BASE_ARGS, "--study-dir", str(d)]) == 2
    _one_line_error(capsys, "funnel-arm[tune]", "optuna")
    assert not d.exists()
