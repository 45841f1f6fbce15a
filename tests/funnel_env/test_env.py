"""FunnelArm-v0: integrator accuracy, seeding, observation/info/reward, episode end, bad input, docstring."""

from __future__ import annotations

import inspect
import math
import re

import gymnasium as gym
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import funnel_env  # noqa: F401  (registers FunnelArm-v0)
from funnel_env import env as env_module
from funnel_env.config import EnvConfig
from funnel_env.dynamics import output, state_derivative
from funnel_env.env import OBS_NAMES, FunnelArmEnv
from funnel_env.funnels import PAPER_FUNNELS
from funnel_env.params import PAPER_PARAMS
from funnel_env.reference import PAPER_REFERENCE
from funnel_env.scenarios import SCENARIOS

INFO_KEYS = {"t", "y", "y_ref", "error", "funnel_ratio", "violation", "beta_margin", "u", "saturated", "disturbance"}


def _rollout(env, seed, actions):
    obs, info = env.reset(seed=seed)
    out = [obs]
    rewards = []
    for a in actions:
        obs, r, term, trunc, info = env.step(a)
        out.append(obs)
        rewards.append(r)
        if term or trunc:
            break
    return np.array(out), np.array(rewards)


# ------------------------------------------------------------------------------------------------ accuracy
def test_integrator_within_1e8_of_dop853_over_the_paper_episode():
    """Random held torques U[-u_max, u_max]: the env's state stays within 1e-8 of DOP853 (rtol 1e-12, atol 1e-14)."""
    env = gym.make("FunnelArm-v0").unwrapped
    env.reset(seed=0)
    assert env.u_max == 5.0 and env.dt == 0.01 and env.n_steps == 300
    p, dist = env.episode.plant, env.episode.disturbance
    torques = np.random.default_rng(2021).uniform(-env.u_max, env.u_max, size=env.n_steps)
    x = np.zeros(4)
    worst = 0.0
    for k, u in enumerate(torques):
        _, _, term, trunc, _ = env.step(np.array([u]))
        sol = solve_ivp(
            lambda t, z, u=u: state_derivative(p, z, u + dist(t)),
            (k * env.dt, (k + 1) * env.dt),
            x,
            method="DOP853",
            rtol=1e-12,
            atol=1e-14,
        )
        x = sol.y[:, -1]
        worst = max(worst, float(np.max(np.abs(env.state - x))))
        assert not term
    assert trunc and env.time == pytest.approx(3.0)
    assert np.max(np.abs(x)) > 0.1  # the torques really moved the arm
    assert worst <= 1e-8  # the requirement
    assert worst <= 2e-10  # what one Dormand-Prince step per 0.01 s gives (measured 8e-11)


def test_disturbance_table_gives_the_same_steps_as_the_callable():
    """The env's tabulated d(t) reproduces dopri5_step with the disturbance called directly.

    (Bit for bit where numpy's and libm's sin/cos agree, as on the CI machine; to rounding otherwise.)
    """
    from funnel_env.dynamics import dopri5_step

    env = gym.make("FunnelArm-v0", scenario="random").unwrapped
    env.reset(seed=11)
    ep = env.episode
    x = env.x0
    rng = np.random.default_rng(1)
    for k in range(env.n_steps + 5):  # a few steps beyond the horizon fall back to the callable
        u = float(rng.uniform(-5, 5))
        _, _, _, _, info = env.step(np.array([u]))
        x = dopri5_step(ep.plant, x, u, ep.disturbance, k * env.dt, env.dt, env.substeps)
        np.testing.assert_allclose(env.state, x, rtol=1e-13, atol=1e-15)
        assert info["disturbance"] == pytest.approx(ep.disturbance(k * env.dt), rel=1e-14, abs=1e-16)


