"""Tests of the scripted policies (baselines/): laws, observer discretisation, interface, batching, SB3."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import funnel_env  # noqa: F401
from baselines import POLICIES, FunnelHGPolicy, FunnelLinPolicy, make_policy
from baselines.funnel import (
    GAIN_CAP,
    ScaledNewReference,
    funnel_gain,
    funnel_law,
    funnel_law_scalar,
    naive_law,
    observer_discretization,
    observer_matrix,
)
from baselines.policies import LQRPolicy, linear_model
from funnel_env.env import OBS_INDEX, FunnelArmEnv
from funnel_env.funnels import PAPER_FUNNELS
from funnel_env.metrics import EpisodeRecorder
from funnel_env.normal_form import linearization
from funnel_env.params import PAPER_PARAMS
from funnel_env.reference import NewReference, TransitionReference
from tests.conftest import policy_params, usable_policies

LIN = linearization(PAPER_PARAMS)


# -- pure laws ------------------------------------------------------------------------------------------
def test_k0_derivative_is_the_time_derivative_of_k0():
    """(21) with kappa0 = 1: k0^[1] must be d/dt k0(t) along a smooth e0(t) (checked by central differences)."""
    f0 = PAPER_FUNNELS[0]

    def e0(t):
        return 0.3 * np.sin(2.0 * t) + 0.1

    def e0d(t):
        return 0.6 * np.cos(2.0 * t)

    def k0(t):
        return 1.0 / (1.0 - f0.phi(t) ** 2 * e0(t) ** 2)

    t, h = np.array([0.3, 1.1, 2.4]), 1e-6
    phi0, phi0d, _ = f0.derivatives(t)
    # e1^[1] - e0^[2] - k0 e0^[1] = k0^[1] e0 by (21); recover k0^[1] from the law's e2 with e1 = 0 funnel terms off
    _, d = funnel_law(e0(t), e0d(t), np.zeros(3), (phi0, np.zeros(3), np.zeros(3)), phi0d)
    k0_1 = (d["e2"] - d["k0"] * e0d(t)) / e0(t)  # phi1 = 0 so k1 = 1: e2 = e1^[1] + e1; subtract e1 below
    k0_1 -= d["e1"] / e0(t)
    fd = (k0(t + h) - k0(t - h)) / (2 * h)
    np.testing.assert_allclose(k0_1, fd, rtol=1e-6)


def test_funnel_law_matches_its_scalar_twin():
    rng = np.random.default_rng(1)
    for _ in range(50):
        e0, e01, e02 = rng.normal(size=3) * [0.3, 1.0, 5.0]
        phis = rng.uniform(0.5, 3.0, size=3)
        phid = rng.uniform(0, 2)
        u, d = funnel_law(e0, e01, e02, tuple(phis), phid)
        us, r0, r1, r2 = funnel_law_scalar(e0, e01, e02, *phis, phid)
        assert us == pytest.approx(float(u), rel=1e-12, abs=1e-12)
        np.testing.assert_allclose([r0, r1, r2], d["ratio"], rtol=1e-12)


def test_gain_is_saturated_never_sign_flipped_at_a_violation():
    k, capped = funnel_gain(np.array([0.0, 0.5, 0.9999, 1.0, 3.0, np.nan]))
    np.testing.assert_allclose(k[:2], [1.0, 1.0 / 0.75])
    assert np.all(k[2:] == GAIN_CAP) and np.all(k > 0)
    np.testing.assert_array_equal(capped, [False, False, True, True, True, True])
    # the law keeps u = +k2 e2 with k2 > 0 even far outside every funnel
    u, d = funnel_law(np.array([2.0, -2.0]), np.zeros(2), np.zeros(2), (np.ones(2),) * 3, np.zeros(2))
    assert np.all(d["violation"]) and np.all(d["capped"])
    assert np.all(np.sign(u) == np.sign(d["e2"])) and np.all(d["k2"] == GAIN_CAP)


def test_naive_law_sign_follows_the_negative_high_frequency_gain():
    u, d = naive_law(0.1, 0.0, 1.0, 0.0, 1.0)
    assert float(u) > 0 and float(d["e1"]) > 0  # Gamma < 0 on B: u = +k1 e1
    with pytest.raises(ValueError, match="hf_sign"):
        naive_law(0.1, 0.0, 1.0, 0.0, 1.0, hf_sign=0.5)


# -- new reference ------------------------------------------------------------------------------------
@pytest.mark.parametrize("y0,yf,t0", [(0.0, math.pi / 4, 0.0), (0.2, -0.4, 0.5)])
def test_scaled_new_reference_equals_new_reference(y0, yf, t0):
    ref = TransitionReference(y0, yf, t0, 3.0)
    exact = NewReference(ref, LIN.lam2, LIN.p2)
    scaled = ScaledNewReference.from_linearization(ref, LIN)
    t = np.linspace(0.0, 8.0, 801)
    a = np.array(exact.derivatives(t))
    np.testing.assert_allclose(np.array(scaled.derivatives(t, y0, yf)), a, atol=1e-10)
    s = np.array([scaled.scalar(float(ti), y0, yf) for ti in t]).T
    np.testing.assert_allclose(s, a, atol=1e-10)


def test_new_reference_check_value_of_design():
    s = ScaledNewReference.from_linearization(TransitionReference(), LIN)
    assert s.scalar(0.0, 0.0, math.pi / 4)[0] == pytest.approx(-9.914086e-3, abs=1e-9)


# -- observer -------------------------------------------------------------------------------------------
def test_observer_exact_discretisation_against_fine_ode():
    """ZOH discretisation by expm equals a tight ODE solution with the input held over each step."""
    A, L = observer_matrix()
    rng = np.random.default_rng(0)
    h = 0.01
    inputs = rng.normal(size=20)
    Ad, Bd = observer_discretization(h)
    z = np.array([0.3, -1.0, 2.0])
    zd = z.copy()
    for v in inputs:
        sol = solve_ivp(lambda t, s, v=v: A @ s + L * v, (0.0, h), z, method="DOP853", rtol=1e-12, atol=1e-14)
        z = sol.y[:, -1]
        zd = Ad @ zd + Bd * v
    np.testing.assert_allclose(zd, z, rtol=1e-8, atol=1e-8 * np.max(np.abs(z)))
    # Euler would diverge at this step: the observer's fastest poles are far beyond 2/h
    assert np.max(np.abs(np.linalg.eigvals(np.eye(3) + h * A))) > 1.0


def test_hg_policy_observer_follows_zoh_of_psi_and_starts_at_psi_x0():
    env = FunnelArmEnv("paper", dt=0.005)
    pol = FunnelHGPolicy(env.task)
    obs, _ = env.reset(seed=0)
    pol.act(obs)
    psi0 = float(LIN.psi(obs[1:5]))
    np.testing.assert_allclose(pol.zeta[0], [psi0, 0.0, 0.0])
    A, L = observer_matrix()
    z = pol.zeta[0].copy()
    for _ in range(10):
        psi = float(LIN.psi(obs[1:5]))
        obs, *_ = env.step(pol.act(obs))
        sol = solve_ivp(lambda t, s, v=psi: A @ s + L * v, (0, 0.005), z, method="DOP853", rtol=1e-12, atol=1e-14)
        z = sol.y[:, -1]
    pol.act(obs)
    np.testing.assert_allclose(pol.zeta[0], z, rtol=1e-7, atol=1e-9)


# -- interface ------------------------------------------------------------------------------------------
def test_registry_and_errors():
    env = FunnelArmEnv("paper")
    assert set(POLICIES) == {"funnel-lin", "funnel-hg", "funnel-naive", "lqr", "mpc", "mpc-funnel"}
    for name in usable_policies(POLICIES):
        pol = make_policy(name, env.task)
        assert pol.name == name
    with pytest.raises(ValueError, match="funnel-hg"):
        make_policy("pid", env.task)
    with pytest.raises(ValueError, match="obs must have shape"):
        make_policy("lqr", env.task).act(np.zeros(5))
    with pytest.raises(ValueError, match="gain_cap"):
        FunnelLinPolicy(env.task, gain_cap=math.inf)
    with pytest.raises(ValueError, match="TaskSpec"):
        FunnelLinPolicy("paper")  # type: ignore[arg-type]


def test_actions_in_normalized_units_and_clipped():
    env = FunnelArmEnv("paper", normalize_action=True, u_max=2.0)
    obs, _ = env.reset(seed=0)
    obs[OBS_INDEX["alpha"]] = -0.5  # far below the reference: a large torque
    pol = make_policy("lqr", env.task)
    a = pol.act(obs)
    assert a.shape == (1,) and abs(a[0]) == 1.0
    u = -(obs[1:5] - [obs[7], 0, obs[8], 0]) @ pol.K
    assert np.sign(a[0]) == np.sign(u)


def test_violation_behaviour_of_funnel_policy():
    """Outside the funnel the policy keeps acting with capped gains, flags it and keeps the sign of u = k2 e2."""
    env = FunnelArmEnv("paper", u_max=1e9)
    obs, _ = env.reset(seed=0)
    pol = FunnelLinPolicy(env.task)
    bad = obs.copy()
    bad[0] = 2.5  # narrow funnels
    bad[OBS_INDEX["alpha_dot"]] = 1.0  # far outside every funnel
    a = pol.act(bad)
    d = pol.diagnostics
    assert bool(d["violation"][0]) and np.all(d["ratio"][0] >= 1.0)
    assert np.all(d["capped"][0]) and np.all(np.array([d["k0"], d["k1"], d["k2"]]) == GAIN_CAP)
    assert np.isfinite(a[0]) and np.sign(a[0]) == np.sign(d["e2"][0])
    # inside the funnels: no flag
    pol.reset()
    pol.act(obs)
    assert not pol.diagnostics["violation"][0] and not pol.diagnostics["capped"].any()


def _rollout_separate(name, seeds, steps, dt, restart_at):
    acts = []
    for s in seeds:
        env = FunnelArmEnv("random", dt=dt)
        pol = make_policy(name, env.task)
        obs, _ = env.reset(seed=s)
        row = []
        for k in range(steps):
            if k == restart_at and s == seeds[1]:
                obs, _ = env.reset(seed=s + 100)
                pol.reset()
            a = pol.act(obs)
            row.append(a[0])
            obs, *_ = env.step(a)
        acts.append(row)
    return np.array(acts).T


@pytest.mark.parametrize("name", policy_params(POLICIES))
def test_batched_predict_equals_per_env_act(name):
    """Three envs with different targets, one restarted mid-way (episode_start), against one policy each."""
    seeds, steps, dt, restart = [3, 4, 5], 40, 0.005, 25
    ref = _rollout_separate(name, seeds, steps, dt, restart)
    envs = [FunnelArmEnv("random", dt=dt) for _ in seeds]
    obs = np.stack([e.reset(seed=s)[0] for e, s in zip(envs, seeds, strict=True)])
    pol = make_policy(name, envs[0].task)
    start = np.ones(3, dtype=bool)
    got = []
    for k in range(steps):
        if k == restart:
            obs[1] = envs[1].reset(seed=seeds[1] + 100)[0]
            start[1] = True
        a, _ = pol.predict(obs, episode_start=start)
        assert a.shape == (3, 1)
        start[:] = False
        got.append(a[:, 0])
        obs = np.stack([e.step(a[i])[0] for i, e in enumerate(envs)])
    np.testing.assert_allclose(np.array(got), ref, rtol=1e-12, atol=1e-12)
    assert len({float(o[OBS_INDEX["ref_yf"]]) for o in obs}) == 3


@pytest.mark.parametrize(
    "name,dt",
    [
        ("funnel-lin", 0.01),
        pytest.param("funnel-hg", 0.002, marks=pytest.mark.slow),
        ("funnel-naive", 0.01),
        ("lqr", 0.01),
    ],
)
def test_policies_through_sb3_evaluate_policy(name, dt):
    pytest.importorskip(
        "stable_baselines3", reason="needs the rl extra (stable_baselines3): pip install 'funnel-arm[rl]'"
    )
    from stable_baselines3.common.evaluation import evaluate_policy

    env = gym.make("FunnelArm-v0", dt=dt)
    pol = make_policy(name, env.unwrapped.task)
    rewards, lengths = evaluate_policy(pol, env, n_eval_episodes=1, return_episode_rewards=True, warn=False)
    # the same episode by hand
    e2 = gym.make("FunnelArm-v0", dt=dt)
    p2 = make_policy(name, e2.unwrapped.task)
    obs, _ = e2.reset(seed=None)
    total, n, done = 0.0, 0, False
    while not done:
        obs, r, te, tr, _ = e2.step(p2.act(obs))
        total, n, done = total + r, n + 1, te or tr
    assert lengths[0] == n
    assert rewards[0] == pytest.approx(total, rel=1e-6)  # SB3 keeps rewards in float32


# -- comparison controllers on the paper scenario -------------------------------------------------------
def test_naive_funnel_controller_failure_mode_on_paper_scenario():
    """What really happens: y stays in its funnel, but e1 leaves its funnel and beta runs out of B (~1.4 s)."""
    env = FunnelArmEnv("paper", dt=0.001)
    pol = make_policy("funnel-naive", env.task)
    obs, info = env.reset(seed=0)
    ratios, r1, t1, done = [], [], None, False
    while not done:
        a = pol.act(obs)
        r1.append(pol.diagnostics["ratio"][0, 1])
        if t1 is None and r1[-1] >= 1.0:
            t1 = obs[0]
        obs, _, term, trunc, info = env.step(a)
        ratios.append(info["funnel_ratio"])
        done = term or trunc
    assert term and not trunc and info["beta_margin"] <= 0.0  # beta left B: the episode terminated
    assert 1.2 < info["t"] < 1.6
    assert max(ratios) < 1.0  # ... while the output error was still inside its funnel
    assert t1 is not None and 1.0 < t1 < info["t"]  # e1 had left its funnel before, with saturated torque
    assert abs(info["u"]) == env.u_max


def test_lqr_is_stabilising_and_tracks_the_paper_scenario():
    env = FunnelArmEnv("paper", dt=0.01)
    pol = LQRPolicy(env.task)
    A, B, _ = linear_model(env.task.params)
    assert np.all(np.linalg.eigvals(A - B @ pol.K[None, :]).real < 0)
    obs, _ = env.reset(seed=0)
    rec, done = EpisodeRecorder(env.dt, env.horizon), False
    while not done:
        obs, _, te, tr, info = env.step(pol.act(obs))
        rec.add(info)
        done = te or tr
    s = rec.summary()
    assert s["success"] and s["max_funnel_ratio"] < 0.5 and s["max_abs_u"] < env.u_max


def test_new_output_high_frequency_gain_is_negative_so_u_has_positive_sign():
    """d/dt y_new^[2] depends on u through lam2 p2 Gamma(x) < 0 on B: hence u = +k2 e2 (see the docs, Model)."""
    from funnel_env.dynamics import hf_gain, state_derivative

    rng = np.random.default_rng(3)
    for _ in range(10):
        x = np.array([rng.uniform(-1, 1), rng.uniform(-0.8, 0.8), rng.normal(), rng.normal()])
        h = 1e-7
        rate = [(LIN.psi_derivatives(x + h * state_derivative(PAPER_PARAMS, x, u))[2]) for u in (0.0, 1.0)]
        coeff = (rate[1] - rate[0]) / h
        assert coeff == pytest.approx(LIN.lam2 * LIN.p2 * float(hf_gain(PAPER_PARAMS, x)), rel=1e-5)
        assert coeff < 0.0
