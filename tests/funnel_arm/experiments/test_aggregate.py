"""funnel-arm aggregate and compare --runs: estimates against hand-computed values, exact reproduction, bad input."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest

from tests.conftest import require

require("stats")

from funnel_arm.experiments.aggregate import (  # noqa: E402 - after the skip
    AGGREGATE_COLUMNS,
    aggregate_rows,
    iqm,
    profile_rows,
    read_runs_csv,
    sample_efficiency_rows,
)
from funnel_arm.experiments.sweep import RUNS_COLUMNS  # noqa: E402

pytestmark = pytest.mark.slow  # most tests of this file take more than a few seconds

RMS = [1.0, 2.0, 3.0, 4.0, 100.0]  # IQM: mean of the middle three = 3; mean 22
SUCCESS = [0.0, 0.5, 1.0, 1.0, 1.0]  # IQM (0.5 + 1 + 1) / 3
TTS = [10.0, 20.0, 30.0, None, 50.0]  # seed 3 never reached 95 %: IQM of 10, 20, 30, 50 = 25
REF_RMS = 2.5  # funnel-lin: runs 0 and 1 are better -> P(improvement) = 2/5


@pytest.fixture(autouse=True)
def few_reps(monkeypatch):
    """Fewer bootstrap replications (speed); the exact reproduction holds for any number."""
    monkeypatch.setattr("funnel_arm.experiments.aggregate.BOOTSTRAP_REPS", 300)


def _write(path: Path, rows: list[dict], columns) -> None:
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(columns), extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: "" if r.get(k) is None else r[k] for k in columns})


def _runs_rows() -> list[dict]:
    rows = [
        {
            "algo": "funnel-lin",
            "seed": None,
            "scenario": "random",
            "episodes": 3,
            "rms_error": REF_RMS,
            "success_rate": 1.0,
            "violation_fraction": 0.0,
        }
    ]
    for s in range(5):
        rows.append(
            {
                "algo": "ppo",
                "seed": s,
                "scenario": "random",
                "episodes": 3,
                "rms_error": RMS[s],
                "success_rate": SUCCESS[s],
                "violation_fraction": 0.1 * s,
                "timesteps": 1000,
                "wall_time_s": 60.0 + s,
                "time_to_success_steps": None if TTS[s] is None else 100 * TTS[s],
                "time_to_success_s": TTS[s],
            }
        )
    return rows


@pytest.fixture
def hand_made(tmp_path) -> Path:
    d = tmp_path / "in"
    d.mkdir()
    _write(d / "runs.csv", _runs_rows(), RUNS_COLUMNS)
    eps = []
    for algo, seeds in (("funnel-lin", [None]), ("ppo", range(5))):
        for s in seeds:
            for k, v in enumerate((0.01, 0.1, 1.0)):
                rms = v * (1 + (s or 0))
                eps.append(
                    {
                        "algo": algo,
                        "seed": s,
                        "scenario": "random",
                        "episode_seed": 2_000_000 + k,
                        "rms_error": rms,
                        "completed": k != 2 or algo == "funnel-lin",
                    }
                )
    _write(d / "episodes.csv", eps, ("algo", "seed", "scenario", "episode_seed", "rms_error", "completed"))
    evals = [
        {"algo": "ppo", "seed": s, "timesteps": t, "success_rate": min(1.0, t / 300 + 0.1 * s), "rms_error": 1 / t}
        for s in range(5)
        for t in (100, 200, 300)
    ]
    _write(d / "evals.csv", evals, ("algo", "seed", "timesteps", "success_rate", "rms_error"))
    return d


def _get(rows, algo, scenario, metric, estimator):
    (r,) = [
        r
        for r in rows
        if (r["algo"], r["scenario"], r["metric"], r["estimator"]) == (algo, scenario, metric, estimator)
    ]
    return r


def test_estimates_equal_the_values_computed_by_hand(hand_made):
    rows = aggregate_rows(read_runs_csv(hand_made / "runs.csv"))
    assert iqm(RMS) == 3.0
    cases = [
        ("rms_error", "iqm", 3.0, RMS),
        ("rms_error", "mean", 22.0, RMS),
        ("success_rate", "iqm", 2.5 / 3, SUCCESS),
        ("success_rate", "mean", 0.7, SUCCESS),
        ("violation_fraction", "mean", 0.2, [0.0, 0.4]),
    ]
    for metric, est, value, sample in cases:
        r = _get(rows, "ppo", "random", metric, est)
        assert r["value"] == pytest.approx(value, rel=1e-12) and r["n_runs"] == 5
        assert min(sample) <= r["ci_low"] <= r["value"] <= r["ci_high"] <= max(sample)
        assert r["ci_low"] < r["ci_high"]
    ref = _get(rows, "funnel-lin", "random", "rms_error", "iqm")
    assert (ref["value"], ref["ci_low"], ref["ci_high"], ref["n_runs"]) == (REF_RMS, REF_RMS, REF_RMS, 1)
    poi = _get(rows, "ppo", "random", "rms_error", "poi_over_funnel-lin")
    assert poi["value"] == pytest.approx(0.4) and 0.0 <= poi["ci_low"] <= 0.4 <= poi["ci_high"] <= 1.0
    tts = _get(rows, "ppo", "training", "time_to_success_s", "iqm")
    assert tts["value"] == pytest.approx(25.0) and tts["n_runs"] == 4 and 10 <= tts["ci_low"] <= 25 <= tts["ci_high"]
    assert _get(rows, "ppo", "training", "time_to_success_steps", "mean")["value"] == pytest.approx(2750.0)
    reached = _get(rows, "ppo", "training", "reached_success", "fraction")
    assert reached["value"] == pytest.approx(0.8) and reached["n_runs"] == 5
    assert _get(rows, "ppo", "training", "wall_time_s", "iqm")["value"] == pytest.approx(62.0)
    assert not [r for r in rows if r["algo"] == "funnel-lin" and r["scenario"] == "training"]
    assert [list(r) for r in rows] == [list(AGGREGATE_COLUMNS)] * len(rows)


def test_profiles_and_curves_by_hand(hand_made):
    with open(hand_made / "episodes.csv") as fh:
        prof = profile_rows(list(csv.DictReader(fh)), n_tau=5)
    ppo = [r for r in prof if r["algo"] == "ppo"]
    taus = [r["tau"] for r in ppo]
    assert taus[0] == pytest.approx(0.01) and taus[-1] == pytest.approx(1.0)  # the range of the finite RMS errors
    # ppo run s: episodes 0.01 (1+s), 0.1 (1+s) and one that left B early (never <= tau)
    for r in ppo:
        want = sum(v * (1 + s) <= r["tau"] for s in range(5) for v in (0.01, 0.1)) / 15
        assert r["value"] == pytest.approx(want) and r["ci_low"] <= r["value"] <= r["ci_high"] and r["n_runs"] == 5
    assert ppo[-1]["value"] == pytest.approx(10 / 15)
    with open(hand_made / "evals.csv") as fh:
        curves = sample_efficiency_rows(list(csv.DictReader(fh)))
    sr = [r for r in curves if r["metric"] == "success_rate"]
    assert [r["timesteps"] for r in sr] == [100, 200, 300]
    assert sr[0]["value"] == pytest.approx(iqm([1 / 3 + 0.1 * s for s in range(5)]))
    assert sr[-1]["value"] == 1.0 and sr[-1]["ci_low"] == sr[-1]["ci_high"] == 1.0


def test_aggregate_reproduces_itself_exactly_and_in_place(hand_made, tmp_path, cli):
    for out in ("a", "b"):
        rc, _, err = cli(["aggregate", "--runs-csv", str(hand_made / "runs.csv"), "--out", str(tmp_path / out)])
        assert rc == 0, err
    names = ("aggregate.csv", "profiles.csv", "sample_efficiency.csv", "runs.csv", "episodes.csv", "evals.csv")
    for name in names:
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes(), name
    assert {p.name for p in (tmp_path / "a").glob("*.png")} == {
        "intervals.png",
        "improvement.png",
        "profiles.png",
        "sample_efficiency.png",
    }
    rc, _, err = cli(["aggregate", "--runs-csv", str(tmp_path / "a" / "runs.csv"), "--out", str(tmp_path / "a")])
    assert rc == 0, err
    for name in names:
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes(), name


def test_bad_runs_csv_is_one_line(tmp_path, cli, user_error):
    rc, _, err = cli(["aggregate", "--runs-csv", str(tmp_path / "none.csv"), "--out", str(tmp_path / "o")])
    user_error(rc, err, "--runs-csv", "none.csv")
    (tmp_path / "r.csv").write_text("algo,seed\nppo,0\n")
    rc, _, err = cli(["aggregate", "--runs-csv", str(tmp_path / "r.csv"), "--out", str(tmp_path / "o")])
    user_error(rc, err, "--runs-csv", "not a runs.csv")
    rows = _runs_rows()
    rows[2]["rms_error"] = "lots"
    _write(tmp_path / "r.csv", rows, RUNS_COLUMNS)
    rc, _, err = cli(["aggregate", "--runs-csv", str(tmp_path / "r.csv"), "--out", str(tmp_path / "o")])
    user_error(rc, err, "--runs-csv", "line 4")
    assert not (tmp_path / "o").exists()


def test_compare_runs_of_a_tiny_sweep_then_aggregate_reproduces_it(tmp_path, make_tiny_hyperparams, cli, user_error):
    from funnel_arm.experiments.sweep import SweepSettings, sweep

    hp = make_tiny_hyperparams(tmp_path, "ppo")
    settings = SweepSettings(
        timesteps=128, eval_freq=64, checkpoint_freq=64, n_envs=2, hyperparams={"ppo": hp}, eval_episodes=2
    )
    _, results = sweep(tmp_path / "runs", "ppo,ppo+filter", "0-1", settings, workers=0, progress=None)
    assert all(r.ok for r in results), [r.error for r in results]
    common = ["--episodes-random", "3", "--episodes-mismatch", "2", "--horizon", "0.3", "--workers", "0"]
    rc, out, err = cli(["compare", "--runs", str(tmp_path / "runs"), "--out", str(tmp_path / "res"), *common])
    assert rc == 0, err
    res = tmp_path / "res"
    with open(res / "runs.csv") as fh:
        runs = list(csv.DictReader(fh))
    assert list(runs[0]) == list(RUNS_COLUMNS)
    assert {(r["algo"], r["seed"]) for r in runs} == {
        ("funnel-lin", ""),
        ("ppo", "0"),
        ("ppo", "1"),
        ("ppo+filter", "0"),
        ("ppo+filter", "1"),
    }
    assert [r["scenario"] for r in runs[:4]] == ["paper", "long", "random", "mismatch"]
    ppo0 = next(r for r in runs if r["algo"] == "ppo" and r["seed"] == "0" and r["scenario"] == "random")
    assert ppo0["episodes"] == "3" and int(ppo0["timesteps"]) >= 128 and ppo0["run"] == "ppo/seed-0"
    assert ppo0["train_episodes"] != "" and float(ppo0["wall_time_s"]) > 0
    filt = next(r for r in runs if r["algo"] == "ppo+filter" and r["scenario"] == "random")
    assert filt["intervention_fraction"] != ""  # evaluated behind its filter
    with open(res / "episodes.csv") as fh:
        assert len(list(csv.DictReader(fh))) == 5 * (1 + 1 + 3 + 2)
    with open(res / "evals.csv") as fh:
        assert {(r["algo"], r["seed"], r["timesteps"]) for r in csv.DictReader(fh)} >= {("ppo", "0", "64")}
    rc, _, err = cli(["aggregate", "--runs-csv", str(res / "runs.csv"), "--out", str(tmp_path / "again")])
    assert rc == 0, err
    for name in ("aggregate.csv", "profiles.csv", "sample_efficiency.csv"):
        assert (res / name).read_bytes() == (tmp_path / "again" / name).read_bytes(), name
    # a corrupt run: one line naming it, and the results written before are kept
    (tmp_path / "runs" / "ppo" / "seed-1" / "model.json").write_text("{")
    rc, _, err = cli(["compare", "--runs", str(tmp_path / "runs"), "--out", str(res), *common])
    user_error(rc, err, str(tmp_path / "runs" / "ppo" / "seed-1" / "model.json"), "corrupt")
    assert (res / "aggregate.csv").read_bytes() == (tmp_path / "again" / "aggregate.csv").read_bytes()
