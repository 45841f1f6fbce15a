"""The nonlinear MPC: it tracks the paper episode, rejects bad arguments and never raises on a solver failure."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from tests.conftest import require

require("opt")

from baselines import POLICIES, SLOW_POLICIES, make_policy  # noqa: E402
from baselines.mpc import MPCPolicy  # noqa: E402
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
    assert "mpc" in SLOW_POLICIES


@pytest.mark.slow
def test_mpc_succeeds_on_paper(task):
    pi = make_policy("mpc", task)
    s = _episode("paper", pi)
    assert s["success"]
    assert s["rms_error"] < 0.01  # (23) has 0.040 on this episode
    assert pi.fallbacks == 0 and pi.solves == 300


@pytest.mark.slow
def test_mpc_short_run_tracks_and_is_batched(task):
    """Two sub-environments at once (batched predict) give the same torques as one at a time."""
    env = FunnelArmEnv("random", horizon=0.1)
    obs_a, _ = env.reset(seed=3)
    env_b = FunnelArmEnv("random", horizon=0.1)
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
        ({"solver_options": {"no_such_option": 1}}, "solver_options"),
        ({"solver_options": {"tol": -1.0}}, "solver_options"),
    ],
)
def test_bad_arguments_name_the_parameter(task, kwargs, names):
    with pytest.raises(ValueError, match=names) as err:
        MPCPolicy(task, **kwargs)
    assert "\n" not in str(err.value)


def test_solver_failure_falls_back_and_is_counted(task):
    """An iteration limit of 0 makes every solve fail: the policy falls back, counts it and never raises."""
    pi = MPCPolicy(task, horizon=0.05, solver_options={"max_iter": 0})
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

    env = FunnelArmEnv("random", dt=0.001)  # 400 shooting intervals: solves of a few tenths of a second
    pi = make_policy("mpc", env.task)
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
