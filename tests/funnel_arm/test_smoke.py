"""Smoke tests of the package layout and the console script."""

import subprocess
import sys

import gymnasium as gym
import numpy as np

import funnel_env  # noqa: F401


def test_make_and_step_paper_scenario():
    env = gym.make("FunnelArm-v0")
    obs, info = env.reset(seed=0)
    assert obs.shape == (17,) and obs.dtype == np.float64
    obs, r, term, trunc, info = env.step(np.array([0.0]))
    assert not term and not trunc
    assert info["t"] == 0.01


def test_cli_help_runs():
    out = subprocess.run([sys.executable, "-m", "funnel_arm.cli", "--help"], capture_output=True, text=True)
    assert out.returncode == 0 and "funnel-arm" in out.stdout