# ------------------------------------------------------------------------------------------------ seeding
@pytest.mark.parametrize("scenario", sorted(SCENARIOS))
def test_same_seed_same_episode_bit_for_bit(scenario):
    actions = np.random.default_rng(3).uniform(-2.0, 2.0, size=(120, 1))
    e1 = gym.make("FunnelArm-v0", scenario=scenario)
    e2 = gym.make("FunnelArm-v0", scenario=scenario)
    o1, r1 = _rollout(e1, 42, actions)
    o2, r2 = _rollout(e2, 42, actions)
    np.testing.assert_array_equal(o1, o2)
    np.testing.assert_array_equal(r1, r2)
    # and again on the same env after other episodes
    _rollout(e1, 7, actions)
    o3, _ = _rollout(e1, 42, actions)
    np.testing.assert_array_equal(o1, o3)
    if scenario in ("random", "mismatch"):
        o4, _ = _rollout(e2, 43, actions)
        assert not np.array_equal(o1[-1], o4[-1])


# ------------------------------------------------------------------------------------------- observation, info, reward
def test_observation_info_and_reward_are_consistent():
    env = gym.make("FunnelArm-v0").unwrapped
    obs, info = env.reset(seed=0)
    assert set(info) == INFO_KEYS and info["t"] == 0.0 and info["u"] == 0.0
    assert obs.shape == (len(OBS_NAMES),) == (17,) and obs.dtype == np.float64
    assert env.observation_space.contains(obs)
    lin_ref = PAPER_REFERENCE
    rng = np.random.default_rng(0)
    for _ in range(50):
        u = float(rng.uniform(-5, 5))
        obs, r, term, trunc, info = env.step(np.array([u]))
        assert set(info) == INFO_KEYS
        o = dict(zip(OBS_NAMES, obs, strict=True))
        t = info["t"]
        assert o["t"] == t == env.time
        np.testing.assert_array_equal(obs[1:5], env.state)
        assert o["y"] == info["y"] == pytest.approx(float(output(PAPER_PARAMS, env.state)), abs=1e-15)
        assert o["y_dot"] == pytest.approx(o["alpha_dot"] + 0.5 * o["beta_dot"], abs=1e-15)
        np.testing.assert_allclose([o["y_ref"], o["y_ref_dot"], o["y_ref_ddot"]], lin_ref.derivatives(t, 2), atol=1e-13)
        assert o["error"] == info["error"] == pytest.approx(o["y"] - o["y_ref"], abs=1e-15)
        assert o["error_dot"] == pytest.approx(o["y_dot"] - o["y_ref_dot"], abs=1e-15)
        width = float(PAPER_FUNNELS[0].width(t))
        assert o["funnel_width"] == pytest.approx(width, rel=1e-14)
        assert o["funnel_ratio"] == pytest.approx(o["error"] / width, rel=1e-14)
        assert info["funnel_ratio"] == abs(o["funnel_ratio"]) and info["violation"] == (info["funnel_ratio"] >= 1)
        assert o["beta_margin"] == info["beta_margin"] == pytest.approx(math.cos(o["beta"]) - 2 / 3, abs=1e-15)
        assert (o["ref_y0"], o["ref_yf"]) == (0.0, math.pi / 4)
        assert info["u"] == u and not info["saturated"]
        assert info["disturbance"] == pytest.approx(0.1 * math.sin(5 * (t - 0.01)) + 0.2 * math.cos(8 * (t - 0.01)))
        expected = 1.0 - min(info["funnel_ratio"], 2.0) ** 2 - 0.01 * (u / 5.0) ** 2
        assert r == pytest.approx(expected, rel=1e-14) and not term and not trunc


def test_reward_weights_are_arguments():
    env = gym.make(
        "FunnelArm-v0", alive_bonus=0.0, tracking_weight=0.0, effort_weight=1.0, termination_penalty=0.0
    ).unwrapped
    env.reset(seed=0)
    _, r, *_ = env.step(np.array([2.5]))
    assert r == pytest.approx(-0.25)


def test_saturation_and_normalized_actions():
    env = gym.make("FunnelArm-v0").unwrapped
    env.reset(seed=0)
    *_, info = env.step(np.array([12.0]))
    assert info["u"] == 5.0 and info["saturated"]
    *_, info = env.step(-7.0)  # a plain float is accepted
    assert info["u"] == -5.0 and info["saturated"]
    envn = gym.make("FunnelArm-v0", normalize_action=True).unwrapped
    assert envn.action_space.low[0] == -1.0 and envn.action_space.high[0] == 1.0
    envn.reset(seed=0)
    *_, info = envn.step(np.array([0.5], dtype=np.float32))
    assert info["u"] == 2.5 and not info["saturated"]
    *_, info = envn.step([1.5])
    assert info["u"] == 5.0 and info["saturated"]
    assert envn.task.torque_to_action(2.5) == 0.5 and envn.task.torque_to_action(9.0) == 1.0
    # same torque, same step in both action conventions
    env.reset(seed=0)
    envn.reset(seed=0)
    np.testing.assert_array_equal(env.step(np.array([2.5]))[0], envn.step(np.array([0.5]))[0])


