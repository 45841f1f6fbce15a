"""The network distilled from the MPC: DAgger's dataset, resuming, the pickle-free network files, the
policy by name, and distill's bad flags."""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import numpy as np
import pytest

from runner.agents import AGENTS_DIR
from runner.netpolicy import MLP, N_FEATURES, load_net, save_net, shipped_nets

casadi = pytest.importorskip("casadi")
torch = pytest.importorskip("torch")

TINY = {"rounds": 2, "episodes": 1, "steps": 5, "hidden": (8,), "batch": 16, "seed": 3, "scenario": "paper"}


def _net(seed: int = 0, hidden: tuple[int, ...] = (16, 16)) -> MLP:
    rng = np.random.default_rng(seed)
    sizes = [N_FEATURES, *hidden, 1]
    ws = [rng.normal(size=(a, b)) / np.sqrt(a) for a, b in zip(sizes[:-1], sizes[1:], strict=True)]
    bs = [rng.normal(size=b) * 0.1 for b in sizes[1:]]
    return MLP(ws, bs, rng.normal(size=N_FEATURES), rng.uniform(0.5, 2.0, N_FEATURES))


def _arrays(path: Path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


# -- the network ---------------------------------------------------------------------------------------
def test_a_row_is_the_same_alone_and_anywhere_in_a_batch():
    net = _net()
    x = np.random.default_rng(1).normal(size=(300, N_FEATURES))
    full = net.infer(x)
    for i in (0, 1, 17, 298, 299):
        assert net.infer(x[i : i + 1])[0] == full[i]
    assert np.array_equal(net.infer(x[::-1])[::-1], full)


def test_the_files_load_without_pickle_and_give_the_same_outputs(tmp_path):
    net = _net()
    save_net(tmp_path / "n", net, {"name": "n", "command": "test"})
    with zipfile.ZipFile(tmp_path / "n.npz") as z:  # plain arrays only, no pickled objects
        assert all(name.endswith(".npy") for name in z.namelist())
    assert all(a.dtype != object for a in _arrays(tmp_path / "n.npz").values())
    back, meta = load_net(tmp_path / "n")
    x = np.random.default_rng(2).normal(size=(5, N_FEATURES))
    assert np.array_equal(back(x), net(x)) and np.array_equal(back.infer(x), net.infer(x))
    assert meta["hidden"] == [16, 16] and meta["inputs"] == N_FEATURES and meta["command"] == "test"


def test_the_policy_acts_as_the_network_on_its_features_alone_and_in_a_batch():
    import gymnasium as gym

    import funnel_env  # noqa: F401
    from runner.netpolicy import NetPolicy, features

    env = gym.make("FunnelArm-v0", scenario="random")
    task = env.unwrapped.task
    net = _net(4)
    alone, batch = NetPolicy(task, net), NetPolicy(task, net)
    obs, _ = env.reset(seed=11)
    x_prev, u_prev = obs[1:5].astype(float), 0.0
    others = np.random.default_rng(5).normal(size=(9, 17)) * 0.1
    others[:, 0] = 0.0
    for _ in range(40):
        a = alone.act(obs)
        b = batch.act(np.vstack([others, obs]))  # the episode is row 9 of 10
        row = features(obs[None], x_prev[None], np.array([u_prev]), task.u_max, task.scenario.reference.tf)
        u = float(np.clip(float(net.infer(row)[0]) * task.u_max, -task.u_max, task.u_max))
        assert a.shape == (1,) and b.shape == (10, 1)
        assert a[0] == task.torque_to_action(np.array([u]))[0] == b[9, 0]
        others[:, 0] += task.dt
        x_prev, u_prev = obs[1:5].astype(float), u
        obs, _, term, trunc, _ = env.step(a)
        if term or trunc:
            break
    with pytest.raises(ValueError, match="finite"):
        alone.act(np.full(17, np.nan))


# -- DAgger ----------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_round_two_is_labelled_on_the_learners_own_states(tmp_path):
    from train.distill import DistillConfig, dagger, load_rounds, run_episode

    config = DistillConfig(**TINY)
    dagger(config, tmp_path / "run")
    (d0, _, i0), (d1, _, i1) = load_rounds(tmp_path / "run")
    assert not d0["learner"].any()  # round 0: the MPC alone
    assert d1["learner"].any() and not d1["learner"].all()  # beta 0.5: both act
    assert i1["labels_total"] == len(d0["y"]) + len(d1["y"])  # the dataset is aggregated
    # the same seed and mixing with the MPC alone visits other states: round 2's come from the learner
    expert_only = run_episode(None, int(d1["seed"][0]), 1.0, 0, "paper")
    k = int(np.argmax(d1["learner"]))  # the first step that applied the learner's torque
    n = min(len(expert_only["y"]), len(d1["y"]))
    assert np.array_equal(expert_only["X"][: k + 1], d1["X"][: k + 1])
    assert not np.allclose(expert_only["X"][k + 1 : n], d1["X"][k + 1 : n])


@pytest.mark.slow
def test_a_resumed_distillation_gives_the_same_network(tmp_path):
    from train.distill import DistillConfig, dagger, run_episode

    config = DistillConfig(**TINY)
    dagger(config, tmp_path / "whole")
    calls = []

    def dies_in_round_two(fn, kwargs_list):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return [fn(**kw) for kw in kwargs_list]

    with pytest.raises(KeyboardInterrupt):
        dagger(config, tmp_path / "resumed", dies_in_round_two)
    assert (tmp_path / "resumed/rounds/round-00.npz").is_file()
    assert not (tmp_path / "resumed/rounds/round-01.npz").exists()
    dagger(config, tmp_path / "resumed")
    a, b = _arrays(tmp_path / "whole/mpc_net.npz"), _arrays(tmp_path / "resumed/mpc_net.npz")
    assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)
    assert run_episode is not None
    with pytest.raises(ValueError, match="other settings"):
        dagger(DistillConfig(**{**TINY, "steps": 6}), tmp_path / "resumed")


