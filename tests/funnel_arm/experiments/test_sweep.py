"""funnel-arm sweep: seed and algorithm parsing, run directories, local/Ray equality, resuming, bad input."""

from __future__ import annotations

import csv
import importlib.util
import json
import sys
from pathlib import Path

import pytest

from baselines.safety import DEFAULT_RESIDUAL_BOUND, SafetySpec
from funnel_arm.experiments.sweep import (
    SweepSettings,
    algo_of_dir,
    dir_name,
    find_runs,
    parse_algos,
    parse_seeds,
    plan_sweep,
    sweep,
)
from funnel_env.errors import ParamError

HAS_RAY = importlib.util.find_spec("ray") is not None
STEPS = 256  # PPO with the tiny file: 2 envs x 64 steps per rollout, 2 rollouts
TINY_PLAN = {"timesteps": STEPS, "eval_freq": 128, "checkpoint_freq": 128, "n_envs": 2, "eval_episodes": 2}
SHIPPED_PPO = json.loads((Path(__file__).resolve().parents[3] / "train" / "agents" / "ppo.json").read_text())
SHIPPED_PPO_STEPS = SHIPPED_PPO["timesteps_total"]  # a sweep's default steps for ppo


# -- parsing -------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "text, seeds",
    [("0-4", [0, 1, 2, 3, 4]), ("0,2,5", [0, 2, 5]), ("3", [3]), (" 0-1, 7 ", [0, 1, 7]), ("999999", [999999])],
)
def test_parse_seeds(text, seeds):
    assert parse_seeds(text) == seeds


@pytest.mark.parametrize(
    "text, words",
    [
        ("", "empty"),
        ("  ", "empty"),
        ("4-2", "reversed"),
        ("-1", "not a seed"),
        ("-3-2", "not a seed"),
        ("1000000", "not below 1000000"),
        ("0-1000000", "not below 1000000"),
        ("a", "not a seed"),
        ("1.5", "not a seed"),
        ("0-", "not a seed"),
        ("0,,2", "not a seed"),
        ("1,1", "twice"),
        ("0-2,2", "twice"),
    ],
)
def test_parse_seeds_rejects(text, words):
    with pytest.raises(ParamError, match="^seeds: ") as exc:
        parse_seeds(text)
    assert words in str(exc.value) and exc.value.param == "seeds"


def test_parse_algos_and_dir_names():
    specs = parse_algos("ppo,sac+res,td3+filter,sac+res+filter")
    assert [s.name for s in specs] == ["ppo", "sac+res", "td3+filter", "sac+res+filter"]
    assert [(s.base, s.safety.residual, s.safety.filter_name) for s in specs] == [
        ("ppo", None, None),
        ("sac", "funnel-lin", None),
        ("td3", None, "predictive"),
        ("sac", "funnel-lin", "predictive"),
    ]
    # the sweep's residual variants state their own bound, 1 N m, not the library's default
    assert specs[1].safety.to_dict() == {"residual": "funnel-lin", "residual_bound": 1.0, "filter": None}
    assert specs[1].safety.residual_bound != DEFAULT_RESIDUAL_BOUND
    assert specs[0].safety.to_dict() == {}
    assert [dir_name(s.name) for s in specs] == ["ppo", "sac-res", "td3-filter", "sac-res-filter"]
    assert all(algo_of_dir(dir_name(s.name)) == s.name for s in specs)
    assert algo_of_dir("sac+res") is None and algo_of_dir("a2c") is None
    (robust, res_robust) = parse_algos("sac+robust,sac+res+robust")
    shipped = json.loads((Path(__file__).resolve().parents[3] / "train/agents/sac_robust_filtered.json").read_text())
    assert res_robust.safety.to_dict() == shipped["safety"]  # the shipped sac_robust_filtered's shield
    assert robust.safety.to_dict() == {"residual": None, "residual_bound": None, "filter": "robust"}
    assert dir_name(robust.name) == "sac-robust" and algo_of_dir("sac-robust") == "sac+robust"
    (single,) = parse_algos("sac+robust-single")  # the robust filter of one backup, (23)
    assert single.safety.to_dict() == {"residual": None, "residual_bound": None, "filter": "robust-single"}
    assert algo_of_dir(dir_name(single.name)) == "sac+robust-single" and dir_name(single.name) == "sac-robust-single"
    with pytest.raises(ParamError, match="robust-single"):  # the error lists it among the variants
        parse_algos("sac+robust-double")
    for bad, words in (("a2c", "unknown algorithm 'a2c'"), ("sac+filter+res", "unknown"), ("ppo,ppo", "twice")):
        with pytest.raises(ParamError, match="^algos: ") as exc:
            parse_algos(bad)
        assert words in str(exc.value)
    with pytest.raises(ParamError, match="^algos: empty"):
        parse_algos(" , ")