def test_published_task_lets_a_controller_rebuild_the_reference():
    env = gym.make("FunnelArm-v0", scenario="random").unwrapped
    obs, _ = env.reset(seed=5)
    ref = env.task.reference_from_obs(obs)
    assert ref == env.episode.reference and ref.yf != math.pi / 4
    assert env.task.params == PAPER_PARAMS and env.task.funnels == PAPER_FUNNELS
    assert (env.task.dt, env.task.horizon, env.task.u_max) == (0.01, 3.0, 5.0)


# ------------------------------------------------------------------------------------------------ episode end
def test_truncation_at_the_horizon():
    for horizon, n in ((3.0, 300), (0.05, 5)):
        env = gym.make("FunnelArm-v0", horizon=horizon).unwrapped
        env.reset(seed=0)
        for k in range(n):
            _, _, term, trunc, info = env.step(np.array([0.0]))
            assert not term and trunc == (k == n - 1)
        assert info["t"] == pytest.approx(horizon)
    env = gym.make("FunnelArm-v0", scenario="long").unwrapped
    assert env.n_steps == 800 and env.horizon == pytest.approx(8.0)


def test_terminated_when_beta_leaves_B():
    env = gym.make("FunnelArm-v0", x0=[0.0, 0.8, 0.0, 5.0]).unwrapped  # beta in B, moving out fast
    env.reset(seed=0)
    for _ in range(20):
        _, r, term, trunc, info = env.step(np.array([0.0]))
        if term:
            break
    assert term and not trunc
    assert info["beta_margin"] <= 0.0 and math.cos(env.state[1]) <= 2 / 3
    assert r == pytest.approx(1.0 - min(info["funnel_ratio"], 2.0) ** 2 - 50.0)


def test_terminated_on_non_finite_state():
    env = gym.make("FunnelArm-v0", x0=[0.0, 0.0, 1e200, 0.0]).unwrapped
    env.reset(seed=0)
    obs, r, term, trunc, _ = env.step(np.array([0.0]))
    assert term and not trunc
    assert not np.all(np.isfinite(obs[1:5]))
    assert math.isfinite(r) and r == pytest.approx(1.0 - 4.0 - 50.0)


def test_terminate_on_violation():
    """With zero torque y stays near 0 while y_ref rises and the funnel narrows: a violation within 3 s."""
    first = {}
    for flag in (False, True):
        env = gym.make("FunnelArm-v0", terminate_on_violation=flag).unwrapped
        env.reset(seed=0)
        for k in range(env.n_steps):
            _, _, term, trunc, info = env.step(np.array([0.0]))
            if info["violation"]:
                first.setdefault(flag, k)
            if term or trunc:
                break
        if flag:
            assert term and not trunc and info["violation"] and k == first[True]
        else:
            assert trunc and not term and first[False] < env.n_steps - 1
    assert first[True] == first[False] > 100


# ------------------------------------------------------------------------------------------------ bad input
@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"dt": 0.0}, "dt"),
        ({"dt": -0.01}, "dt"),
        ({"dt": math.nan}, "dt"),
        ({"horizon": 0.0}, "horizon"),
        ({"horizon": 1.005, "dt": 0.01}, "horizon"),
        ({"horizon": 0.25, "dt": 0.1}, "horizon"),
        ({"horizon": -3.0}, "horizon"),
        ({"u_max": 0.0}, "u_max"),
        ({"substeps": 0}, "substeps"),
        ({"substeps": 1.5}, "substeps"),
        ({"scenario": "papr"}, "scenario"),
        ({"scenario": 3}, "scenario"),
        ({"x0": [1.6, 0.0, 0.0, 0.0]}, "x0"),  # initial error 1.6 > 1/phi0(0) = 1.501
        ({"x0": [0.0, 0.9, 0.0, 0.0]}, "x0"),  # beta0 outside B
        ({"x0": [0.0, math.nan, 0.0, 0.0]}, "x0"),
        ({"x0": [0.0, 0.0]}, "x0"),
        ({"render_mode": "ascii"}, "render_mode"),
        ({"tracking_weight": -1.0}, "tracking_weight"),
        ({"ratio_clip": 0.0}, "ratio_clip"),
    ],
)
def test_bad_arguments_raise_value_error_naming_them(kwargs, name):
    with pytest.raises(ValueError, match=rf"\b{name}\b"):
        gym.make("FunnelArm-v0", **kwargs)


