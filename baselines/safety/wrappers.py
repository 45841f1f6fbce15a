"""Residual policies and safety filters as wrappers of FunnelArm-v0 and of the batched vector env.

Both take a :class:`~baselines.safety.spec.SafetySpec` or a built :class:`~baselines.safety.shield.Shield`
(``shield``), or the fields of a spec as keywords (``residual``, ``residual_bound``, ``filter_name`` and
the filter's keyword arguments), and add the shield's keys to ``info`` (:mod:`baselines.safety.shield`:
``u_agent``, ``u_applied``, ``intervened``, ...)::

    import gymnasium as gym, funnel_env
    from baselines.safety.wrappers import SafeActionWrapper
    env = SafeActionWrapper(gym.make("FunnelArm-v0"), residual="funnel-lin", residual_bound=2.0,
                            filter_name="predictive")
    obs, info = env.reset(seed=0)
    obs, r, term, trunc, info = env.step(env.action_space.sample())   # a residual in [-1, 1]

With a residual the action space is ``Box(-1, 1)``; without, the environment's. If the environment
already reports ``u_applied`` (the torque that acted, with imperfections), that value moves to
``u_acted`` and ``u_applied`` is the shield's torque.
"""

from __future__ import annotations

import time
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv, VectorWrapper
from numpy.typing import NDArray

from baselines.safety.shield import Shield
from baselines.safety.spec import SafetySpec
from funnel_env.env import TaskSpec

__all__ = ["SafeActionWrapper", "SafeVectorEnv", "resolve_shield"]


def resolve_shield(
    task: TaskSpec,
    substeps: int | None,
    shield: Shield | SafetySpec | None = None,
    residual: str | None = None,
    residual_bound: float | None = None,
    filter_name: str | None = None,
    **filter_kwargs: Any,
) -> Shield:
    """The shield of a wrapper: ``shield`` (a built one checked against the task, ValueError naming ``dt`` ...;
    a spec built) or the :class:`~baselines.safety.spec.SafetySpec` of the keywords, built."""
    if shield is None:
        return SafetySpec(residual, residual_bound, filter_name, filter_kwargs).build_shield(task, substeps)
    if residual is not None or residual_bound is not None or filter_name is not None or filter_kwargs:
        raise ValueError("pass either shield or residual/filter arguments, not both")
    if isinstance(shield, SafetySpec):
        return shield.build_shield(task, substeps)
    if not isinstance(shield, Shield):
        hint = f" (a filter by name: filter_name={shield!r})" if isinstance(shield, str) else ""
        raise ValueError(f"shield must be a baselines.safety.Shield or SafetySpec, got {type(shield).__name__}{hint}")
    shield.check_env(task, substeps)
    return shield


def _merge_u_applied(info: dict[str, Any]) -> None:
    if "u_applied" in info:
        info["u_acted"] = info.pop("u_applied")


class SafeActionWrapper(gym.Wrapper):
    """FunnelArm-v0 behind a residual and/or a safety filter (one sub-environment of the batched shield).

    Parameters
    ----------
    env : gym.Env
        A FunnelArm-v0 environment (``env.unwrapped.task`` is read).
    shield : Shield or SafetySpec, optional
        A built shield (checked against the env: a filter built for another ``dt`` is a ValueError) or a spec.
    residual, residual_bound, filter_name, **filter_kwargs
        The fields of a :class:`~baselines.safety.spec.SafetySpec` (when ``shield`` is None).
    """

    def __init__(
        self,
        env: gym.Env,
        shield: Shield | SafetySpec | None = None,
        residual: str | None = None,
        residual_bound: float | None = None,
        filter_name: str | None = None,
        **filter_kwargs: Any,
    ) -> None:
        super().__init__(env)
        base: Any = env.unwrapped  # a FunnelArmEnv: its task and substeps
        self.shield = resolve_shield(
            base.task, getattr(base, "substeps", None), shield, residual, residual_bound, filter_name, **filter_kwargs
        )
        self.action_space = self.shield.action_space
        self._obs: NDArray | None = None

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[NDArray, dict]:
        """Reset the env and the residual's base policy."""
        obs, info = self.env.reset(seed=seed, options=options)
        self.shield.reset(1)
        self._obs = np.asarray(obs, dtype=float)
        return obs, info

    def step(self, action: Any) -> tuple[NDArray, Any, bool, bool, dict]:
        """Map the agent's action through the shield, step the env, add the shield's info."""
        if self._obs is None:
            raise RuntimeError("call reset() before step()")
        env_action, extra = self.shield(self._obs[None, :], np.reshape(np.asarray(action, dtype=float), (1, -1)))
        obs, reward, terminated, truncated, info = self.env.step(env_action[0])
        _merge_u_applied(info)
        for key, v in extra.items():
            info[key] = v[0].item() if isinstance(v[0], np.generic) else v[0]
        self._obs = np.asarray(obs, dtype=float)
        return obs, reward, terminated, truncated, info


