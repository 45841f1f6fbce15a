"""Gymnasium's and stable-baselines3's environment checkers accept FunnelArm-v0 in both action conventions."""

from __future__ import annotations

import warnings

import gymnasium as gym
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env

import funnel_env  # noqa: F401


@pytest.mark.parametrize("normalize_action", [False, True])
@pytest.mark.parametrize("scenario", ["paper", "random"])
def test_gymnasium_check_env(scenario, normalize_action):
    env = gym.make("FunnelArm-v0", scenario=scenario, normalize_action=normalize_action)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        gym_check_env(env.unwrapped, skip_render_check=True)  # raises on a failed check
    messages = [str(w.message) for w in caught]
    # advisory warnings only: unbounded observations, and (torque in N m) the unnormalised action space
    advisory = ("observation space minimum value is -infinity", "observation space maximum value is infinity")
    advisory += () if normalize_action else ("symmetric and normalized space",)
    assert all(any(a in m for a in advisory) for m in messages), messages
    if normalize_action:
        assert not any("symmetric and normalized" in m for m in messages), messages


@pytest.mark.parametrize("normalize_action", [False, True])
def test_gymnasium_check_env_with_rendering(normalize_action, monkeypatch):
    pytest.importorskip("pygame", reason="the render extra is not installed")
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    env = gym.make("FunnelArm-v0", normalize_action=normalize_action, render_mode="rgb_array")
    gym_check_env(env.unwrapped)
    env.close()


@pytest.mark.parametrize("normalize_action", [False, True])
def test_sb3_check_env(normalize_action):
    sb3_checker = pytest.importorskip("stable_baselines3.common.env_checker", reason="the rl extra is not installed")
    env = gym.make("FunnelArm-v0", normalize_action=normalize_action)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        sb3_checker.check_env(env.unwrapped, warn=True)
    messages = [str(w.message) for w in caught]
    if normalize_action:  # the [-1, 1] space is what SB3 asks for: no complaint about the action space
        assert not any("symmetric and normalized" in m for m in messages), messages
