"""Frames of one episode per policy, drawn by the env's own renderer (``funnel-arm animate``).

:func:`record_frames` runs one policy on one episode of a scenario in ``FunnelArm-v0`` with
``render_mode="rgb_array"`` and keeps every ``every``-th frame (the first and the last always), so that
several policies can be shown side by side on the same episode. Drawing the frames into a GIF or WebP file
is the figures' job (:func:`funnel_arm.plots.write_animation`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from funnel_env.metrics import EpisodeRecorder
from runner.rollout import PolicySpec

__all__ = ["Recording", "record_frames"]


@dataclass(frozen=True)
class Recording:
    """The frames of one episode and what they show.

    Attributes
    ----------
    label : str
        The policy's name.
    frames : list of ndarray
        ``(H, W, 3)`` ``uint8`` frames, the first at ``t = 0``.
    times : ndarray
        The time of each frame (s).
    success : bool
        The episode's success (whole horizon, inside the funnel and B).
    rms_error : float
        Its RMS tracking error (rad).
    """

    label: str
    frames: list[NDArray[np.uint8]]
    times: NDArray[np.float64]
    success: bool
    rms_error: float


def record_frames(spec: PolicySpec, scenario: str, seed: int, every: int) -> Recording:
    """One episode of ``spec`` on ``scenario`` with the env's frames.

    Parameters
    ----------
    spec : PolicySpec
        From :func:`runner.rollout.resolve_policy` (a scripted policy, a saved agent, a user policy); an agent
        trained behind a residual or a filter runs behind the same.
    scenario : str
        A scenario name (:data:`funnel_env.scenarios.SCENARIOS`).
    seed : int
        The episode's seed (``reset(seed=...)``), >= 0.
    every : int
        Keep every ``every``-th control step's frame (>= 1); the first and the last are always kept.

    Returns
    -------
    Recording
    """
    from funnel_env.env import FunnelArmEnv

    env = FunnelArmEnv(scenario, render_mode="rgb_array", **spec.env_kwargs)
    if spec.safety:
        from baselines.safety.wrappers import SafeActionWrapper

        env = SafeActionWrapper(env, spec.safety)
    try:
        base = env.unwrapped
        policy = spec.build(base.task, env.action_space, [seed])
        if hasattr(policy, "reset"):
            policy.reset(1)
        obs, _ = env.reset(seed=seed)
        rec = EpisodeRecorder(base.dt, base.horizon)
        frames, times = [env.render()], [0.0]
        start, k, done = True, 0, False
        while not done:
            action, _ = policy.predict(np.asarray(obs)[None, :], episode_start=np.array([start]), deterministic=True)
            start = False
            obs, _, term, trunc, info = env.step(np.asarray(action, dtype=float).reshape(-1))
            rec.add(info)
            k += 1
            done = bool(term or trunc)
            if k % every == 0 or done:
                frames.append(env.render())
                times.append(float(base.time))
        summary = rec.summary()
    finally:
        env.close()
    return Recording(spec.name, frames, np.array(times), bool(summary["success"]), float(summary["rms_error"]))
