"""One small interface for every policy on FunnelArm-v0, scripted or learned.

A :class:`Policy` is built from the :class:`~funnel_env.env.TaskSpec` that the environment publishes
(``env.unwrapped.task``) and reads the plant only through the observation (:data:`funnel_env.env.OBS_NAMES`).
It is batched: :meth:`Policy.act` and :meth:`Policy.predict` accept one observation of shape
``(17,)`` or a batch ``(N, 17)`` and keep per-sub-environment state (observer state, time of the previous
step, the episode's reference). :meth:`Policy.predict` has the signature of stable-baselines3's
``BaseAlgorithm.predict``, so one evaluation loop (and ``stable_baselines3.common.evaluation.evaluate_policy``)
serves SB3 models and these policies alike.

Episode starts
--------------
The state of sub-environment ``i`` is (re)initialised from the observation it is given when

* :meth:`Policy.reset` was called (all sub-environments), or the batch size changed,
* ``episode_start[i]`` is true in :meth:`Policy.predict` (how SB3 vector envs signal new episodes), or
* its time ``obs[i, 0]`` is smaller than at its previous call (a new episode that nobody announced).

Example
-------
>>> import gymnasium as gym, funnel_env                             # doctest: +SKIP
>>> from baselines import make_policy                              # doctest: +SKIP
>>> env = gym.make("FunnelArm-v0"); obs, _ = env.reset(seed=0)     # doctest: +SKIP
>>> pi = make_policy("funnel-lin", env.unwrapped.task)             # doctest: +SKIP
>>> obs, r, term, trunc, info = env.step(pi.act(obs))              # doctest: +SKIP
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping
from typing import Any, TypeVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from funnel_env.env import OBS_INDEX, OBS_NAMES, TaskSpec

T = TypeVar("T")

__all__ = ["Policy", "OBS_DIM"]

OBS_DIM = len(OBS_NAMES)
_T = OBS_INDEX["t"]


def _as_numbers(obs: ArrayLike) -> NDArray:
    """``obs`` as a float array, or a ValueError saying what an observation is (not numpy's message)."""
    try:
        return np.asarray(obs, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(
            f"observations must be numbers of shape (17,) or (N, 17), got {type(obs).__name__} {str(obs)[:80]!r}"
        ) from None


class Policy(ABC):
    """Base class of the scripted policies: batched, stateful per sub-environment, SB3-compatible.

    Parameters
    ----------
    task : TaskSpec
        What the environment publishes (``env.unwrapped.task``).

    Attributes
    ----------
    task : TaskSpec
    n_envs : int
        Number of sub-environments whose state is kept.
    diagnostics : dict of ndarray
        What the control law reported at the last call, one row per sub-environment
        (e.g. ``e0, e1, e2, k0, k1, k2, ratio, capped, violation`` for the funnel controllers).
    """

    name: str = "policy"

    def __init__(self, task: TaskSpec) -> None:
        self.task = self.check_task(task)
        self.diagnostics: dict[str, NDArray] = {}
        self.reset(1)

    @staticmethod
    def check_task(task: TaskSpec) -> TaskSpec:
        """``task`` if it is a :class:`~funnel_env.env.TaskSpec`, else ``ValueError``."""
        if not isinstance(task, TaskSpec):
            raise ValueError(f"task must be a funnel_env TaskSpec (env.unwrapped.task), got {type(task).__name__}")
        return task

    # -- state ---------------------------------------------------------------------------------------
    def reset(self, n_envs: int = 1) -> None:
        """Forget every episode; the next call to :meth:`act` initialises all ``n_envs`` sub-environments."""
        if not isinstance(n_envs, (int, np.integer)) or isinstance(n_envs, bool) or n_envs < 1:
            raise ValueError(f"n_envs must be an integer >= 1, got {n_envs!r}")
        self.n_envs = int(n_envs)
        self._fresh = np.ones(self.n_envs, dtype=bool)
        self._t_prev = np.full(self.n_envs, np.nan)
        self._allocate(self.n_envs)

    def _allocate(self, n_envs: int) -> None:  # noqa: B027 - optional hook
        """Allocate the per-sub-environment state arrays (subclasses with state override this)."""

    def _start_episodes(self, idx: NDArray[np.intp], obs: NDArray) -> None:  # noqa: B027 - optional hook
        """Initialise the state of sub-environments ``idx`` from their first observations ``obs[idx]``."""

    @abstractmethod
    def _torque(self, obs: NDArray) -> NDArray:
        """The torques (N m), shape ``(N,)``, for the observations ``obs`` of shape ``(N, 17)``.

        Called after the per-environment state was initialised; sets :attr:`diagnostics`.
        """

    # -- API -----------------------------------------------------------------------------------------
    def act(self, obs: ArrayLike) -> NDArray:
        """The action for ``obs`` in the task's action units.

        Shape ``(1,)`` for an observation of shape ``(17,)``, ``(N, 1)`` for ``(N, 17)``.
        """
        o = _as_numbers(obs)
        single = o.ndim == 1
        if single:
            o = o[None, :]
        self.check_obs(o, np.shape(obs))
        n = o.shape[0]
        if n != self.n_envs:
            self.reset(n)
        t = o[:, _T]
        new = self._fresh | ~(t >= self._t_prev)  # NaN t_prev (never seen) counts as new
        if new.any():
            self._start_episodes(np.flatnonzero(new), o)
            self._fresh[:] = False
        u = np.asarray(self._torque(o), dtype=float).reshape(n)
        self._t_prev = t.copy()
        a = self.task.torque_to_action(u)[:, None]
        return a[0] if single else a

    @staticmethod
    def check_obs(o: NDArray, given_shape: tuple[int, ...] | None = None, who: str = "policies") -> None:
        """Raise ``ValueError`` unless ``o`` is a non-empty batch of shape ``(N, 17)`` with finite entries.

        Called before any state changes, so a bad observation never affects later steps. The message
        names the first non-finite entry (:data:`funnel_env.env.OBS_NAMES`) and its row, and ``who`` (what
        needs finite observations: the safety filters share this check).
        """
        shape = o.shape if given_shape is None else given_shape
        if o.ndim != 2 or o.shape[1] != OBS_DIM:
            raise ValueError(f"obs must have shape ({OBS_DIM},) or (N, {OBS_DIM}), got {shape}")
        if o.shape[0] == 0:
            raise ValueError(f"obs is an empty batch (shape {shape}); give at least one observation")
        finite = np.isfinite(o)
        if not finite.all():
            i, j = np.argwhere(~finite)[0]
            where = f"obs[{i}, {j}]" if len(shape) == 2 else f"obs[{j}]"
            raise ValueError(
                f"observation entry {OBS_NAMES[j]!r} ({where}) is {o[i, j]}; {who} need finite observations"
            )

    def __call__(self, obs: ArrayLike) -> NDArray:
        """Same as :meth:`act`."""
        return self.act(obs)

    def predict(
        self,
        observation: ArrayLike,
        state: Any = None,
        episode_start: ArrayLike | None = None,
        deterministic: bool = True,
    ) -> tuple[NDArray, Any]:
        """stable-baselines3's ``predict``: ``(actions, state)``; ``episode_start`` (bool ``(N,)``) resets those envs.

        ``state`` is returned unchanged (the policy keeps its own per-environment state); ``deterministic``
        is accepted for compatibility (these policies are deterministic).
        """
        o = _as_numbers(observation)
        self.check_obs(o[None, :] if o.ndim == 1 else o, np.shape(observation))
        n = 1 if o.ndim == 1 else o.shape[0]
        if n != self.n_envs:
            self.reset(n)
        if episode_start is not None:
            starts = np.asarray(episode_start, dtype=bool).reshape(-1)
            if starts.shape != (n,):
                raise ValueError(f"episode_start must have shape ({n},), got {np.shape(episode_start)}")
            self._fresh |= starts
        return self.act(o), state


def lookup(registry: Mapping[str, T], name: str, what: str) -> T:
    """``registry[name]``, or a ValueError naming ``what`` and every known name (the registries' one check).

    Parameters
    ----------
    registry : mapping
        Names to factories (:data:`baselines.POLICIES`, :data:`baselines.adversaries.ADVERSARIES`,
        :data:`baselines.safety.FILTERS`).
    name : str
        The name asked for.
    what : str
        What a name is, for the message (``"policy name"``, ``"adversary"``, ``"filter"``).
    """
    try:
        return registry[name]
    except (KeyError, TypeError):
        raise ValueError(f"{what} must be one of {sorted(registry)}, got {name!r}") from None