def test_plan_uses_the_shipped_agents_settings(tmp_path, rl_extra):
    plans = plan_sweep(tmp_path / "runs", "ppo,sac+res+filter", "0-1")
    assert [(p.algo, p.seed, p.action) for p in plans] == [
        ("ppo", 0, "train"),
        ("ppo", 1, "train"),
        ("sac+res+filter", 0, "train"),
        ("sac+res+filter", 1, "train"),
    ]
    ppo, sac = plans[0].config, plans[3].config
    shipped_sac = json.loads((Path("train/agents") / "sac.json").read_text())
    assert (ppo.timesteps, ppo.n_envs, ppo.scenario) == (300_000, 16, "random")
    assert ppo.timesteps == SHIPPED_PPO_STEPS and sac.n_envs == shipped_sac["n_envs"]
    assert (ppo.eval_freq, ppo.checkpoint_freq, sac.eval_freq, sac.checkpoint_freq) == (10_000,) * 4
    assert sac.safety == SafetySpec("funnel-lin", 1.0, "predictive") and (ppo.seed, sac.seed) == (0, 1)
    assert plans[3].out == str((tmp_path / "runs" / "sac-res-filter" / "seed-1").absolute())
    # a variant trains as the shipped agent of that variant where there is one (same safety and intervention
    # penalty), else as its base algorithm's (td3+robust: td3's)
    agents = tmp_path / "agents"
    agents.mkdir()
    for name in ("ppo", "sac", "td3"):
        (agents / f"{name}.json").write_text((Path("train/agents") / f"{name}.json").read_text())
        (agents / f"{name}.zip").touch()
    shipped_td3 = json.loads((agents / "td3.json").read_text())
    robust_doc = {**shipped_sac, "timesteps_total": 123_000, "safety": SafetySpec(filter_name="robust").to_dict()}
    (agents / "sac_robust_filtered.zip").touch()
    (agents / "sac_robust_filtered.json").write_text(json.dumps(robust_doc))
    robust = plan_sweep(tmp_path / "runs", "sac+robust,td3+robust", "0", agents_dir=agents)
    assert [p.config.timesteps for p in robust] == [123_000, shipped_td3["timesteps_total"]]
    # trained with an intervention penalty: a sweep with that penalty takes its settings, one without does not
    (agents / "sac_robust_filtered.json").write_text(json.dumps({**robust_doc, "intervention_penalty": 1.5}))
    (plain,) = plan_sweep(tmp_path / "runs", "sac+robust", "0", agents_dir=agents)
    assert (plain.config.timesteps, plain.config.intervention_penalty) == (shipped_sac["timesteps_total"], 0.0)
    penalised = plan_sweep(tmp_path / "runs", "sac,sac+robust", "0", SweepSettings(intervention_penalty=1.5), agents)
    assert [p.config.intervention_penalty for p in penalised] == [0.0, 1.5]  # the plain algorithm has none
    assert penalised[1].config.timesteps == 123_000
    assert "--intervention-penalty 1.5" in penalised[1].config.to_command("r")
    with pytest.raises(ParamError, match="^intervention_penalty needs a safe variant in algos"):
        plan_sweep(tmp_path / "runs", "sac", "0", SweepSettings(intervention_penalty=1.5), agents)
    # no shipped agent trained behind robust-single: sac's settings, behind that filter
    (single,) = plan_sweep(tmp_path / "runs", "sac+robust-single", "0")
    assert single.config.timesteps == shipped_sac["timesteps_total"]
    assert single.config.safety == SafetySpec(filter_name="robust-single")
    over = plan_sweep(tmp_path / "runs", "td3", "3", SweepSettings(timesteps=500, eval_freq=100, n_envs=2))[0].config
    assert (over.timesteps, over.eval_freq, over.checkpoint_freq, over.n_envs) == (500, 100, 100, 2)
    assert not (tmp_path / "runs").exists()  # planning writes nothing


