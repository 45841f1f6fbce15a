"""Residual policies and safety filters for stable-baselines3: a ``VecEnvWrapper`` and a zero-residual start.

:class:`SafeVecEnv` puts a :class:`baselines.safety.Shield` (residual and/or filter) between an SB3 agent
and a FunnelArm-v0 ``VecEnv`` (``train.sb3_vec.make_sb3_vec_env`` or a ``DummyVecEnv`` of
``gym.make("FunnelArm-v0")``). It lives on the environment side, so every action the algorithm sends
passes through it: PPO's rollouts (which call the policy directly, not ``predict``) and the uniformly
random warm-up of SAC/TD3 before ``learning_starts`` (sampled from the wrapper's action space: with a
residual, ``Box(-1, 1)``, so the warm-up actions are random residuals on the base controller)::

    from stable_baselines3 import SAC
    from train.sb3_vec import make_sb3_vec_env
    from train.safe_vec import SafeVecEnv, zero_init_action_output

    venv = SafeVecEnv(make_sb3_vec_env(4, seed=0, normalize_action=True),
                      residual="funnel-lin", residual_bound=2.0, filter_name="predictive")
    model = SAC("MlpPolicy", venv, learning_starts=0)
    zero_init_action_output(model)   # the agent starts from a zero residual: (23) itself
    model.learn(10_000)

Put ``VecNormalize`` *outside* (``VecNormalize(SafeVecEnv(...))``): the shield needs the raw observation.
Each step's info dict gets the shield's keys (:mod:`baselines.safety`) as plain Python values.

With ``intervention_penalty=w > 0`` the reward of each step is lowered by ``w |u_applied - u_agent| / u_max``,
the torque the shield changed (the residual's bound and the filter's replacement), so an off-policy agent, whose
buffer holds the action it proposed, learns what a replaced action costs instead of the value of the torque
that replaced it. The info dict then holds ``intervention_penalty``, the amount taken off.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper, VecNormalize
from stable_baselines3.common.vec_env.base_vec_env import VecEnvObs, VecEnvStepReturn

from baselines.safety import SafetySpec, Shield
from baselines.safety.wrappers import resolve_shield
from train.config import check_intervention_penalty

__all__ = ["SafeVecEnv", "zero_init_action_output"]


class SafeVecEnv(VecEnvWrapper):
    """An SB3 ``VecEnv`` of FunnelArm-v0 behind a residual and/or a safety filter.

    Parameters
    ----------
    venv : VecEnv
        FunnelArm-v0 sub-environments with raw observations (no ``VecNormalize`` inside).
    shield : Shield or SafetySpec, optional
        A built shield (checked against the env's task: another ``dt`` is a ValueError naming dt) or a spec.
    residual, residual_bound, filter_name, **filter_kwargs
        The fields of a :class:`~baselines.safety.SafetySpec` (when ``shield`` is None).
    intervention_penalty : float
        ``w`` of the reward's intervention term (module docstring), finite and in [0,
        :data:`train.config.MAX_INTERVENTION_PENALTY`]; 0 (the default) leaves the reward as it is.

    Raises
    ------
    ValueError
        ``venv`` normalises observations, or a shield argument or ``intervention_penalty`` is invalid.
    """

    def __init__(
        self,
        venv: VecEnv,
        shield: Shield | SafetySpec | None = None,
        residual: str | None = None,
        residual_bound: float | None = None,
        filter_name: str | None = None,
        intervention_penalty: float = 0.0,
        **filter_kwargs: Any,
    ) -> None:
        self.intervention_penalty = check_intervention_penalty(intervention_penalty)
        v: Any = venv
        while v is not None:
            if isinstance(v, VecNormalize):
                raise ValueError("venv: wrap VecNormalize outside SafeVecEnv (the shield needs raw observations)")
            v = getattr(v, "venv", None)
        task = venv.get_attr("task", [0])[0]
        try:
            substeps = venv.get_attr("substeps", [0])[0]
        except AttributeError:
            substeps = None
        sh = resolve_shield(task, substeps, shield, residual, residual_bound, filter_name, **filter_kwargs)
        super().__init__(venv, action_space=sh.action_space)
        self.shield = sh
        self._obs: np.ndarray | None = None
        self._extra: dict[str, np.ndarray] = {}
        self._starts = np.ones(self.num_envs, dtype=bool)

    def reset(self) -> VecEnvObs:
        """Reset every sub-env and the residual's base policy."""
        obs = self.venv.reset()
        self.shield.reset(self.num_envs)
        self._starts[:] = True
        self._obs = np.asarray(obs, dtype=float)
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        """Map the agent's actions through the shield (one batched call) and pass them on."""
        if self._obs is None:
            raise RuntimeError("call reset() before step()")
        env_actions, self._extra = self.shield(self._obs, actions, episode_start=self._starts)
        self.venv.step_async(env_actions.astype(self.venv.action_space.dtype, copy=False))

    def step_wait(self) -> VecEnvStepReturn:
        """Step; each info dict gets the shield's keys for the step it made (also on the step that ended an episode)."""
        obs, rew, dones, infos = self.venv.step_wait()
        if self.intervention_penalty:
            u_max = self.shield.task.u_max
            cut = self.intervention_penalty * np.abs(self._extra["u_applied"] - self._extra["u_agent"]) / u_max
            rew = rew - cut.astype(rew.dtype, copy=False)
            self._extra = {**self._extra, "intervention_penalty": cut}
        cols = {k: v.tolist() for k, v in self._extra.items()}
        for i, info in enumerate(infos):
            if "u_applied" in info:
                info["u_acted"] = info.pop("u_applied")
            for k, col in cols.items():
                info[k] = col[i]
        self._starts = np.asarray(dones, dtype=bool).copy()
        self._obs = np.asarray(obs, dtype=float)
        return obs, rew, dones, infos


