"""``funnel-arm robustness``: scores, CSV columns, a quick sweep, failed jobs, bad input, local vs Ray."""

from __future__ import annotations

import csv
import importlib.util
import math

import pytest

import funnel_arm.experiments.robustness as rb
from funnel_arm.cli import main
from funnel_arm.experiments.robustness import (
    CRITERIA,
    CSV_COLUMNS,
    MAP_COLUMNS,
    RobustnessConfig,
    parse_levels,
    run_robustness,
    scores,
)
from funnel_env.errors import ParamError
from tests.conftest import require, results_of


def _read(path):
    with open(path) as fh:
        reader = csv.DictReader(fh)
        return list(reader.fieldnames), list(reader)


def test_score_of_a_hand_made_table():
    rows = [
        # a: delay passes at 2 of 4 levels (0.5 is not more than half), noise at 1 of 1
        {"policy": "a", "criterion": "delay", "success_rate": 1.0},
        {"policy": "a", "criterion": "delay", "success_rate": 0.55},
        {"policy": "a", "criterion": "delay", "success_rate": 0.5},
        {"policy": "a", "criterion": "delay", "success_rate": 0.0},
        {"policy": "a", "criterion": "obs_noise", "success_rate": 0.9},
        # b: no level passes on delay, 1 of 2 on noise
        {"policy": "b", "criterion": "delay", "success_rate": 0.2},
        {"policy": "b", "criterion": "obs_noise", "success_rate": 0.6},
        {"policy": "b", "criterion": "obs_noise", "success_rate": 0.4},
    ]
    table = scores(rows)
    assert [list(r) for r in table] == [["policy", "score", "delay", "obs_noise"]] * 2
    assert table[0] == {"policy": "a", "score": pytest.approx(0.75), "delay": 0.5, "obs_noise": 1.0}
    assert table[1] == {"policy": "b", "score": pytest.approx(0.25), "delay": 0.0, "obs_noise": 0.5}
    only = scores(rows, ["obs_noise"])
    assert only[1] == {"policy": "b", "score": 0.5, "obs_noise": 0.5}


def test_breaking_points_of_a_hand_made_table():
    rows = [
        {"policy": "a", "criterion": "actuator", "value": v, "success_rate": sr}
        for v, sr in ((0.1, 0.2), (0.2, 0.5), (0.5, 0.9), (1.0, 1.0), (1.5, 0.6), (2.0, 0.0))
    ]
    rows += [{"policy": "a", "criterion": "delay", "value": v, "success_rate": 1.0} for v in (0, 1, 2)]
    got = rb.breaking_points(rows)
    assert got == [
        {"policy": "a", "criterion": "actuator", "nominal_success_rate": 1.0, "fails_below": 0.2, "fails_above": 2.0},
        {"policy": "a", "criterion": "delay", "nominal_success_rate": 1.0, "fails_below": None, "fails_above": None},
    ]


def test_default_levels_cover_every_criterion():
    assert len(CRITERIA) >= 6
    for name, crit in CRITERIA.items():
        assert len(crit.levels) >= 11, name
        assert list(crit.levels) == sorted(crit.levels), name
        assert crit.nominal in crit.levels, name
        assert crit.env_kwargs(crit.nominal) == {}, name
    lv = parse_levels(["5", "delay=0,3"], ["dt", "delay"], None)
    assert len(lv["dt"]) == 5 and lv["dt"][0] == CRITERIA["dt"].levels[0] and lv["dt"][-1] == CRITERIA["dt"].levels[-1]
    assert lv["delay"] == (0.0, 3.0)
    assert CRITERIA["obs_noise"].env_kwargs(0.01) == {"imperfections": {"obs_noise_std": (0.01, 0.01, 0.1, 0.1)}}
    assert CRITERIA["mismatch_c"].env_kwargs(2.0) == {"imperfections": {"plant_scale": {"c": 2.0}}}