def test_bad_argument_messages_name_the_allowed_values():
    with pytest.raises(ValueError, match=r"\['long', 'mismatch', 'paper', 'random'\]"):
        FunnelArmEnv(scenario="nope")
    with pytest.raises(ValueError, match=r"outside the output funnel .*1\.501"):
        FunnelArmEnv(x0=[1.6, 0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match=r"cos\(beta\) > 2/3"):
        FunnelArmEnv(x0=[0.0, -0.9, 0.0, 0.0])
    with pytest.raises(ValueError, match="multiple of dt"):
        FunnelArmEnv(horizon=0.015)


@pytest.mark.parametrize("action", [np.array([np.nan]), np.array([np.inf]), [-np.inf], np.array([1.0, 2.0]), "a", None])
def test_bad_action_raises_and_leaves_the_state_unchanged(action):
    env = gym.make("FunnelArm-v0").unwrapped
    env.reset(seed=0)
    for _ in range(3):
        env.step(np.array([1.0]))
    before = (env.state.copy(), env.time, env._k)
    with pytest.raises(ValueError, match="action"):
        env.step(action)
    after = (env.state, env.time, env._k)
    np.testing.assert_array_equal(before[0], after[0])
    assert before[1:] == after[1:]
    obs, *_ = env.step(np.array([1.0]))  # the episode goes on from where it was
    assert obs[0] == pytest.approx(0.04)


def test_nan_action_through_the_wrappers_too():
    env = gym.make("FunnelArm-v0")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([np.nan]))


# ------------------------------------------------------------------------------------------------ docstring
def test_module_docstring_documents_the_spaces():
    doc = env_module.__doc__
    obs_section = doc.split("## Observation space")[1].split("## Reward")[0]
    rows = re.findall(r"^\s*(\d+)\s+(\w+)\s", obs_section, flags=re.M)
    assert [(int(i), n) for i, n in rows] == list(enumerate(OBS_NAMES))
    assert f"Box(-inf, inf, ({len(OBS_NAMES)},), float64)" in obs_section
    env = FunnelArmEnv()
    assert env.observation_space.shape == (len(OBS_NAMES),) and env.observation_space.dtype == np.float64
    defaults = {k: v.default for k, v in inspect.signature(EnvConfig.from_kwargs).parameters.items()}
    defaults["render_mode"] = inspect.signature(FunnelArmEnv).parameters["render_mode"].default
    action_section = doc.split("## Action space")[1].split("## Observation space")[0]
    assert "Box(-u_max, u_max, (1,), float64)" in action_section
    assert f"default ``u_max = {defaults['u_max']:g}``" in action_section
    assert env.action_space.shape == (1,) and env.action_space.high[0] == defaults["u_max"]
    reward_section = doc.split("## Reward")[1].split("## Starting state")[0]
    weights = ("alive_bonus", "tracking_weight", "effort_weight", "ratio_clip", "termination_penalty")
    assert "Defaults: " + ", ".join(f"{defaults[w]:g}" for w in weights) + "." in reward_section
    info_section = doc.split("## Info")[1]
    assert set(re.findall(r"``(\w+)``", info_section)) == set(INFO_KEYS) | {"u_applied"}
    args_section = doc.split("## Arguments")[1].split("## Info")[0]
    for name, value in defaults.items():
        if name not in weights:
            assert f"{name}={value!r}".replace("'", '"') in args_section.replace("\n", " "), name
    assert "ceil(dt / 0.01)" in args_section and env_module.MAX_SUBSTEP == 0.01