def test_each_run_records_the_train_command_that_makes_it(tmp_path, rl_extra):
    """The command in a sweep run's JSON is a ``funnel-arm train`` line that parses back to the run's settings."""
    import shlex

    from funnel_arm.cli import build_parser
    from funnel_arm.commands.train import config_of

    hp = {"ppo": Path("train/hyperparams/ppo.yml").resolve()}
    plans = plan_sweep(tmp_path / "r u n s", "ppo,sac+res+filter,td3+filter", "2", SweepSettings(hyperparams=hp))
    for plan in plans:
        argv = shlex.split(plan.config.to_command(plan.out, resume=True))
        assert argv[:2] == ["funnel-arm", "train"]
        a = build_parser().parse_args(argv[1:])
        assert (config_of(a), a.out, a.resume, a.no_progress) == (plan.config, plan.out, True, True)
        assert (a.hyperparams is None) == (plan.algo != "ppo")


# -- runs -------------------------------------------------------------------------------------------------
def _tiny_sweep(out, hp, seeds="0-1", workers=0, ray_address=None, **kw):
    settings = SweepSettings(**{**TINY_PLAN, "hyperparams": {"ppo": hp}, **kw})
    return sweep(out, "ppo", seeds, settings, workers=workers, ray_address=ray_address, progress=None)


def _facts(run_dir: Path) -> tuple[dict, list[dict]]:
    """model.json without what depends on the machine or the moment, and eval.csv."""
    doc = json.loads((run_dir / "model.json").read_text())
    for k in ("wall_time_s", "command", "versions"):
        doc.pop(k)
    if doc.get("time_to_success"):
        doc["time_to_success"].pop("wall_time_s")
    with open(run_dir / "eval.csv") as fh:
        return doc, list(csv.DictReader(fh))


@pytest.fixture(scope="module")
def inline_sweep(tmp_path_factory, make_tiny_hyperparams):
    """A tiny sweep (ppo, seeds 0 and 1) trained in this process."""
    tmp = tmp_path_factory.mktemp("inline")
    hp = make_tiny_hyperparams(tmp, "ppo")
    plans, results = _tiny_sweep(tmp / "runs", hp)
    assert [r.ok for r in results] == [True, True], [r.error for r in results]
    return tmp / "runs", hp, plans


@pytest.mark.slow
def test_a_sweep_trains_ordinary_runs_and_skips_them_when_rerun(inline_sweep, capsys):
    runs, hp, plans = inline_sweep
    for seed in (0, 1):
        doc, rows = _facts(runs / "ppo" / f"seed-{seed}")
        assert (doc["algo"], doc["seed"], doc["n_envs"], doc["timesteps_total"]) == ("ppo", seed, 2, STEPS)
        assert doc["timesteps_done"] >= STEPS and doc["hyperparams_file"] == str(hp)
        assert set(doc["training_violations"]) == {
            "episodes",
            "funnel_violation_episodes",
            "beta_exit_episodes",
            "violation_steps",
        }
        assert [int(r["timesteps"]) for r in rows] == [128, 256]
    assert _facts(runs / "ppo" / "seed-0")[1] != _facts(runs / "ppo" / "seed-1")[1]  # the seeds differ
    before = {p: p.stat().st_mtime_ns for p in runs.rglob("*") if p.is_file()}
    settings = SweepSettings(**TINY_PLAN, hyperparams={"ppo": hp})
    plans2, results2 = sweep(runs, "ppo", "0-1", settings, workers=0, progress=sys.stdout)
    assert [p.action for p in plans2] == ["skip", "skip"] and results2 == []
    assert "2 finished" in capsys.readouterr().out
    assert before == {p: p.stat().st_mtime_ns for p in runs.rglob("*") if p.is_file()}
    assert [(a, s) for a, s, _ in find_runs(runs)] == [("ppo", 0), ("ppo", 1)]


@pytest.mark.slow
@pytest.mark.parametrize("where", ["processes", "ray"])
def test_local_processes_and_ray_give_the_same_runs(where, inline_sweep, tmp_path, request):
    runs, hp, _ = inline_sweep
    if where == "ray":
        if not HAS_RAY:
            pytest.skip("ray is not installed (pip install 'funnel-arm[cluster]')")
        request.getfixturevalue("local_ray")
        plans, results = _tiny_sweep(tmp_path / "runs", hp, ray_address="auto")
    else:
        plans, results = _tiny_sweep(tmp_path / "runs", hp, workers=2)
    assert [r.ok for r in results] == [True, True], [r.error for r in results]
    for seed in (0, 1):
        mine, theirs = _facts(tmp_path / "runs" / "ppo" / f"seed-{seed}"), _facts(runs / "ppo" / f"seed-{seed}")
        assert mine == theirs


