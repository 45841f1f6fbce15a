"""The nonlinear MPC: it tracks the paper episode, rejects bad arguments and never raises on a solver failure."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from tests.conftest import require

require("opt")

from baselines import POLICIES, SLOW_POLICIES, make_policy, mpc_rt  # noqa: E402
from baselines.mpc import FunnelMPCPolicy, MPCPolicy  # noqa: E402
from funnel_env.env import FunnelArmEnv  # noqa: E402
from funnel_env.extras import MissingExtraError  # noqa: E402
from funnel_env.metrics import EpisodeRecorder  # noqa: E402


@pytest.fixture(scope="module")
def task():
    return FunnelArmEnv("paper").task


def _episode(scenario: str, policy, seed: int = 0, horizon: float | None = None) -> dict:
    env = FunnelArmEnv(scenario, **({} if horizon is None else {"horizon": horizon}))
    obs, _ = env.reset(seed=seed)
    rec = EpisodeRecorder(env.dt, env.horizon)
    while True:
        obs, _, term, trunc, info = env.step(policy.act(obs))
        rec.add(info)
        if term or trunc:
            return rec.summary()


def test_registered_but_not_in_default_lists():
    assert POLICIES["mpc"] is MPCPolicy
    assert POLICIES["mpc-funnel"] is FunnelMPCPolicy
    assert {"mpc", "mpc-funnel"} <= SLOW_POLICIES


@pytest.mark.slow
def test_mpc_succeeds_on_paper(task):
    pi = make_policy("mpc", task)
    assert pi.solver_name == "rti" and (pi.n_pred, pi.interval) == (20, 0.02)
    s = _episode("paper", pi)
    assert s["success"]
    assert s["rms_error"] < 0.0016  # the oracle 0.0014, (23) 0.040 on this episode
    assert pi.fallbacks == 0 and pi.solves == 150  # every second 10 ms step


@pytest.mark.slow
def test_ipopt_mpc_succeeds_on_paper(task):
    pi = make_policy("mpc", task, solver="ipopt")
    s = _episode("paper", pi)
    assert s["success"] and s["rms_error"] < 0.0016
    assert pi.fallbacks == 0 and pi.solves == 300


@pytest.mark.slow
def test_funnel_mpc_succeeds_on_paper(task):
    pi = make_policy("mpc-funnel", task)
    s = _episode("paper", pi)
    assert s["success"]
    assert s["max_funnel_ratio"] < 0.5
    assert pi.fallbacks == 0


def _states(n_steps=(119, 200, 260)):
    """States of (23)'s closed loop on two random episodes (some with the torque not saturated)."""
    out = []
    for seed in (4, 5):
        env = FunnelArmEnv("random")
        obs, _ = env.reset(seed=seed)
        lin = make_policy("funnel-lin", env.task)
        for k in range(max(n_steps) + 1):
            if k in n_steps:
                out.append((env.task, obs.copy()))
            obs, *_ = env.step(lin.act(obs))
    return out


@pytest.mark.slow
def test_real_time_first_torque_equals_ipopt():
    """From a cold start the real-time solver iterates (at most 30 damped SQP iterations): its first torque is
    IPOPT's on the same grid (40 x 10 ms) to 2e-2 N m (0.4 % of u_max; the cost is flat along some torque
    sequences, where the damped iterations move slowly: on 5 of these 6 states the torques agree to 1e-5 N m,
    on one to 1e-2)."""
    diffs = []
    for task, obs in _states():
        u_ip = MPCPolicy(task, solver="ipopt").act(obs)[0]
        u_rt = MPCPolicy(task, interval=0.01).act(obs)[0]
        diffs.append(abs(u_ip - u_rt))
    assert max(diffs) < 2e-2, diffs
    assert sorted(diffs)[-2] < 1e-4, diffs


@pytest.mark.slow
def test_compiled_and_uncompiled_agree():
    env = FunnelArmEnv("random", horizon=0.3)
    obs, _ = env.reset(seed=7)
    a, b = MPCPolicy(env.task, horizon=0.3), MPCPolicy(env.task, horizon=0.3, compile=False)
    assert b.build == "uncompiled" and a.build in ("compiled", "cached")
    for _ in range(30):
        ua, ub = a.act(obs), b.act(obs)
        np.testing.assert_allclose(ua, ub, rtol=0, atol=1e-9)
        obs, *_ = env.step(ua)


