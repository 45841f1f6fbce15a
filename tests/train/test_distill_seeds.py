"""Several distillation seeds in the layout of a training sweep: ``funnel-arm distill --seeds`` writes
``OUT/seed-S/`` (each an ordinary, resumable distillation), ``compare --runs`` evaluates them as algo
``mpc-net`` and aggregates over the seeds, and bad seed lists get one line naming ``--seeds``."""

from __future__ import annotations

import csv
import json
import shlex
from pathlib import Path

import numpy as np
import pytest

casadi = pytest.importorskip("casadi")
torch = pytest.importorskip("torch")

TINY = [
    "--rounds",
    "1",
    "--episodes-per-round",
    "2",
    "--steps",
    "20",
    "--horizon",
    "0.3",
    "--hidden",
    "8",
    "--workers",
    "0",
]


def _main(argv: list[str]) -> int:
    from funnel_arm.cli import main

    return main(argv)


def _arrays(path: Path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def _same_net(a: Path, b: Path) -> bool:
    x, y = _arrays(a), _arrays(b)
    return x.keys() == y.keys() and all(np.array_equal(x[k], y[k]) for k in x)


@pytest.fixture(scope="module")
def two_seeds(tmp_path_factory) -> Path:
    """``runs/mpc-net/seed-{0,1}``: two tiny distillations by ``distill --seeds 0-1``."""
    runs = tmp_path_factory.mktemp("seeds") / "runs"
    assert _main(["distill", "--seeds", "0-1", "--out", str(runs / "mpc-net"), *TINY]) == 0
    return runs


@pytest.mark.slow
def test_each_seed_is_an_ordinary_distillation_in_seed_s(two_seeds, tmp_path):
    root = two_seeds / "mpc-net"
    assert sorted(p.name for p in root.iterdir() if not p.name.startswith(".")) == ["seed-0", "seed-1"]
    metas = {s: json.loads((root / f"seed-{s}/mpc_net.json").read_text()) for s in (0, 1)}
    assert [metas[s]["config"]["seed"] for s in (0, 1)] == [0, 1]
    assert not _same_net(root / "seed-0/mpc_net.npz", root / "seed-1/mpc_net.npz")  # the seeds differ
    # the command each records makes the same network alone (into another directory)
    argv = shlex.split(metas[1]["command"])[1:]
    out_at = argv.index("--out") + 1
    assert argv[out_at] == str(root / "seed-1") and argv[argv.index("--seed") + 1] == "1"
    argv[out_at] = str(tmp_path / "alone")
    assert _main([*argv, "--workers", "0"]) == 0
    assert _same_net(tmp_path / "alone/mpc_net.npz", root / "seed-1/mpc_net.npz")


@pytest.mark.slow
def test_a_rerun_skips_the_finished_seeds_and_makes_a_missing_one_again(two_seeds, tmp_path, cli, user_error):
    import shutil

    runs = tmp_path / "runs"
    shutil.copytree(two_seeds, runs)
    root = runs / "mpc-net"
    before = (root / "seed-1/mpc_net.npz").read_bytes()
    shutil.rmtree(root / "seed-1")
    stamp = {p: p.stat().st_mtime_ns for p in (root / "seed-0").rglob("*")}
    rc, out, err = cli(["distill", "--seeds", "0-1", "--out", str(root), *TINY])
    assert rc == 0 and "seed 0: finished" in out, err
    assert stamp == {p: p.stat().st_mtime_ns for p in (root / "seed-0").rglob("*")}  # seed 0 untouched
    assert (root / "seed-1/mpc_net.npz").read_bytes() == before  # seed 1 made again, the same network
    rc, _, err = cli(["distill", "--seeds", "0-1", "--out", str(root), *TINY, "--lr", "0.01"])
    user_error(rc, err, "--out", "seed-0 holds a distillation with other settings (lr)")


@pytest.mark.slow
def test_compare_runs_evaluates_each_seed_as_mpc_net_and_aggregates(two_seeds, tmp_path, cli):
    from runner.rollout import resolve_policy, run_episodes

    out = tmp_path / "R"
    rc, _, err = cli(
        [
            "compare",
            "--runs",
            str(two_seeds),
            "--out",
            str(out),
            "--scenarios",
            "paper",
            "random",
            "--episodes-random",
            "3",
            "--horizon",
            "0.5",
            "--no-plots",
            "--workers",
            "0",
        ]
    )
    assert rc == 0, err
    with open(out / "runs.csv") as fh:
        rows = list(csv.DictReader(fh))
    net = {(r["seed"], r["scenario"]): r for r in rows if r["algo"] == "mpc-net"}
    assert sorted(net) == [("0", "paper"), ("0", "random"), ("1", "paper"), ("1", "random")]
    assert net[("1", "random")]["run"] == "mpc-net/seed-1" and net[("1", "random")]["episodes"] == "3"
    meta = json.loads((two_seeds / "mpc-net/seed-1/mpc_net.json").read_text())
    assert float(net[("1", "random")]["wall_time_s"]) == round(meta["label_seconds"] + meta["fit_seconds"], 1)
    # the row is the network of that seed on the held-out seeds
    seeds = [2_000_000 + i for i in range(3)]
    alone = run_episodes(resolve_policy(str(two_seeds / "mpc-net/seed-1/mpc_net.json")), "random", seeds, horizon=0.5)
    assert float(net[("1", "random")]["rms_error"]) == pytest.approx(alone.summary()["rms_error"], rel=1e-12)
    with open(out / "aggregate.csv") as fh:
        agg = [r for r in csv.DictReader(fh) if r["algo"] == "mpc-net"]
    iqm = {r["scenario"]: r for r in agg if r["metric"] == "rms_error" and r["estimator"] == "iqm"}
    assert sorted(iqm) == ["paper", "random"] and iqm["random"]["n_runs"] == "2"
    both = [float(net[(s, "random")]["rms_error"]) for s in ("0", "1")]
    assert float(iqm["random"]["value"]) == pytest.approx(np.mean(both))  # IQM of 2 runs: their mean
    training = {r["metric"] for r in agg if r["scenario"] == "training"}
    assert training == {"wall_time_s"}  # no time to success: a distillation has no periodic evaluation


@pytest.mark.parametrize(
    ("seeds", "words"),
    [
        ("", "empty"),
        ("4-2", "reversed"),
        ("1000000", "not below 1000000"),
        ("0-1000", "at most 1000 seeds"),
        ("0,0", "twice"),
        ("a", "not a seed"),
    ],
)
def test_a_bad_seed_list_is_one_line_naming_seeds(cli, user_error, tmp_path, seeds, words):
    rc, _, err = cli(["distill", "--seeds", seeds, "--out", str(tmp_path / "runs/mpc-net"), *TINY])
    user_error(rc, err, "--seeds")
    assert words in err
    assert not (tmp_path / "runs").exists()


def test_seeds_and_seed_together_are_refused(cli, user_error, tmp_path):
    rc, _, err = cli(["distill", "--seeds", "0-1", "--seed", "3", "--out", str(tmp_path / "o"), *TINY])
    user_error(rc, err, "--seeds")
    assert "--seed" in err.replace("--seeds", "") and not (tmp_path / "o").exists()


def test_an_out_with_other_files_is_refused_before_any_seed(cli, user_error, tmp_path):
    root = tmp_path / "mpc-net"
    root.mkdir()
    (root / "notes.txt").write_text("mine")
    rc, _, err = cli(["distill", "--seeds", "0-1", "--out", str(root), *TINY])
    user_error(rc, err, "--out")
    assert "notes.txt" in err and [p.name for p in root.iterdir()] == ["notes.txt"]


def _fake_net_run(run_dir: Path, seed: int, finished: bool = True) -> None:
    run_dir.mkdir(parents=True)
    (run_dir / "distill.json").write_text(json.dumps({"seed": seed}))
    if finished:
        (run_dir / "mpc_net.json").write_text(
            json.dumps({"format": "mlp-policy/1", "name": "mpc-net", "config": {"seed": seed}})
        )
        (run_dir / "mpc_net.npz").write_bytes(b"")


def test_find_runs_takes_finished_distillations_and_refuses_the_others(tmp_path):
    from funnel_arm.experiments.sweep import find_runs

    runs = tmp_path / "runs"
    _fake_net_run(runs / "mpc-net/seed-0", 0)
    _fake_net_run(runs / "mpc-net/seed-2", 2)
    assert [(a, s) for a, s, _ in find_runs(runs)] == [("mpc-net", 0), ("mpc-net", 2)]
    _fake_net_run(runs / "mpc-net/seed-3", 3, finished=False)
    with pytest.raises(ValueError, match="seed-3 has no mpc_net.json .unfinished: continue it with funnel-arm distill"):
        find_runs(runs)
    (runs / "mpc-net/seed-3/distill.json").unlink()
    (runs / "mpc-net/seed-3").rmdir()
    _fake_net_run(runs / "mpc-net/seed-4", 5)  # seed 5's network in seed-4
    with pytest.raises(ValueError, match="foreign run .*seed 5; its directory says mpc-net, seed 4"):
        find_runs(runs)