def zero_init_action_output(model: Any) -> Any:
    """Zero the weights and bias of the layer that outputs the action mean, so the agent starts at a = 0.

    With a residual, a = 0 is the base controller itself (``u = u_base``): the agent starts from (23) and
    learns a correction. The layer is

    * SAC: ``model.actor.mu`` (the mean before tanh; the log-std head is left, so exploration is kept);
    * TD3 / DDPG: the last ``Linear`` of ``model.actor.mu`` (before tanh), copied into ``actor_target``;
    * PPO / A2C: ``model.policy.action_net`` (the Gaussian mean; ``log_std`` is left).

    Call it after building the model and before ``learn`` (a loaded model keeps its weights). SAC/TD3's
    random warm-up before ``learning_starts`` does not use the actor: set ``learning_starts=0`` to start
    from the zero residual at once, or keep it and the warm-up explores random residuals.

    Parameters
    ----------
    model : stable_baselines3 model
        SAC, TD3, DDPG, PPO or A2C (or anything with one of those attributes).

    Returns
    -------
    torch.nn.Linear
        The layer that was zeroed.

    Raises
    ------
    ValueError
        If no action output layer is found.
    """
    import torch

    layer = None
    actor = getattr(model, "actor", None)
    mu = getattr(actor, "mu", None)
    if isinstance(mu, torch.nn.Linear):  # SAC
        layer = mu
    elif isinstance(mu, torch.nn.Sequential):  # TD3, DDPG
        linears = [m for m in mu if isinstance(m, torch.nn.Linear)]
        layer = linears[-1] if linears else None
    elif isinstance(getattr(getattr(model, "policy", None), "action_net", None), torch.nn.Linear):  # PPO, A2C
        layer = model.policy.action_net
    if layer is None:
        raise ValueError(
            f"model: no action output layer found on {type(model).__name__} (supported: SAC, TD3, DDPG, PPO, A2C)"
        )
    with torch.no_grad():
        layer.weight.zero_()
        if layer.bias is not None:
            layer.bias.zero_()
    target = getattr(model, "actor_target", None)
    if target is not None and actor is not None:
        target.load_state_dict(actor.state_dict())
    return layer