def test_no_c_compiler_runs_uncompiled_and_warns_once(task, monkeypatch):
    monkeypatch.setattr(mpc_rt, "find_compiler", lambda: None)
    monkeypatch.setattr(mpc_rt, "_warned_no_compiler", False)
    with pytest.warns(RuntimeWarning, match="no C compiler") as caught:
        a = MPCPolicy(task, horizon=0.04)
        b = MPCPolicy(task, horizon=0.04)
    assert sum("no C compiler" in str(w.message) for w in caught) == 1
    assert a.build == b.build == "uncompiled"
    assert np.isfinite(a.act(FunnelArmEnv("paper").reset(seed=0)[0])).all()


def test_missing_compiler_named_by_cc(monkeypatch):
    monkeypatch.setenv("CC", "no-such-cc-here")
    assert mpc_rt.find_compiler() is None


_BUILD = """
from baselines.mpc import MPCPolicy
from funnel_env.env import FunnelArmEnv
env = FunnelArmEnv("paper")
pi = MPCPolicy(env.task, horizon=0.04)
print(pi.build, repr(float(pi.act(env.reset(seed=0)[0])[0])))
"""


@pytest.mark.slow
def test_a_damaged_cache_file_is_rebuilt(tmp_path):
    """Fresh processes (a process that has loaded the library must not see it change): compiled, cached, rebuilt."""
    import os
    import subprocess

    env = {**os.environ, "FUNNEL_ARM_CACHE_DIR": str(tmp_path)}

    def build() -> tuple[list[str], str]:
        p = subprocess.run([sys.executable, "-c", _BUILD], env=env, capture_output=True, text=True, check=True)
        return p.stdout.split(), p.stderr

    (how, u), _ = build()
    assert how == "compiled"
    assert build()[0] == ["cached", u]
    (lib,) = (tmp_path / "casadi").glob("*.so")
    lib.write_bytes(b"not a shared library")
    out, err = build()
    assert out == ["compiled", u]
    assert "damaged" in err and len(err.strip().splitlines()) == 1
    assert build()[0] == ["cached", u]


def test_prediction_grid_is_fixed_in_time():
    """With dt = 1 ms the real-time MPC still predicts 20 intervals of 20 ms (the same cost per solve), the
    funnel MPC 40 of 10 ms."""
    env = FunnelArmEnv("paper", dt=0.001)
    pi = MPCPolicy(env.task)
    assert (pi.n_pred, pi.interval) == (20, 0.02)
    assert (FunnelMPCPolicy(env.task).n_pred, FunnelMPCPolicy(env.task).interval) == (40, 0.01)
    obs, _ = env.reset(seed=0)
    for _ in range(3):
        obs, *_ = env.step(pi.act(obs))
    assert pi.fallbacks == 0
    assert MPCPolicy(env.task, solver="ipopt", horizon=0.01).n_pred == 10  # IPOPT predicts on dt


def test_at_a_shorter_control_period_it_solves_once_per_period():
    """At dt = 1 ms the MPC with a 10 ms interval solves every tenth step and applies its plan's torque in
    between; period=0 solves at every step."""
    env = FunnelArmEnv("random", dt=0.001)
    pi, every = MPCPolicy(env.task, interval=0.01), MPCPolicy(env.task, interval=0.01, period=0.0)
    obs, _ = env.reset(seed=2)
    held = []
    for _ in range(25):
        u = pi.act(obs)
        every.act(obs)
        held.append(pi.diagnostics["status"][0] == "held")
        obs, *_ = env.step(u)
    assert pi.solves == 3 and every.solves == 25  # steps 0, 10 and 20
    assert held == [k % 10 != 0 for k in range(25)]
    assert pi.fallbacks == every.fallbacks == 0


