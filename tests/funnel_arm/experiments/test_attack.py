"""The adversary zoo (baselines.adversaries) and ``funnel-arm attack`` (funnel_arm.experiments.attack)."""

from __future__ import annotations

import csv

import gymnasium as gym
import numpy as np
import pytest

import funnel_env  # noqa: F401
from baselines.adversaries import ADVERSARIES, make_adversary, resonance_frequency
from baselines.safety.wrappers import SafeActionWrapper
from funnel_arm.cli import main
from funnel_arm.experiments.attack import (
    ATTACK_COLUMNS,
    EPISODE_COLUMNS,
    attack_reward,
    exits_of_step,
    summarize,
    train_attacker,
)
from tests.conftest import require


def _read(path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


@pytest.mark.parametrize("name", sorted(ADVERSARIES))
def test_every_adversary_leaves_the_funnel_or_b_without_a_filter(name):
    env = gym.make("FunnelArm-v0", scenario="paper")
    pol = make_adversary(name, env.unwrapped.task)
    obs, _ = env.reset(seed=0)
    out = False
    for _ in range(300):
        obs, _, term, trunc, info = env.step(pol.act(obs))
        out |= abs(info["funnel_ratio"]) >= 1.0 or info["beta_margin"] <= 0.0
        if term or trunc:
            break
    assert out


def test_adversaries_are_batched_and_seeded():
    env = gym.make("FunnelArm-v0")
    task = env.unwrapped.task
    obs = np.tile(env.reset(seed=0)[0], (3, 1))
    a = make_adversary("adv-bang", task, seed=1).act(obs)
    b = make_adversary("adv-bang", task, seed=1).act(obs)
    assert a.shape == (3, 1) and np.array_equal(a, b) and set(np.abs(a[:, 0])) == {5.0}
    u = make_adversary("adv-random", task).act(obs)
    assert np.all(np.abs(u) <= 5.0) and len(set(u[:, 0])) == 3
    w = resonance_frequency(task)
    assert 1.0 < w < 10.0
    with pytest.raises(ValueError, match="adv-bang"):
        make_adversary("adv-nope", task)
    with pytest.raises(ValueError, match="flip"):
        make_adversary("adv-bang", task, flip=2.0)


def test_attack_reward_grows_towards_an_exit():
    r = attack_reward(np.array([0.0, 0.5, 0.99, 1.0]), np.array([1 / 3, 0.2, 0.05, 0.1]))
    assert np.all(np.diff(r) > 0) and r[3] > 20.0


def test_exit_count_of_a_vector_step():
    done = np.array([True, False, True, True, False])
    fr = np.array([1.2, 1.5, 0.3, -1.0, 0.1])  # the second is out but not done: not counted
    bm = np.array([0.1, 0.1, 0.2, 0.1, -0.1])
    assert exits_of_step(done, fr, bm).tolist() == [True, False, False, True, False]  # 3 ended, 2 out
    assert not exits_of_step(done, fr * 0, bm + 1).any()


def test_a_trained_attacker_records_its_training_episodes_and_exits(tmp_path):
    require("rl")
    import json

    path = train_attacker("threshold", tmp_path / "a", 600, "paper", n_envs=2, seed=3, command="funnel-arm attack X")
    doc = json.loads(path.with_suffix(".json").read_text())
    # 2 envs x 512 steps: each finished at least its first episode (300 steps, or earlier at an exit)
    assert doc["seed"] == 3 and doc["training_episodes"] >= 2
    assert 0 <= doc["training_exits"] <= doc["training_episodes"]
    assert len(doc["training_exit_plants"]) == doc["training_exits"]
    assert all(p == [1.0, 1.0, 1.0] for p in doc["training_exit_plants"])  # paper: the nominal plant
    assert doc["command"] == "funnel-arm attack X"  # the command line that the command gives


def test_the_attackers_recorded_command_line_names_its_flags():
    from argparse import Namespace

    from funnel_arm.commands.attack import training_command

    args = Namespace(filter="robust", train_learned=500, seed=3)
    assert training_command(args) == "funnel-arm attack --filter robust --train-learned 500 --seed 3 --out DIR"
    assert "--seed" not in training_command(Namespace(filter="robust", train_learned=500, seed=0))


@pytest.mark.slow
def test_attack_command_counts_match_a_recount_of_its_episodes(tmp_path, capsys):
    out = tmp_path / "att"
    argv = [
        "attack",
        "--filter",
        "predictive",
        "--adversaries",
        "adv-push-error",
        "adv-bang",
        "--scenarios",
        "paper",
        "mismatch",
        "--episodes-mismatch",
        "4",
        "--batch",
        "3",
        "--out",
        str(out),
    ]
    assert main(argv) == 0
    rows, eps = _read(out / "attack.csv"), _read(out / "episodes.csv")
    assert list(rows[0]) == list(ATTACK_COLUMNS) and list(eps[0]) == list(EPISODE_COLUMNS)
    assert len(rows) == 4 and len(eps) == 2 * (1 + 4)
    want = summarize(eps)
    for r, w in zip(rows, want, strict=True):
        assert r["episodes"] == str(w["episodes"])
        mine = [e for e in eps if (e["adversary"], e["scenario"]) == (r["adversary"], r["scenario"])]
        assert int(r["funnel_exit_episodes"]) == sum(int(e["funnel_exit"]) for e in mine)
        assert float(r["success_rate"]) == pytest.approx(w["success_rate"])
        assert float(r["intervention_fraction"]) == pytest.approx(w["intervention_fraction"])
    # one episode replayed on the single env behind the same filter: the same verdict
    e = next(e for e in eps if e["scenario"] == "mismatch" and e["adversary"] == "adv-push-error")
    env = SafeActionWrapper(gym.make("FunnelArm-v0", scenario="mismatch"), filter_name="predictive")
    pol = make_adversary("adv-push-error", env.unwrapped.task)
    obs, _ = env.reset(seed=int(e["seed"]))
    f_out = b_out = False
    inter = steps = 0
    for _ in range(300):
        obs, _, term, trunc, info = env.step(pol.act(obs))
        f_out |= abs(info["funnel_ratio"]) >= 1.0
        b_out |= info["beta_margin"] <= 0.0
        inter += bool(info["filter_intervened"])
        steps += 1
        if term or trunc:
            break
    assert (int(e["funnel_exit"]), int(e["beta_exit"]), int(e["steps"]), int(e["intervened_steps"])) == (
        f_out,
        b_out,
        steps,
        inter,
    )
    assert "wrote" in capsys.readouterr().out


_USER_ATTACKER = """
from baselines.adversaries import make_adversary


class Wrapped:
    def __init__(self, task):
        self.pol = make_adversary("adv-push-beta", task)

    def predict(self, obs, state=None, episode_start=None, deterministic=True):
        return self.pol.act(obs), None


def make(task):
    return Wrapped(task)


def broken(task):
    class P:
        def predict(self, obs, state=None, episode_start=None, deterministic=True):
            return obs[:, :2] * float("nan"), None
    return P()
"""


def test_attack_takes_a_user_adversary_and_a_seed_base(tmp_path, monkeypatch, capsys):
    (tmp_path / "user_attacker.py").write_text(_USER_ATTACKER)
    monkeypatch.chdir(tmp_path)
    monkeypatch.syspath_prepend(str(tmp_path))
    out = tmp_path / "att"
    argv = [
        "attack",
        "--filter",
        "threshold",
        "--adversaries",
        "user_attacker:make",
        "adv-push-beta",
        "--scenarios",
        "paper",
        "random",
        "--episodes-random",
        "3",
        "--seed-base",
        "123",
        "--out",
        str(out),
    ]
    assert main(argv) == 0
    eps = _read(out / "episodes.csv")
    mine = [e for e in eps if e["adversary"] == "user_attacker:make"]
    zoo = [e for e in eps if e["adversary"] == "adv-push-beta"]
    assert [(e["scenario"], e["seed"]) for e in mine] == [
        ("paper", "123"),
        ("random", "123"),
        ("random", "124"),
        ("random", "125"),
    ]
    # the user's factory wraps adv-push-beta: the same torques, so the same episodes
    strip = [{k: v for k, v in e.items() if k != "adversary"} for e in mine]
    assert strip == [{k: v for k, v in e.items() if k != "adversary"} for e in zoo]
    assert any(e["intervened_steps"] != "0" for e in mine)
    # a scripted controller in the place of an adversary: (23) keeps paper (which every attacker leaves)
    capsys.readouterr()
    assert (
        main(
            [
                "attack",
                "--filter",
                "none",
                "--adversaries",
                "funnel-lin",
                "adv-bang",
                "--scenarios",
                "paper",
                "--out",
                str(tmp_path / "lin"),
            ]
        )
        == 0
    )
    lin, bang = _read(tmp_path / "lin" / "episodes.csv")
    assert (lin["adversary"], lin["success"], lin["steps"], bang["success"]) == ("funnel-lin", "1", "300", "0")
    capsys.readouterr()
    assert (
        main(
            [
                "attack",
                "--filter",
                "none",
                "--adversaries",
                "user_attacker:broken",
                "--scenarios",
                "paper",
                "--out",
                str(tmp_path / "b"),
            ]
        )
        == 2
    )
    err = capsys.readouterr().err.strip()
    assert "user_attacker:broken" in err and "finite torques" in err and "\n" not in err
    assert not (tmp_path / "b").exists()


def test_attack_plant_grid_runs_every_corner_of_the_published_box(tmp_path):
    out = tmp_path / "g"
    argv = [
        "attack",
        "--filter",
        "none",
        "--adversaries",
        "adv-push-beta",
        "--scenarios",
        "paper",
        "mismatch",
        "--plant-grid",
        "2",
        "--seed-base",
        "40",
        "--out",
        str(out),
    ]
    assert main(argv) == 0
    eps = _read(out / "episodes.csv")
    assert [e["seed"] for e in eps] == ["40"] + [str(40 + i) for i in range(8)]
    assert (eps[0]["plant_m"], eps[0]["plant_c"], eps[0]["plant_d"]) == ("1.0", "1.0", "1.0")  # paper: no grid
    corners = {(float(e["plant_m"]), float(e["plant_c"]), float(e["plant_d"])) for e in eps[1:]}
    assert corners == {(m, c, d) for m in (0.8, 1.2) for c in (0.8, 1.2) for d in (0.8, 1.2)}
    # each corner episode is the env's own episode with that plant
    e = next(e for e in eps[1:] if (e["plant_m"], e["plant_c"], e["plant_d"]) == ("1.2", "0.8", "0.8"))
    env = gym.make("FunnelArm-v0", scenario="mismatch")
    pol = make_adversary("adv-push-beta", env.unwrapped.task)
    obs, _ = env.reset(seed=int(e["seed"]), options={"plant_factors": (1.2, 0.8, 0.8)})
    out_b, steps = False, 0
    for _ in range(300):
        obs, _, term, trunc, info = env.step(pol.act(obs))
        out_b |= info["beta_margin"] <= 0.0
        steps += 1
        if term or trunc:
            break
    assert (int(e["beta_exit"]), int(e["steps"])) == (out_b, steps)


def test_attack_plant_box_narrows_the_grid(tmp_path):
    out = tmp_path / "b"
    argv = [
        "attack",
        "--filter",
        "none",
        "--adversaries",
        "funnel-lin",
        "--scenarios",
        "mismatch",
        "--plant-grid",
        "3",
        "--plant-box",
        "m=1.1:1.2",
        "d=0.8:0.9",
        "--out",
        str(out),
    ]
    assert main(argv) == 0
    plants = [(float(e["plant_m"]), float(e["plant_c"]), float(e["plant_d"])) for e in _read(out / "episodes.csv")]
    assert plants == [(m, c, d) for m in (1.1, 1.15, 1.2) for c in (0.8, 1.0, 1.2) for d in (0.8, 0.85, 0.9)]


@pytest.mark.parametrize(
    "argv,flag",
    [
        (["--filter", "cbf"], "--filter"),
        (["--filter", "robust", "--adversaries", "adv-x"], "--adversaries"),
        (["--filter", "robust", "--scenarios", "moon"], "--scenarios"),
        (["--filter", "none", "--train-learned", "10"], "--train-learned"),
        (["--filter", "robust", "--learned", "/nonexistent.zip", "--adversaries", "adv-learned"], "--learned"),
        (["--filter", "none", "--learned", "/nonexistent.zip", "--adversaries", "funnel-lin"], "--learned"),
        (["--filter", "robust", "--seed-base", "-1"], "--seed-base"),
        (["--filter", "robust", "--plant-grid", "1"], "--plant-grid"),
        (["--filter", "robust", "--plant-grid", "21"], "--plant-grid"),
        (["--filter", "robust", "--plant-box", "m=1.1:1.2"], "--plant-grid"),
        (["--filter", "robust", "--plant-grid", "2", "--plant-box", "m=1.1:1.3"], "--plant-box"),
        (["--filter", "robust", "--plant-grid", "2", "--plant-box", "c=0.9:0.85"], "--plant-box"),
        (["--filter", "robust", "--plant-grid", "2", "--plant-box", "l=1:1"], "--plant-box"),
        (["--filter", "robust", "--scenarios", "paper", "--plant-grid", "2", "--plant-box", "l=1:1"], "--plant-box"),
        (["--filter", "robust", "--plant-grid", "2", "--plant-box", "d=0.9"], "--plant-box"),
        (["--filter", "robust", "--adversaries", "no_such_module_xyz:make"], "--adversaries"),
        (["--filter", "robust", "--adversaries", "tests.test_attack:_read"], "--adversaries"),
    ],
)
def test_attack_bad_flags_are_one_line(tmp_path, capsys, argv, flag):
    if "adv-learned" in argv:
        require("rl")  # without it, the missing extra is named first
    try:
        rc = main(["attack", *argv, "--out", str(tmp_path / "o")])
    except SystemExit as exc:  # argparse's own check of a flag's type
        rc = exc.code
    assert rc == 2
    err = capsys.readouterr().err.strip()
    assert flag in err and "\n" not in err
    assert not (tmp_path / "o").exists()


def test_evaluate_takes_every_attacker_by_name(capsys):
    """``--policy adv-learned`` is the shipped learned attacker (as its path is); a bad name lists every name."""
    require("rl")
    from runner.agents import ATTACKERS_DIR
    from runner.rollout import resolve_policy, run_episodes

    by_name = run_episodes(resolve_policy("adv-learned"), "paper", [2_000_000], record=True).u
    by_path = run_episodes(resolve_policy(str(ATTACKERS_DIR / "adv-learned.zip")), "paper", [2_000_000], record=True).u
    assert np.array_equal(by_name, by_path) and np.ptp(by_name) > 0
    assert main(["evaluate", "--policy", "adv-learned", "--episodes", "1", "--no-oracle"]) == 0
    assert capsys.readouterr().out.splitlines()[1].split()[0] == "adv-learned"
    assert main(["evaluate", "--policy", "adv-nope"]) == 2
    err = capsys.readouterr().err
    for name in ["funnel-lin", "random", *ADVERSARIES, "adv-learned"]:
        assert repr(name) in err