def test_a_directory_of_something_else_is_refused(tmp_path):
    from train.distill import DistillConfig, dagger

    (tmp_path / "other").mkdir()
    (tmp_path / "other/keep.txt").write_text("mine")
    with pytest.raises(ValueError, match="^out: .* not a distillation"):
        dagger(DistillConfig(**TINY), tmp_path / "other")
    assert [p.name for p in (tmp_path / "other").iterdir()] == ["keep.txt"]


@pytest.mark.parametrize(
    ("argv", "flag"),
    [
        (["--rounds", "0"], "--rounds"),
        (["--episodes-per-round", "0"], "--episodes-per-round"),
        (["--steps", "-3"], "--steps"),
        (["--scenario", "nowhere"], "--scenario"),
        (["--seed", "1000000"], "--seed"),
        (["--horizon", "0.015"], "--horizon"),
    ],
)
def test_bad_flags_get_one_line(cli, user_error, tmp_path, argv, flag):
    rc, _, err = cli(["distill", "--out", str(tmp_path / "o"), *argv])
    user_error(rc, err, flag)
    assert not (tmp_path / "o").exists()


def test_an_out_that_holds_something_else_gets_one_line(cli, user_error, tmp_path):
    (tmp_path / "f").write_text("x")
    rc, _, err = cli(["distill", "--out", str(tmp_path / "f")])
    user_error(rc, err, "--out")
    assert (tmp_path / "f").read_text() == "x"


# -- the shipped network -------------------------------------------------------------------------------
needs_shipped = pytest.mark.skipif("mpc-net" not in shipped_nets(AGENTS_DIR), reason="no shipped mpc-net")


@needs_shipped
def test_mpc_net_loads_by_name_and_succeeds_on_paper():
    from runner.rollout import policy_reference, resolve_policy, run_episodes

    assert policy_reference("mpc-net") == ("mpc-net", "mpc-net")
    batch = run_episodes(resolve_policy("mpc-net"), "paper", [0])
    assert batch.episodes[0]["success"], batch.episodes[0]
    meta = json.loads((shipped_nets(AGENTS_DIR)["mpc-net"].with_suffix(".json")).read_text())
    assert meta["command"].startswith("funnel-arm distill") and meta["labels"] > 0