@pytest.mark.slow
def test_quick_sweep_of_two_policies(tmp_path, capsys):
    require("plots")  # the sweep writes its figures
    out = tmp_path / "rob"
    code = main(["robustness", "--out", str(out), "--policies", "funnel-lin", "lqr", "--quick", "--workers", "2"])
    assert code == 0
    cols, rows = _read(out / "robustness.csv")
    assert tuple(cols) == CSV_COLUMNS
    assert len(rows) == 2 * sum(len(rb._subset(c.levels, rb.QUICK.levels)) for c in CRITERIA.values())
    assert {r["episodes"] for r in rows} == {"8"}
    scols, srows = _read(out / "scores.csv")
    assert scols == ["policy", "score", *CRITERIA]
    assert [r["policy"] for r in srows] == ["funnel-lin", "lqr"]
    for r in srows:
        per = [float(r[c]) for c in CRITERIA]
        assert float(r["score"]) == pytest.approx(sum(per) / len(per))
    bcols, brows = _read(out / "breaking.csv")
    assert tuple(bcols) == rb.BREAKING_COLUMNS and len(brows) == 2 * len(CRITERIA)
    mcols, mrows = _read(out / "map.csv")
    assert tuple(mcols) == MAP_COLUMNS and len(mrows) == 2 * 9
    for name in CRITERIA:
        assert (out / f"criterion_{name}.png").stat().st_size > 0
    assert (out / "map_lqr.png").is_file() and (out / "maps.png").is_file()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # the temporary directory is gone
    printed = capsys.readouterr().out
    assert "episodes/s" in printed and "funnel-lin" in printed


def test_failed_job_is_reported_and_the_others_are_written(tmp_path, monkeypatch, capsys):
    real = rb.run_cell

    def flaky(ref, env, seeds, scenario, horizon):
        if env.get("dt") == 0.02:
            raise RuntimeError("simulated crash")
        return real(ref, env, seeds, scenario, horizon)

    monkeypatch.setattr(rb, "run_cell", flaky)
    argv = ["robustness", "--out", str(tmp_path / "o"), "--policies", "lqr", "--criteria", "dt"]
    argv += ["--levels", "dt=0.01,0.02,0.05", "--seeds", "2", "--workers", "0", "--no-map", "--no-plots"]
    assert main(argv) == 1
    err = capsys.readouterr().err
    assert "1 jobs failed" in err and "'criterion': 'dt'" in err and "'value': 0.02" in err and "simulated crash" in err
    assert not (tmp_path / "o").exists()  # a run with failed jobs never becomes --out
    _, rows = _read(tmp_path / "o.partial" / "robustness.csv")  # the finished jobs are kept beside it
    assert [r["value"] for r in rows] == ["0.01", "0.05"]