@pytest.fixture(scope="module")
def local_ray():
    """A local Ray instance with 2 CPUs (the workers import this checkout)."""
    import ray

    from funnel_arm.experiments.executor import ray_runtime_env

    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False, runtime_env=ray_runtime_env())
    yield ray
    ray.shutdown()


@pytest.mark.slow
def test_an_interrupted_sweep_resumes_and_finishes(tmp_path, make_tiny_hyperparams, monkeypatch):
    import train.callbacks as tc  # the periodic checkpoints are the callback's

    hp = make_tiny_hyperparams(tmp_path, "ppo")
    real = tc.save_checkpoint
    calls = []

    def save_then_interrupt(*args, **kwargs):  # Ctrl-C right after the first periodic checkpoint
        real(*args, **kwargs)
        calls.append(1)
        if len(calls) == 1:
            raise KeyboardInterrupt

    monkeypatch.setattr(tc, "save_checkpoint", save_then_interrupt)
    with pytest.raises(KeyboardInterrupt):
        _tiny_sweep(tmp_path / "runs", hp, seeds="0")
    run_dir = tmp_path / "runs" / "ppo" / "seed-0"
    state = json.loads((run_dir / "checkpoint" / "state.json").read_text())
    assert 0 < state["timesteps_done"] < STEPS and not (run_dir / "model.json").exists()
    monkeypatch.setattr(tc, "save_checkpoint", real)
    plans, results = _tiny_sweep(tmp_path / "runs", hp, seeds="0-1")
    assert [(p.seed, p.action) for p in plans] == [(0, "resume"), (1, "train")]
    assert plans[0].done == state["timesteps_done"]
    assert [r.ok for r in results] == [True, True], [r.error for r in results]
    doc, rows = _facts(run_dir)
    assert doc["timesteps_done"] >= STEPS
    ts = [int(r["timesteps"]) for r in rows]
    assert ts == sorted(set(ts)) and ts[-1] >= STEPS - 128


@pytest.mark.slow
def test_a_sweep_to_more_steps_continues_the_finished_runs(tmp_path, make_tiny_hyperparams):
    hp = make_tiny_hyperparams(tmp_path, "ppo")
    _tiny_sweep(tmp_path / "runs", hp, seeds="0", timesteps=128)
    plans, results = _tiny_sweep(tmp_path / "runs", hp, seeds="0")
    assert [p.action for p in plans] == ["resume"] and results[0].ok, results[0].error
    doc, rows = _facts(tmp_path / "runs" / "ppo" / "seed-0")
    assert doc["timesteps_done"] >= STEPS and [int(r["timesteps"]) for r in rows] == [128, 256]


def test_leftovers_without_a_checkpoint_are_set_aside(tmp_path, rl_extra):
    run_dir = tmp_path / "runs" / "ppo" / "seed-0"
    (run_dir / "tb").mkdir(parents=True)
    (run_dir / "eval.csv").write_text("x\n")
    assert [p.action for p in plan_sweep(tmp_path / "runs", "ppo", "0")] == ["abandoned"]
    from funnel_arm.experiments.sweep import _set_aside

    dest = _set_aside(run_dir)
    assert dest == run_dir / ".abandoned-0" and (dest / "eval.csv").read_text() == "x\n" and (dest / "tb").is_dir()
    assert [p.action for p in plan_sweep(tmp_path / "runs", "ppo", "0")] == ["train"]


# -- bad input ------------------------------------------------------------------------------------------
def _model_json(run_dir: Path, **fields) -> Path:
    run_dir.mkdir(parents=True, exist_ok=True)
    doc = {
        "algo": "ppo",
        "seed": 0,
        "scenario": "random",
        "n_envs": SHIPPED_PPO["n_envs"],
        "timesteps_done": 10,
        "safety": {},
    }
    doc["env_kwargs"] = {"normalize_action": True, "terminate_on_violation": True, "scenario": "random"}
    doc.update(fields)
    (run_dir / "model.json").write_text(json.dumps(doc))
    return run_dir / "model.json"


