"""Rendering of FunnelArm-v0 with pygame, offscreen (SDL_VIDEODRIVER=dummy)."""

from __future__ import annotations

import sys

import gymnasium as gym
import numpy as np
import pytest

import funnel_env  # noqa: F401
from funnel_env.rendering import HEIGHT, WIDTH

pytest.importorskip("pygame", reason="the render extra is not installed")


@pytest.fixture(autouse=True)
def _dummy_video(monkeypatch):
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")


def test_rgb_array_frames_show_the_state():
    env = gym.make("FunnelArm-v0", render_mode="rgb_array")
    env.reset(seed=0)
    first = env.render()
    assert isinstance(first, np.ndarray) and first.shape == (HEIGHT, WIDTH, 3) and first.dtype == np.uint8
    assert len(np.unique(first.reshape(-1, 3), axis=0)) > 5  # a picture, not a blank canvas
    np.testing.assert_array_equal(env.render(), first)  # same state, same picture
    for _ in range(30):
        env.step(np.array([4.0]))
    moved = env.render()
    changed = np.any(moved != first, axis=2)
    assert changed[:330].mean() > 0.002  # the arm panel changed
    assert changed[330:].mean() > 0.0005  # the error trace grew
    # after a reset the picture is the start picture again (the error trace is cleared)
    env.reset(seed=0)
    np.testing.assert_array_equal(env.render(), first)
    env.close()


def test_rgb_array_differs_for_a_different_arm_configuration():
    frames = []
    for x0 in ([0.0, 0.0, 0.0, 0.0], [0.5, -0.6, 0.0, 0.0]):
        env = gym.make("FunnelArm-v0", render_mode="rgb_array", x0=x0)
        env.reset(seed=0)
        frames.append(env.render())
        env.close()
    assert np.any(np.any(frames[0] != frames[1], axis=2)[:330])


def test_non_finite_state_still_renders():
    env = gym.make("FunnelArm-v0", render_mode="rgb_array", x0=[0.0, 0.0, 1e200, 0.0])
    env.reset(seed=0)
    _, _, term, _, _ = env.step(np.array([0.0]))
    assert term and env.render().shape == (HEIGHT, WIDTH, 3)


def test_human_mode_draws_to_a_window_and_closes():
    env = gym.make("FunnelArm-v0", render_mode="human")  # renders on reset and step
    env.reset(seed=0)
    env.step(np.array([1.0]))
    assert env.render() is None
    renderer = env.unwrapped._renderer
    assert renderer is not None and renderer.render_mode == "human"
    env.close()
    assert env.unwrapped._renderer is None


def test_render_without_mode_warns_and_returns_none():
    env = gym.make("FunnelArm-v0").unwrapped
    env.reset(seed=0)
    with pytest.warns(UserWarning, match="render_mode"):
        assert env.render() is None


def test_missing_pygame_gives_a_clear_error(monkeypatch):
    from gymnasium.error import DependencyNotInstalled

    from funnel_env.rendering import ArmRenderer

    monkeypatch.setitem(sys.modules, "pygame", None)  # import pygame now raises ImportError
    with pytest.raises(DependencyNotInstalled, match=r"funnel-arm\[render\]"):
        ArmRenderer("rgb_array", 50)


@pytest.mark.parametrize(("mode", "fps", "name"), [("ascii", 50, "render_mode"), ("rgb_array", 0, "fps")])
def test_renderer_rejects_bad_arguments(mode, fps, name):
    from funnel_env.rendering import ArmRenderer

    with pytest.raises(ValueError, match=name):
        ArmRenderer(mode, fps)


def test_render_fps_follows_the_control_period():
    # one frame per control step, so a human window or a recorded video plays in real time
    assert gym.make("FunnelArm-v0").metadata["render_fps"] == 100
    assert gym.make("FunnelArm-v0", dt=0.02).metadata["render_fps"] == 50
    assert funnel_env.FunnelArmEnv().metadata["render_fps"] == 100
