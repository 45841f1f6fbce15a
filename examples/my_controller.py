"""A user-written controller for ``funnel-arm evaluate/compare --policy examples.my_controller:make``.

A policy factory takes the environment's :class:`~funnel_env.env.TaskSpec` and returns an object with
stable-baselines3's ``predict(observation, state, episode_start, deterministic) -> (actions, state)``,
where ``observation`` is a batch of shape ``(N, 17)`` (names in :data:`funnel_env.OBS_NAMES`).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from funnel_env.env import OBS_INDEX, TaskSpec


class PD:
    """``u = -kp e - kd e'`` on the tracking error ``e = y - y_ref``, clipped to the torque bound."""

    def __init__(self, task: TaskSpec, kp: float = 3.0, kd: float = 0.5) -> None:
        self.task, self.kp, self.kd = task, kp, kd

    def predict(
        self, observation: Any, state: Any = None, episode_start: Any = None, deterministic: bool = True
    ) -> tuple[np.ndarray, Any]:
        """stable-baselines3's ``predict``: actions of shape ``(N, 1)`` for observations ``(N, 17)``."""
        obs = np.atleast_2d(np.asarray(observation, dtype=float))
        u = -self.kp * obs[:, OBS_INDEX["error"]] - self.kd * obs[:, OBS_INDEX["error_dot"]]
        return self.task.torque_to_action(u)[:, None], state


def make(task: TaskSpec) -> PD:
    """The policy factory named on the command line."""
    return PD(task)