class SafeVectorEnv(VectorWrapper):
    """The batched vector env (:class:`~funnel_env.vector.FunnelArmVectorEnv`) behind a residual and/or a filter.

    One shield call per step for all sub-environments (one row each); infos get the shield's keys as
    arrays with ``_key`` masks. In next-step autoreset mode the step that resets a sub-environment
    ignores its action: there the shield's keys are masked out (``_key`` False, values 0).

    Parameters
    ----------
    env : VectorEnv
        A FunnelArmVectorEnv (its ``task`` and ``substeps`` are read).
    shield, residual, residual_bound, filter_name, **filter_kwargs
        As :class:`SafeActionWrapper`.

    Attributes
    ----------
    shield_cpu_ns : int
        The CPU time (``time.process_time_ns``) of the last step's shield call, for the whole batch: the cost
        per step of the residual's base policy and the filter.
    """

    def __init__(
        self,
        env: VectorEnv,
        shield: Shield | SafetySpec | None = None,
        residual: str | None = None,
        residual_bound: float | None = None,
        filter_name: str | None = None,
        **filter_kwargs: Any,
    ) -> None:
        super().__init__(env)
        task = getattr(env, "task", None)
        if task is None:
            task = env.get_attr("task")[0]  # type: ignore[attr-defined]  # SyncVectorEnv / AsyncVectorEnv
        self.shield = resolve_shield(
            task, getattr(env, "substeps", None), shield, residual, residual_bound, filter_name, **filter_kwargs
        )
        self.single_action_space = self.shield.action_space
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, self.num_envs)
        self._next_step = env.metadata.get("autoreset_mode", AutoresetMode.NEXT_STEP) is AutoresetMode.NEXT_STEP
        self._obs: NDArray | None = None
        self._ignored = np.zeros(self.num_envs, dtype=bool)
        self._starts = np.ones(self.num_envs, dtype=bool)
        self.shield_cpu_ns = 0

    def reset(self, *, seed: Any = None, options: dict[str, Any] | None = None) -> tuple[NDArray, dict]:
        """Reset (all or the masked sub-envs) and the residual's base policy for them."""
        obs, info = self.env.reset(seed=seed, options=options)
        mask = None if options is None else options.get("reset_mask")
        if mask is None:
            self.shield.reset(self.num_envs)
            self._starts[:] = True
            self._ignored[:] = False
        else:
            self._starts |= np.asarray(mask, dtype=bool)
            self._ignored &= ~np.asarray(mask, dtype=bool)
        self._obs = np.asarray(obs, dtype=float)
        return obs, info

    def step(self, actions: Any) -> tuple[NDArray, NDArray, NDArray, NDArray, dict]:
        """Map the actions through the shield (one batched call), step, add the shield's info arrays."""
        if self._obs is None:
            raise RuntimeError("call reset() before step()")
        c0 = time.process_time_ns()
        acts, extra = self.shield(self._obs, actions, episode_start=self._starts)
        self.shield_cpu_ns = time.process_time_ns() - c0
        obs, rew, term, trunc, infos = self.env.step(acts)
        _merge_u_applied(infos)
        if "_u_applied" in infos:
            infos["_u_acted"] = infos.pop("_u_applied")
        valid = ~self._ignored
        for key, v in extra.items():
            if not valid.all():
                v = v.copy()
                v[~valid] = 0 if v.dtype != object else ""
            infos[key], infos["_" + key] = v, valid.copy()
        done = np.asarray(term) | np.asarray(trunc)
        if self._next_step:
            self._starts = self._ignored  # reset during this step: they now hold first observations
            self._ignored = done  # the next step resets these and ignores their actions
        else:
            self._starts = done
        self._obs = np.asarray(obs, dtype=float)
        return obs, rew, term, trunc, infos