@pytest.mark.slow
def test_adaptive_estimate_moves_towards_the_true_plant():
    """On a mismatched plant the adaptive estimator's k, c, d end nearer the true ones than the nominal ones
    are, inside the published box, and the disturbance-only estimator tracks worse on the same episode."""
    from funnel_env.env import FunnelArmEnv as Env

    factors = (1.15, 0.85, 0.85)
    env = Env("mismatch")
    obs, _ = env.reset(seed=0, options={"plant_factors": factors})
    true, nominal = env.episode.plant, env.task.params
    pi = MPCPolicy(env.task)
    assert pi.estimator == "adaptive"
    while True:
        obs, _, term, trunc, _ = env.step(pi.act(obs))
        if term or trunc:
            break
    est = pi.diagnostics["plant"][0]
    truth, nom = np.array([true.k, true.c, true.d]), np.array([nominal.k, nominal.c, nominal.d])
    assert np.all(np.abs(est - truth) < 0.5 * np.abs(nom - truth)), (est, truth)
    un = env.task.uncertainty
    assert un.m[0] * nom[0] - 1e-12 <= est[0] <= un.m[1] * nom[0] + 1e-12

    def rms(policy):
        o, _ = env.reset(seed=0, options={"plant_factors": factors})
        rec = EpisodeRecorder(env.dt, env.horizon)
        while True:
            o, _, term, trunc, info = env.step(policy.act(o))
            rec.add(info)
            if term or trunc:
                return rec.summary()["rms_error"]

    assert rms(MPCPolicy(env.task)) < 0.7 * rms(MPCPolicy(env.task, estimator="disturbance"))


@pytest.mark.slow
def test_adaptive_estimate_survives_measurement_noise():
    """Under 0.01 rad (0.1 rad/s) of measurement noise the adaptive MPC keeps the funnel and B: its disturbance
    estimate is bounded (unbounded, it follows the noise and the episode is lost)."""
    from funnel_env.imperfections import Imperfections

    env = FunnelArmEnv("random", imperfections=Imperfections(obs_noise_std=(0.01, 0.01, 0.1, 0.1)))
    pi = MPCPolicy(env.task)
    obs, _ = env.reset(seed=2000001)
    while True:
        obs, _, term, trunc, info = env.step(pi.act(obs))
        if term or trunc:
            break
    assert trunc and not term
    assert np.all(np.abs(pi.diagnostics["d_hat"]) <= env.task.u_max)


@pytest.mark.slow
def test_mpc_short_run_tracks_and_is_batched(task):
    """Two sub-environments at once (batched predict) give the same torques as one at a time."""
    env = FunnelArmEnv("random", horizon=0.2)
    obs_a, _ = env.reset(seed=3)
    env_b = FunnelArmEnv("random", horizon=0.2)
    obs_b, _ = env_b.reset(seed=4)
    both = make_policy("mpc", env.task, horizon=0.2)
    one_a, one_b = make_policy("mpc", env.task, horizon=0.2), make_policy("mpc", env.task, horizon=0.2)
    for _ in range(5):
        acts, _ = both.predict(np.stack([obs_a, obs_b]))
        ua, ub = one_a.act(obs_a), one_b.act(obs_b)
        np.testing.assert_allclose(acts[:, 0], [ua[0], ub[0]], rtol=0, atol=1e-9)
        obs_a, *_ = env.step(ua)
        obs_b, *_ = env_b.step(ub)
    assert abs(obs_a[10]) < 0.05 and abs(obs_b[10]) < 0.05  # still near the reference
    assert both.diagnostics["fallback"].shape == (2,)


@pytest.mark.parametrize(
    ("kwargs", "names"),
    [
        ({"horizon": 0.0}, "horizon"),
        ({"horizon": -0.1}, "horizon"),
        ({"horizon": 0.015}, "horizon"),
        ({"w_track": 0.0}, "w_track"),
        ({"w_effort": -1.0}, "w_effort"),
        ({"w_terminal": -1e-3}, "w_terminal"),
        ({"penalty": float("nan")}, "penalty"),
        ({"funnel_margin": 1.0}, "funnel_margin"),
        ({"solver_options": {"no_such_option": 1}, "solver": "ipopt"}, "solver_options"),
        ({"solver_options": {"tol": -1.0}, "solver": "ipopt"}, "solver_options"),
        ({"solver_options": {"no_such_option": 1}}, "solver_options"),
        ({"solver_options": "abc"}, "solver_options"),
        ({"solver": "fatrop"}, "solver"),
        ({"solver": None}, "solver"),
        ({"horizon": 50.0}, "horizon"),
        ({"horizon": 3.5, "solver": "ipopt"}, "horizon"),
        ({"interval": 0.5}, "interval"),
        ({"interval": 0.02, "solver": "ipopt"}, "interval"),
        ({"iterations": 0}, "iterations"),
        ({"damping": -1.0}, "damping"),
        ({"period": -0.01}, "period"),
        ({"period": "fast"}, "period"),
        ({"period": 0.01, "solver": "ipopt"}, "period"),
        ({"estimator": "kalman"}, "estimator"),
        ({"estimator": "adaptive", "solver": "ipopt"}, "estimator"),
    ],
)
def test_bad_arguments_name_the_parameter(task, kwargs, names):
    with pytest.raises(ValueError, match=names) as err:
        MPCPolicy(task, **kwargs)
    assert "\n" not in str(err.value)