@pytest.mark.parametrize(
    "fields, text, words",
    [
        ({"algo": "sac"}, None, ("foreign run", "algo = 'sac'")),
        ({"seed": 3}, None, ("foreign run", "seed = 3")),
        ({"n_envs": 2}, None, ("foreign run", "n_envs = 2")),
        ({"safety": {"filter": "predictive"}}, None, ("foreign run", "safety")),
        ({}, "{not json", ("corrupt run", "JSONDecodeError")),
        ({}, "[1, 2]", ("corrupt run", "not a JSON object")),
    ],
)
def test_a_foreign_or_corrupt_run_is_one_line_and_nothing_is_touched(
    tmp_path, cli, user_error, fields, text, words, rl_extra
):
    path = _model_json(tmp_path / "runs" / "ppo" / "seed-0", **fields)
    if text is not None:
        path.write_text(text)
    (path.parent / "model.zip").write_bytes(b"trained weights")
    before = {p: p.read_bytes() for p in (tmp_path / "runs").rglob("*") if p.is_file()}
    rc, out, err = cli(["sweep", "--algos", "ppo", "--seeds", "0-1", "--out", str(tmp_path / "runs"), "--workers", "0"])
    user_error(rc, err, str(path), *words)
    assert before == {p: p.read_bytes() for p in (tmp_path / "runs").rglob("*") if p.is_file()}
    assert not (tmp_path / "runs" / "ppo" / "seed-1").exists()


def test_a_finished_run_without_its_model_or_checkpoint_is_refused(tmp_path, rl_extra):
    _model_json(tmp_path / "runs" / "ppo" / "seed-0", timesteps_done=SHIPPED_PPO_STEPS)
    with pytest.raises(ValueError, match="model.zip: missing"):
        plan_sweep(tmp_path / "runs", "ppo", "0")
    _model_json(tmp_path / "runs" / "ppo" / "seed-0", timesteps_done=5)
    with pytest.raises(ValueError, match="no checkpoint to resume from"):
        plan_sweep(tmp_path / "runs", "ppo", "0")


@pytest.mark.parametrize(
    "argv, words",
    [
        (["--algos", "ppo,a2c"], ("--algos", "a2c")),
        (["--algos", ""], ("--algos", "empty")),
        (["--seeds", ""], ("--seeds", "empty")),
        (["--seeds", "5-1"], ("--seeds", "reversed")),
        (["--seeds", "-1"], ("--seeds", "'-1'")),
        (["--seeds", "0-x"], ("--seeds", "'0-x'")),
        (["--seeds", "2000000"], ("--seeds", "not below 1000000")),
        (["--hyperparams", "sac=x.yml"], ("--hyperparams", "'sac' is not an algorithm of --algos")),
        (["--hyperparams", "ppo"], ("--hyperparams", "ALGO=PATH")),
        (["--hyperparams", "ppo=/nonexistent.yml"], ("--hyperparams", "is not a file")),
        (["--timesteps", "0"], ("--timesteps",)),
        (["--workers", "-1"], ("--workers",)),
    ],
)
def test_bad_input_is_one_line(tmp_path, cli, user_error, argv, words, rl_extra):
    rc, out, err = cli(["sweep", "--algos", "ppo", "--seeds", "0", "--out", str(tmp_path / "runs"), *argv])
    user_error(rc, err, *words)
    assert not (tmp_path / "runs" / "ppo").exists()


def test_find_runs_refuses_what_is_not_a_finished_run(tmp_path):
    runs = tmp_path / "runs"
    with pytest.raises(ValueError, match="is not a directory"):
        find_runs(runs)
    runs.mkdir()
    with pytest.raises(ValueError, match="holds no runs"):
        find_runs(runs)
    (runs / "notes").mkdir()
    with pytest.raises(ValueError, match="notes is not an algorithm's directory"):
        find_runs(runs)
    (runs / "notes").rmdir()
    (runs / "ppo" / "seed-0").mkdir(parents=True)
    with pytest.raises(ValueError, match="has no model.json"):
        find_runs(runs)
    _model_json(runs / "ppo" / "seed-0", timesteps_total=10, seed=1)
    with pytest.raises(ValueError, match="foreign run"):
        find_runs(runs)
    _model_json(runs / "ppo" / "seed-0", timesteps_total=20)
    with pytest.raises(ValueError, match="unfinished run"):
        find_runs(runs)