def test_workers_is_typed_as_in_every_command(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:  # the parser's own check, before any work
        main(["robustness", "--out", str(tmp_path / "o"), "--workers", "-1"])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and "argument --workers: must be an integer >= 0, got '-1'" in err, err


@pytest.mark.parametrize(
    ("argv", "flag"),
    [
        (["--levels", "obs_noise=-0.1"], "--levels: obs_noise levels must be >= 0"),
        (["--levels", "torque_noise=0.1,-1"], "--levels: torque_noise levels must be >= 0"),
        (["--levels", "delay=-1"], "--levels: delay levels must be >= 0"),
        (["--levels", "delay=1.5"], "--levels: delay levels are whole control periods"),
        (["--levels", "actuator=0"], "--levels: actuator levels (the actuator response k) must lie in (0, 2]"),
        (["--levels", "actuator=2.5"], "must lie in (0, 2]"),
        (["--levels", "mismatch_m=inf"], "--levels: mismatch_m levels must be finite"),
        (["--levels", "disturbance=nan"], "--levels: disturbance levels must be finite"),
        (["--levels", "mismatch_d=0"], "--levels: mismatch_d levels must be > 0"),
        (["--levels", "dt=0.007"], "--levels: dt = 0.007 s does not divide"),
        (["--levels", "0"], "--levels: the number of levels must be >= 1"),
        (["--levels", "wind=1"], "--levels: unknown criterion 'wind'"),
        (["--criteria", "wind"], "--criteria: unknown criterion 'wind'"),
        (["--policies", "nope"], "--policies: unknown policy 'nope'"),
        (["--seeds", "0"], "--seeds must be an integer in [1, 10000]"),
        (["--scenario", "moon"], "--scenario: scenario must be one of"),
        (["--ray-address", "127.0.0.1:1"], "--ray-address"),
        (["--dt", "0"], "--dt must be a finite number > 0"),
        (["--dt", "0.007"], "--dt: dt = 0.007 s does not divide"),
    ],
)
def test_bad_input_is_one_line_naming_the_flag_exit_2(tmp_path, capsys, argv, flag):
    out = tmp_path / "o"
    base = [] if "--policies" in argv else ["--policies", "lqr"]
    if importlib.util.find_spec("matplotlib") is None:  # else the missing plots extra is named first
        base.append("--no-plots")
    assert main(["robustness", "--out", str(out), *base, *argv]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("funnel-arm robustness: ") and flag in err, err
    assert not out.exists()


def test_agents_act_as_loaded_by_evaluate(rl_extra):
    """The sweep's cached agent (evaluation mode set once) takes the same actions as ``resolve_policy``'s."""
    from runner.agents import shipped_agents
    from runner.rollout import resolve_policy, run_episodes

    agents = shipped_agents()
    if not agents:
        pytest.skip("no shipped agents")
    ref, seeds = str(agents[0]), [2_000_000, 2_000_001]
    env = {"imperfections": {"obs_noise_std": 0.01, "input_delay": 2}}
    plain = resolve_policy(ref)
    plain.env_kwargs.update(env)
    want = run_episodes(plain, "random", seeds, horizon=1.0).summary()
    got = rb.run_cell(ref, env, seeds, "random", 1.0)
    assert got["success_rate"] == want["success_rate"] and got["rms_error"] == want["rms_error"]
    assert got["max_abs_u"] == want["max_abs_u"]


def test_bad_levels_raise_value_error():
    with pytest.raises(ParamError, match="^levels: actuator levels") as exc:  # the parameter, not a flag
        parse_levels(["actuator=3"], ["actuator"], None)
    assert exc.value.param == "levels" and exc.value.naming("--levels").startswith("--levels: actuator")
    with pytest.raises(ParamError, match="^criteria: unknown criterion 'nope'"):
        RobustnessConfig(criteria=["nope"])


@pytest.mark.parametrize(
    ("kwargs", "param", "words"),
    [
        ({"dt": 0}, "dt", "must be a finite number > 0, got 0"),
        ({"dt": True}, "dt", "must be a finite number > 0, got True"),
        ({"horizon": -1.0}, "horizon", "must be a finite number > 0"),
        ({"seeds": 0}, "seeds", "must be an integer in [1, 10000], got 0"),
        ({"scenario": "moon"}, "scenario", "moon"),
        ({"policies": []}, "policies", "give at least one policy"),
        ({"policies": ["nope"]}, "policies", "unknown policy 'nope'"),
        ({"horizon": 0.015}, "dt", "horizon"),
    ],
)
def test_the_config_is_checked_when_made(kwargs, param, words):
    with pytest.raises(ParamError) as exc:
        RobustnessConfig(**{"policies": ["lqr"], "criteria": ["delay"], **kwargs})
    assert exc.value.param == param and words in str(exc.value), str(exc.value)


def test_a_checked_config_is_frozen_and_knows_its_plan():
    cfg = RobustnessConfig(["lqr"], ["delay", "delay"], ["delay=0,2"], seeds=3, horizon=0.2)
    assert (
        cfg.names == ("delay",)
        and cfg.level_values == {"delay": (0.0, 2.0)}
        and cfg.seed_list[1:] == [2000001, 2000002]
    )
    assert cfg.refs == (("lqr", "lqr"),) and cfg.policies == ("lqr",)
    with pytest.raises(AttributeError):
        cfg.dt = 0.02  # type: ignore[misc]
    with pytest.raises(ParamError, match="^config must be a RobustnessConfig"):
        run_robustness({"policies": ["lqr"]}, "unused")
    assert math.isnan(scores([{"policy": "a", "criterion": "x", "success_rate": 1.0}], ["x", "y"])[0]["y"])


@pytest.mark.slow
@pytest.mark.skipif(
    importlib.util.find_spec("ray") is None, reason="ray is not installed (pip install 'funnel-arm[cluster]')"
)
def test_local_and_ray_sweeps_write_identical_csvs(tmp_path):
    import ray

    from funnel_arm.experiments.executor import ray_runtime_env

    cfg = RobustnessConfig(
        ["lqr", "funnel-lin"], ["dt", "obs_noise", "torque_noise"], ["3"], 3, horizon=1.5, map_grid=False
    )
    run_robustness(cfg, tmp_path / "local", workers=2, progress=None)
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False, runtime_env=ray_runtime_env())
    try:
        run_robustness(cfg, tmp_path / "ray", ray_address="auto", progress=None)
    finally:
        ray.shutdown()
    for f in ("robustness.csv", "scores.csv"):  # the CPU times differ from run to run
        assert results_of(tmp_path / "local" / f) == results_of(tmp_path / "ray" / f)


def test_an_episode_that_ends_in_a_non_finite_state_is_a_failure_not_a_crash(tmp_path):
    """A mass of 0.001 x nominal blows the state up within a few steps: the env ends those episodes, and the
    policy is not asked to act on their non-finite observations (found by
    tests/funnel_arm/experiments/test_fuzz_robustness.py)."""
    import csv

    from funnel_arm.cli import main

    argv = [
        "robustness",
        "--out",
        str(tmp_path / "rob"),
        "--policies",
        "funnel-lin",
        "--criteria",
        "mismatch_m",
        "--levels",
        "mismatch_m=0.001",
        "--horizon",
        "0.2",
        "--scenario",
        "mismatch",
        "--seeds",
        "4",
        "--workers",
        "0",
        "--no-plots",
        "--no-map",
    ]
    assert main(argv) == 0
    with open(tmp_path / "rob" / "robustness.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [(r["policy"], r["criterion"]) for r in rows] == [("funnel-lin", "mismatch_m")]
    assert float(rows[0]["success_rate"]) == 0.0


def test_the_mpc_is_swept_like_any_policy(tmp_path):
    """``--policies mpc`` sweeps the nonlinear MPC like any policy; the defaults hold it and the shipped
    networks, not the funnel MPC."""
    import csv

    require("opt")
    from funnel_arm.cli import main
    from funnel_arm.experiments.robustness import default_policies

    defaults = default_policies()
    assert {"mpc", "funnel-lin", "mpc-net", "ppo"} <= set(defaults) and "mpc-funnel" not in defaults
    argv = [
        "robustness",
        "--out",
        str(tmp_path / "rob"),
        "--policies",
        "mpc",
        "funnel-lin",
        "--criteria",
        "torque_noise",
        "--levels",
        "torque_noise=0,5",
        "--horizon",
        "0.3",
        "--seeds",
        "2",
        "--workers",
        "0",
        "--no-plots",
        "--no-map",
    ]
    assert main(argv) == 0
    with open(tmp_path / "rob" / "robustness.csv", newline="") as fh:
        rows = {(r["policy"], float(r["value"])): r for r in csv.DictReader(fh)}
    assert set(rows) == {(p, v) for p in ("mpc", "funnel-lin") for v in (0.0, 5.0)}
    assert all(r["episodes"] == "2" for r in rows.values())
    assert float(rows[("mpc", 0.0)]["success_rate"]) == 1.0