def test_funnel_mpc_has_only_the_real_time_solver(task):
    with pytest.raises(ValueError, match="solver"):
        FunnelMPCPolicy(task, solver="ipopt")


def test_real_time_solver_failure_falls_back_and_is_counted(task):
    """HPIPM with an iteration limit of 0 fails every QP: the policy falls back, counts it and never raises."""
    pi = MPCPolicy(task, horizon=0.05, interval=0.01, solver_options={"iter_max": 0})
    s = _episode("paper", pi, horizon=0.05)
    assert s["steps"] == 5
    assert pi.fallbacks == pi.solves == 5
    assert pi.diagnostics["fallback"].all()


def test_solver_failure_falls_back_and_is_counted(task):
    """An iteration limit of 0 makes every solve fail: the policy falls back, counts it and never raises."""
    pi = MPCPolicy(task, horizon=0.05, solver="ipopt", solver_options={"max_iter": 0})
    s = _episode("paper", pi, horizon=0.05)
    assert s["steps"] == 5
    assert pi.fallbacks == pi.solves == 5
    assert pi.diagnostics["fallback"].all()
    assert "Maximum_Iterations" in str(pi.diagnostics["status"][0])


def test_missing_casadi_names_the_extra(task, monkeypatch):
    monkeypatch.setitem(sys.modules, "casadi", None)
    with pytest.raises(MissingExtraError, match=r"opt"):
        MPCPolicy(task)


def test_keep_interrupts_raises_a_ctrl_c_that_the_block_swallowed(ctrl_c_raises):
    import os
    import signal

    from baselines.symbolic import keep_interrupts

    def swallowing_solver() -> str:  # what CasADi does with a Ctrl-C during IPOPT's iterations
        try:
            os.kill(os.getpid(), signal.SIGINT)
        except KeyboardInterrupt:
            return "logged as a warning"
        return "no signal"

    assert swallowing_solver() == "logged as a warning"  # Python's own handler raised, the block caught it
    with pytest.raises(KeyboardInterrupt):
        with keep_interrupts():
            swallowing_solver()
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # the handler is restored
    with keep_interrupts():  # no signal: nothing raised
        pass
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # ignored (a background job): the block changes nothing
    with keep_interrupts():
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN


@pytest.mark.slow
def test_ctrl_c_during_an_mpc_solve_stops_the_episode(ctrl_c_raises):
    """A SIGINT while IPOPT runs ends ``predict`` with KeyboardInterrupt (CasADi alone would log it and go on)."""
    import os
    import signal
    import threading

    env = FunnelArmEnv("random", dt=0.001)  # IPOPT on 400 intervals: solves of a few tenths of a second
    pi = make_policy("mpc", env.task, solver="ipopt")
    obs, _ = env.reset(seed=2_000_000)
    batch = np.repeat(obs[None], 4, axis=0)
    pi.predict(batch)  # the first (cold) solves
    timer = threading.Timer(0.05, os.kill, args=(os.getpid(), signal.SIGINT))
    timer.start()
    try:
        with pytest.raises(KeyboardInterrupt):
            pi.predict(batch)
    finally:
        timer.cancel()


@pytest.mark.slow
@pytest.mark.parametrize(
    ("policy", "scenario", "seed"),
    [("mpc", "paper", 2_000_000), ("mpc", "random", 2_000_001), ("mpc-funnel", "paper", 2_000_000)],
)
def test_shipped_rows_match_a_live_run(policy, scenario, seed):
    """The shipped rows of docs/results/mpc are what the policy does today (metrics to 1e-6 relative)."""
    from funnel_arm.experiments.oracle import MPC_DIR, policy_episode, read_episodes

    (row,) = [r for r in read_episodes(MPC_DIR) if (r["policy"], r["scenario"], r["seed"]) == (policy, scenario, seed)]
    live = policy_episode(policy, scenario, seed, 0.01, None)
    for key in ("rms_error", "max_abs_error", "max_funnel_ratio", "min_beta_margin", "effort"):
        assert live[key] == pytest.approx(row[key], rel=1e-6, abs=1e-12), key
    assert (live["success"], live["steps"], live["fallbacks"]) == (row["success"], row["steps"], row["fallbacks"])
