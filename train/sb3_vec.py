"""A stable-baselines3 ``VecEnv`` over :class:`~funnel_env.vector.FunnelArmVectorEnv`.

stable-baselines3 does not take Gymnasium vector environments; this adapter gives it the batched arms
with SB3's semantics, those of ``DummyVecEnv`` over ``FunnelArm-v0``: same-step autoreset, ``dones =
terminated | truncated``, a list of info dicts (the single environment's keys) with
``"terminal_observation"`` on the step that ended an episode and ``"TimeLimit.truncated"`` on every step,
the reset infos in ``reset_infos``, and the seeds of :meth:`seed` used at the next :meth:`reset`
(sub-env ``i`` gets ``seed + i``, as in ``DummyVecEnv``). Use :func:`make_sb3_vec_env`.

stable-baselines3 is imported here, so import this module only when it is installed (extra ``rl``).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode
from numpy.typing import NDArray
from stable_baselines3.common.vec_env import VecEnv, VecMonitor
from stable_baselines3.common.vec_env.base_vec_env import VecEnvIndices, VecEnvObs, VecEnvStepReturn

from funnel_env.vector import INFO_KEYS, FunnelArmVectorEnv, check_num_envs

__all__ = ["FunnelArmSB3VecEnv", "make_sb3_vec_env"]

_PER_ENV_ATTRS = {"episode": "episodes", "np_random_seed": "np_random_seeds"}
"""Attributes that differ per sub-env: name for one env -> name of the list on the vector env."""


class FunnelArmSB3VecEnv(VecEnv):
    """``n_envs`` FunnelArm-v0 arms as one stable-baselines3 ``VecEnv`` (see the module docstring).

    Parameters
    ----------
    n_envs : int
        Number of sub-environments, >= 1.
    info_keys : sequence of str, optional
        The per-step info keys copied into each sub-env's info dict (default: all of FunnelArm-v0's);
        ``()`` keeps only SB3's own keys, which is faster for many sub-environments.
    **env_kwargs
        Arguments of :class:`~funnel_env.vector.FunnelArmVectorEnv` (those of ``FunnelArm-v0``).

    Raises
    ------
    ValueError
        If ``n_envs`` or an environment argument is invalid, or ``info_keys`` names an unknown key.
    """

    def __init__(self, n_envs: int, info_keys: Sequence[str] = INFO_KEYS, **env_kwargs: Any) -> None:
        if "autoreset_mode" in env_kwargs or "num_envs" in env_kwargs:
            raise ValueError("env_kwargs must not set autoreset_mode or num_envs (the adapter sets them)")
        n_envs = check_num_envs(n_envs, "n_envs")
        unknown = [k for k in info_keys if k not in INFO_KEYS]
        if unknown:
            raise ValueError(f"info_keys must be a subset of {list(INFO_KEYS)}, got unknown {unknown}")
        self.venv = FunnelArmVectorEnv(n_envs, autoreset_mode=AutoresetMode.SAME_STEP, **env_kwargs)
        self.info_keys = tuple(info_keys)
        self._actions: NDArray | None = None
        super().__init__(n_envs, self.venv.single_observation_space, self.venv.single_action_space)

    # -- VecEnv API -----------------------------------------------------------------------------------
    def reset(self) -> VecEnvObs:
        """Reset every sub-env (with the seeds set by :meth:`seed`, once) and return the observations."""
        seeds = self._seeds if any(s is not None for s in self._seeds) else None
        obs, infos = self.venv.reset(seed=seeds)
        self.reset_infos = self._info_list(infos, range(self.num_envs), self.info_keys)
        self._reset_seeds()
        self._reset_options()
        return np.ascontiguousarray(obs)

    def step_async(self, actions: np.ndarray) -> None:
        """Store the actions (shape ``(n_envs, 1)`` or ``(n_envs,)``) for :meth:`step_wait`."""
        self._actions = actions

    def step_wait(self) -> VecEnvStepReturn:
        """Step all sub-envs; ended ones are reset at once (their last observation in the info)."""
        if self._actions is None:
            raise RuntimeError("step_async must be called before step_wait")
        actions, self._actions = self._actions, None
        obs, rew, term, trunc, infos = self.venv.step(actions)
        dones = term | trunc
        keys = self.info_keys
        out = self._info_list(infos, range(self.num_envs), keys)
        if dones.any():  # the top-level infos of ended sub-envs are their reset infos
            final_obs, final_info = infos["final_obs"], infos["final_info"]
            for i in np.flatnonzero(dones).tolist():
                self.reset_infos[i] = out[i]
                out[i] = {k: final_info[k][i].item() for k in keys}
                out[i]["terminal_observation"] = final_obs[i]
        for info, limit in zip(out, (trunc & ~term).tolist(), strict=True):
            info["TimeLimit.truncated"] = limit
        return np.ascontiguousarray(obs), rew.astype(np.float32), dones, out

    @staticmethod
    def _info_list(infos: dict[str, Any], idx: Sequence[int] | range, keys: Sequence[str]) -> list[dict[str, Any]]:
        if not keys:
            return [{} for _ in idx]
        cols = [infos[k].tolist() for k in keys]
        return [dict(zip(keys, row, strict=True)) for row in zip(*cols, strict=True)]

    def close(self) -> None:
        """Close the underlying vector environment."""
        self.venv.close()

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """An attribute per sub-env: ``episode`` and ``np_random_seed`` are per sub-env; others are shared.

        Shared attributes are those of :class:`~funnel_env.vector.FunnelArmVectorEnv` (``task``,
        ``scenario``, ``dt``, ``horizon``, ``u_max``, ``render_mode``, ...).
        """
        idx = list(self._get_indices(indices))
        if attr_name in _PER_ENV_ATTRS:
            values = getattr(self.venv, _PER_ENV_ATTRS[attr_name])
            return [values[i] for i in idx]
        value = getattr(self.venv, attr_name)  # AttributeError for unknown names, as SB3 expects
        return [value for _ in idx]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        """Set a shared attribute; the sub-envs share it, so ``indices`` must select all of them."""
        idx = list(self._get_indices(indices))
        if sorted(idx) != list(range(self.num_envs)):
            raise ValueError(
                f"set_attr({attr_name!r}): the sub-envs share their attributes, so indices must select all "
                f"{self.num_envs} of them, got {idx}"
            )
        setattr(self.venv, attr_name, value)

    def env_method(self, method_name: str, *method_args: Any, indices: VecEnvIndices = None, **method_kwargs: Any):
        """Call a method of the shared task (:class:`~funnel_env.env.TaskSpec`), once per selected sub-env.

        The sub-envs are rows of one batch, not objects, so only the task's methods (the same for every
        sub-env, e.g. ``torque_to_action``) can be called; anything else raises ``AttributeError``.
        """
        idx = list(self._get_indices(indices))
        method = getattr(self.venv.task, method_name, None)
        if not callable(method):
            raise AttributeError(
                f"env_method({method_name!r}): FunnelArmSB3VecEnv can only call methods of the shared task "
                f"(TaskSpec), e.g. 'torque_to_action'"
            )
        return [method(*method_args, **method_kwargs) for _ in idx]

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices: VecEnvIndices = None) -> list[bool]:
        """The sub-envs are not Gymnasium environments, so no wrapper applies: all False."""
        return [False for _ in self._get_indices(indices)]

    def get_images(self) -> Sequence[np.ndarray | None]:
        """The batched arms do not render: one None per sub-env."""
        return [None for _ in range(self.num_envs)]

    def __repr__(self) -> str:
        return f"FunnelArmSB3VecEnv(n_envs={self.num_envs}, scenario={self.venv.scenario.name!r})"


def make_sb3_vec_env(n_envs: int, seed: int | None = None, monitor: bool = True, **env_kwargs: Any) -> VecEnv:
    """The batched FunnelArm-v0 as a stable-baselines3 ``VecEnv``, for ``funnel-arm train`` with ``n_envs > 1``.

    Signature: ``make_sb3_vec_env(n_envs, seed=None, monitor=True, **env_kwargs) -> VecEnv``.

    Parameters
    ----------
    n_envs : int
        Number of sub-environments, >= 1.
    seed : int, optional
        Sub-env ``i`` is seeded with ``seed + i`` at the first ``reset()`` (as SB3's ``make_vec_env``).
    monitor : bool
        Wrap in ``VecMonitor``, so that SB3 logs episode returns and lengths (``info["episode"]``).
    **env_kwargs
        Arguments of ``FunnelArm-v0`` (``scenario``, ``dt``, ``horizon``, ``u_max``,
        ``normalize_action``, ``terminate_on_violation``, reward weights, ...) and ``info_keys`` of
        :class:`FunnelArmSB3VecEnv`.

    Returns
    -------
    VecEnv
        A :class:`FunnelArmSB3VecEnv`, wrapped in ``VecMonitor`` if ``monitor``; wrap it further (e.g.
        ``VecNormalize``) as with any SB3 ``VecEnv``.

    Raises
    ------
    ValueError
        If ``n_envs``, ``seed`` or an environment argument is invalid.
    """
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0):
        raise ValueError(f"seed must be a non-negative integer or None, got {seed!r}")
    env: VecEnv = FunnelArmSB3VecEnv(n_envs, **env_kwargs)
    if seed is not None:
        env.seed(int(seed))
    if monitor:
        env = VecMonitor(env)
    return env
