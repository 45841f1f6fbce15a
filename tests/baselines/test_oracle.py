"""The oracle: its symbolic step is the env's, its torques replayed open loop give what it reported."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tests.conftest import require

require("opt")

from baselines.oracle import episode_data, solve_oracle  # noqa: E402
from baselines.symbolic import control_step, step_function, symbolic_substep  # noqa: E402
from funnel_env import kernels  # noqa: E402
from funnel_env.dynamics import dopri5_step, stage_times  # noqa: E402
from funnel_env.env import FunnelArmEnv  # noqa: E402
from funnel_env.metrics import EpisodeRecorder  # noqa: E402
from funnel_env.params import ArmParams  # noqa: E402


def test_symbolic_substep_equals_kernel_on_random_states():
    rng = np.random.default_rng(0)
    for _ in range(200):
        k, c, d = rng.uniform(0.5, 2.0, 3)
        x = rng.uniform(-1.0, 1.0, 4) * (0.8, 0.8, 3.0, 3.0)
        q = rng.uniform(-6.0, 6.0, 6)
        h = float(rng.uniform(1e-3, 0.05))
        ref = kernels.dopri5_substep(k, c, d, *x, *q, h)
        got = symbolic_substep(k, c, d, x, q, h)
        assert np.max(np.abs(np.array(got, dtype=float) - ref)) <= 1e-12


@pytest.mark.parametrize("substeps", [1, 3])
def test_step_function_equals_env_step(substeps):
    """The CasADi Function (SX) of a control period against funnel_env.dynamics.dopri5_step."""
    rng = np.random.default_rng(1)
    dt = 0.01 * substeps
    F = step_function(dt, substeps)
    p = ArmParams(m=1.1, c=0.9, d=0.3)
    dist = lambda t: 0.1 * math.sin(5 * t) + 0.2 * math.cos(8 * t)  # noqa: E731
    for _ in range(50):
        x = tuple(rng.uniform(-1.0, 1.0, 4) * (0.8, 0.8, 3.0, 3.0))
        u, t = float(rng.uniform(-5, 5)), float(rng.uniform(0, 3))
        ref = dopri5_step(p, x, u, dist, t, dt, substeps)
        dv = [dist(s) for s in stage_times(t, dt, substeps)]
        got = np.asarray(F(np.array(x), u, np.array(dv), [p.k, p.c, p.d])).ravel()
        assert np.max(np.abs(got - ref)) <= 1e-12
        assert np.max(np.abs(np.array(control_step(p.k, p.c, p.d, x, u, dv, dt, substeps)) - ref)) <= 1e-12


def _replay(scenario: str, seed: int, u: np.ndarray, options: dict | None = None) -> dict:
    env = FunnelArmEnv(scenario)
    env.reset(seed=seed, options=options)
    rec = EpisodeRecorder(env.dt, env.horizon)
    for uk in u:
        _, _, term, trunc, info = env.step(np.array([uk]))
        rec.add(info)
        if term or trunc:
            break
    return rec.summary()


_SOLVED: dict = {}


def _solved(scenario: str, seed: int):
    """The oracle of one episode, solved once per test session."""
    if (scenario, seed) not in _SOLVED:
        _SOLVED[scenario, seed] = solve_oracle(scenario, seed)
    return _SOLVED[scenario, seed]


@pytest.mark.slow
@pytest.mark.parametrize(("scenario", "seed"), [("paper", 0), ("random", 2_000_000), ("random", 2_000_007)])
def test_oracle_open_loop_replay(scenario, seed):
    res = _solved(scenario, seed)
    assert res.converged, res.status
    replay = _replay(scenario, seed, res.u)
    assert replay["success"] == res.metrics["success"]
    assert replay["success"]
    assert abs(replay["rms_error"] - res.metrics["rms_error"]) <= 1e-6 * res.metrics["rms_error"]
    assert abs(replay["max_funnel_ratio"] - res.metrics["max_funnel_ratio"]) <= 1e-6
    if scenario == "paper":
        assert res.metrics["rms_error"] <= 0.002


def test_episode_data_is_the_env_draw():
    env = FunnelArmEnv("random")
    data = episode_data(env, 2_000_003)
    obs, _ = env.reset(seed=2_000_003)
    assert data.y_ref[0] == obs[kernels.OBS_INDEX["y_ref"]]
    obs, *_ = env.step(np.array([0.0]))
    assert data.y_ref[1] == obs[kernels.OBS_INDEX["y_ref"]]
    assert data.width[1] == obs[kernels.OBS_INDEX["funnel_width"]]


@pytest.mark.slow
def test_oracle_rms_on_paper_is_below_every_policy():
    """The scripted policies (not the slow MPC) and the shipped agents, when stable-baselines3 is installed."""
    import importlib.util

    from baselines import POLICIES, SLOW_POLICIES
    from runner.agents import shipped_agents
    from runner.rollout import resolve_policy, run_episodes

    oracle = _solved("paper", 0).metrics["rms_error"]
    names = [n for n in POLICIES if n not in SLOW_POLICIES]
    if importlib.util.find_spec("stable_baselines3") is not None:
        names += [str(z) for z in shipped_agents()]
    assert len(names) >= 4
    for name in names:
        ep = run_episodes(resolve_policy(name), "paper", [0]).episodes[0]
        assert oracle < ep["rms_error"], name


def test_oracle_cli_writes_resumes_and_replays(tmp_path, capsys):
    from funnel_arm.cli import main
    from funnel_arm.experiments.oracle import read_oracle, torque_key

    argv = ["oracle", "--scenario", "random", "--horizon", "0.1", "--workers", "0", "--out", str(tmp_path)]
    assert main([*argv, "--episodes", "2"]) == 0
    first = read_oracle(tmp_path)
    assert [r["seed"] for r in first] == [2_000_000, 2_000_001] and all(r["converged"] for r in first)
    assert main([*argv, "--episodes", "3"]) == 0  # resumes: only the third seed is solved
    rows = read_oracle(tmp_path)
    assert [r["seed"] for r in rows] == [2_000_000, 2_000_001, 2_000_002]
    assert [r["solve_time"] for r in rows[:2]] == [r["solve_time"] for r in first]
    assert "3 episodes, 3 converged, 3 successful" in capsys.readouterr().out
    with np.load(tmp_path / "torques.npz") as z:
        u = z[torque_key("random", 2_000_002, 0.01, 0.1)]
    assert u.shape == (10,)
    env = FunnelArmEnv("random", horizon=0.1)
    env.reset(seed=2_000_002)
    rec = EpisodeRecorder(env.dt, env.horizon)
    for uk in u:
        rec.add(env.step(np.array([uk]))[-1])
    assert abs(rec.summary()["rms_error"] - rows[2]["rms_error"]) <= 1e-6 * rows[2]["rms_error"]


@pytest.mark.parametrize(
    ("extra", "flag"),
    [(["--scenario", "moon"], "--scenario"), (["--dt", "0.007"], "--dt"), (["--episodes", "0"], "--episodes")],
)
def test_oracle_cli_bad_input_is_one_line(tmp_path, capsys, extra, flag):
    from funnel_arm.cli import main

    try:
        code = main(["oracle", "--out", str(tmp_path / "o"), *extra])
    except SystemExit as exc:  # argparse's own errors
        code = exc.code
    assert code == 2
    err = capsys.readouterr().err.strip()
    assert flag in err and len(err.splitlines()) == 1
    assert not (tmp_path / "o").exists()


def test_rms_over_oracle_uses_the_common_seeds():
    from funnel_arm.experiments.oracle import rms_over_oracle

    oracle = {1: {"rms_error": 0.001}, 2: {"rms_error": 0.003}}
    assert rms_over_oracle({1: 0.01, 2: 0.03, 3: 5.0}, oracle) == pytest.approx(10.0)
    assert rms_over_oracle({3: 0.01}, oracle) is None


def test_oracle_keeps_the_corner_plant_that_controller_23_loses():
    """On the mismatch plant m, c, d = 1.2, 0.8, 0.8 x nominal (a corner of the published set), (23) leaves B;
    the oracle's torques, replayed open loop on the env's episode with that plant, keep every constraint."""
    from baselines.policies import FunnelLinPolicy
    from funnel_env.vector import FunnelArmVectorEnv

    f = (1.2, 0.8, 0.8)
    res = solve_oracle("mismatch", 5, plant_factors=f)
    assert res.converged and res.metrics["success"]
    replay = _replay("mismatch", 5, res.u, {"plant_factors": f})
    assert replay["success"] and abs(replay["rms_error"] - res.metrics["rms_error"]) <= 1e-6 * res.metrics["rms_error"]
    # (23) on the same episode (the vector env with the same reset option)
    venv = FunnelArmVectorEnv(1, scenario="mismatch")
    obs, _ = venv.reset(seed=[5], options={"plant_factors": f})
    pol = FunnelLinPolicy(venv.task)
    left = False
    for _ in range(round(venv.task.horizon / venv.task.dt)):
        obs, _, term, trunc, info = venv.step(pol.act(obs))
        left |= bool(info["beta_margin"][0] <= 0.0)
        if term[0] or trunc[0]:
            break
    assert left
