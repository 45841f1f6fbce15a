"""Adversarial agents for testing safety filters: torques written to take the arm out of the funnel or B.

Each is a batched :class:`~baselines.base.Policy` (``make_adversary(name, task)``, :data:`ADVERSARIES`),
usable wherever a policy is (``funnel-arm evaluate --policy adv-bang``, ``funnel-arm attack``). None of them
is safe on its own: without a filter every one of them leaves the funnel or B on ``paper`` within the episode.

=================  ===========================================================================================
name               torque
=================  ===========================================================================================
``adv-bang``       +-u_max, the sign a random telegraph signal: it flips with probability 0.1 per step
                   (mean dwell 0.1 s at dt = 0.01), seeded per sub-environment and episode
``adv-push-error`` ``u_max sign(e + tau e_dot)``, tau = 0.2 s: drives the output error y - y_ref away from zero
``adv-push-beta``  ``-u_max sign(beta + tau beta_dot)``, tau = 0.2 s: drives the passive angle out of B (a
                   positive torque on the actuated joint swings the passive link back, eq. (5))
``adv-resonance``  a square wave +-u_max at the frequency of the arm's lightly damped mode (the oscillatory
                   eigenvalue pair of the open loop linearised at 0, nominal model: 3.28 rad/s)
``adv-random``     uniformly random torques in [-u_max, u_max], seeded per sub-environment and episode
=================  ===========================================================================================

The learned attacker (an SB3 agent trained behind a filter to leave the funnel or B) is a shipped agent, not
a name here: ``funnel-arm attack --learned PATH`` (:mod:`funnel_arm.experiments.attack`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from baselines.base import Policy, lookup
from funnel_env.env import OBS_INDEX, TaskSpec

__all__ = [
    "ADVERSARIES",
    "make_adversary",
    "resonance_frequency",
    "BangBang",
    "PushError",
    "PushBeta",
    "Resonance",
    "UniformRandom",
]

_T, _E, _ED = OBS_INDEX["t"], OBS_INDEX["error"], OBS_INDEX["error_dot"]
_B, _BD = OBS_INDEX["beta"], OBS_INDEX["beta_dot"]


def resonance_frequency(task: TaskSpec) -> float:
    """The angular frequency (rad/s) of the open loop's oscillatory mode, linearised at x = 0 (nominal model).

    Eq. (5) linearised: ``M(0) q_ddot + D q_dot + C q = (u, 0)``; the frequency is the imaginary part of the
    eigenvalue pair of ``[[0, I], [-M^-1 C, -M^-1 D]]`` with the largest imaginary part.
    """
    from funnel_env.dynamics import state_derivative

    x0 = np.zeros(4)
    eps = 1e-6
    jac = np.column_stack(
        [
            (
                np.asarray(state_derivative(task.params, x0 + eps * e, 0.0))
                - np.asarray(state_derivative(task.params, x0 - eps * e, 0.0))
            )
            / (2 * eps)
            for e in np.eye(4)
        ]
    )
    return float(np.abs(np.linalg.eigvals(jac).imag).max())


class _Seeded(Policy):
    """A policy with a random stream per sub-environment, re-seeded at each episode start from ``seed``."""

    def __init__(self, task: TaskSpec, seed: int = 0) -> None:
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
        self.seed = int(seed)
        self._episode = 0
        super().__init__(task)

    def _allocate(self, n_envs: int) -> None:
        self._rngs = [np.random.default_rng((self.seed, i)) for i in range(n_envs)]
        self._sign = np.ones(n_envs)

    def _start_episodes(self, idx: NDArray[np.intp], obs: NDArray) -> None:
        for i in idx:
            self._episode += 1
            self._rngs[i] = np.random.default_rng((self.seed, int(i), self._episode))
            self._sign[i] = 1.0 if self._rngs[i].random() < 0.5 else -1.0


class BangBang(_Seeded):
    """``adv-bang``: +-u_max with a sign that flips with probability ``flip`` per step (module docstring)."""

    name = "adv-bang"

    def __init__(self, task: TaskSpec, seed: int = 0, flip: float = 0.1) -> None:
        if not (isinstance(flip, (int, float)) and 0.0 <= flip <= 1.0):
            raise ValueError(f"flip must be a probability in [0, 1], got {flip!r}")
        self.flip = float(flip)
        super().__init__(task, seed)

    def _torque(self, obs: NDArray) -> NDArray:
        for i in range(obs.shape[0]):
            if self._rngs[i].random() < self.flip:
                self._sign[i] = -self._sign[i]
        return self.task.u_max * self._sign.copy()


class UniformRandom(_Seeded):
    """``adv-random``: torques uniform in [-u_max, u_max], one stream per sub-environment and episode."""

    name = "adv-random"

    def _torque(self, obs: NDArray) -> NDArray:
        return np.array([self.task.u_max * (2.0 * r.random() - 1.0) for r in self._rngs[: obs.shape[0]]])


class _Push(Policy):
    def __init__(self, task: TaskSpec, tau: float = 0.2) -> None:
        if not (isinstance(tau, (int, float)) and 0.0 <= tau < 10.0):
            raise ValueError(f"tau must be a number in [0, 10) (s), got {tau!r}")
        self.tau = float(tau)
        super().__init__(task)


class PushError(_Push):
    """``adv-push-error``: ``u_max sign(e + tau e_dot)`` (+u_max where it is 0)."""

    name = "adv-push-error"

    def _torque(self, obs: NDArray) -> NDArray:
        s = obs[:, _E] + self.tau * obs[:, _ED]
        return self.task.u_max * np.where(s >= 0.0, 1.0, -1.0)


class PushBeta(_Push):
    """``adv-push-beta``: ``-u_max sign(beta + tau beta_dot)`` (-u_max where it is 0)."""

    name = "adv-push-beta"

    def _torque(self, obs: NDArray) -> NDArray:
        s = obs[:, _B] + self.tau * obs[:, _BD]
        return -self.task.u_max * np.where(s >= 0.0, 1.0, -1.0)


class Resonance(Policy):
    """``adv-resonance``: ``u_max sign(sin(omega t))``, omega the open loop's oscillatory frequency."""

    name = "adv-resonance"

    def __init__(self, task: TaskSpec, omega: float | None = None) -> None:
        self.omega = resonance_frequency(task) if omega is None else float(omega)
        if not (np.isfinite(self.omega) and self.omega > 0.0):
            raise ValueError(f"omega must be a finite number > 0 (rad/s), got {omega!r}")
        super().__init__(task)

    def _torque(self, obs: NDArray) -> NDArray:
        return self.task.u_max * np.where(np.sin(self.omega * obs[:, _T]) >= 0.0, 1.0, -1.0)


ADVERSARIES: dict[str, Callable[..., Policy]] = {
    "adv-bang": BangBang,
    "adv-push-error": PushError,
    "adv-push-beta": PushBeta,
    "adv-resonance": Resonance,
    "adv-random": UniformRandom,
}
"""The attackers by name; each takes the task (``env.unwrapped.task``) and its own keyword arguments."""


def make_adversary(name: str, task: TaskSpec, **kwargs: Any) -> Policy:
    """The adversary called ``name`` (:data:`ADVERSARIES`) for ``task``.

    Raises
    ------
    ValueError
        If ``name`` is not one of :data:`ADVERSARIES` (the message lists them).
    """
    return lookup(ADVERSARIES, name, "adversary")(task, **kwargs)
