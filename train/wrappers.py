"""The training configuration of FunnelArm-v0 as a wrapper, so that rl-baselines3-zoo can use it too.

Zoo's hyperparameter files cannot pass keyword arguments to ``gym.make``, only wrappers. The
``env_wrapper`` entry ``train.wrappers.FunnelArmTraining: {terminate_on_violation: True, ...}`` therefore
re-creates the environment with those keyword arguments merged into the ones it was made with.
``funnel-arm train`` reads the same entry and passes the keyword arguments to the environment directly.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym

__all__ = ["FunnelArmTraining", "TRAINING_DEFAULTS"]

TRAINING_DEFAULTS: dict[str, Any] = {"normalize_action": True}
"""Environment keyword arguments every training run uses unless the hyperparameters say otherwise."""


class FunnelArmTraining(gym.Wrapper):
    """Re-create a FunnelArm-v0 environment with extra keyword arguments.

    Parameters
    ----------
    env : gym.Env
        A FunnelArm-v0 environment made by ``gym.make`` (its ``spec.kwargs`` are kept).
    residual, residual_bound, filter : optional
        A residual on a scripted policy and/or a safety filter (as ``funnel-arm train --residual ...
        --filter ...``; :class:`baselines.safety.wrappers.SafeActionWrapper`), so that a zoo hyperparameter file
        reproduces a safe run: ``env_wrapper: [{train.wrappers.FunnelArmTraining: {residual: funnel-lin,
        filter: predictive}}]``.
    **env_kwargs
        Keyword arguments of :class:`funnel_env.env.FunnelArmEnv` (e.g. ``terminate_on_violation``,
        ``tracking_weight``); merged over :data:`TRAINING_DEFAULTS` and the original ones.
    """

    def __init__(
        self,
        env: gym.Env,
        residual: str | None = None,
        residual_bound: float | None = None,
        filter: str | None = None,  # noqa: A002 - the flag's name
        **env_kwargs: Any,
    ) -> None:
        from funnel_env.env import FunnelArmEnv
        from train.config import check_safety, shield_kwargs

        base = dict(env.spec.kwargs) if env.spec is not None else {}
        env.close()
        inner: gym.Env = FunnelArmEnv(**{**TRAINING_DEFAULTS, **base, **env_kwargs})
        safety = check_safety(residual, residual_bound, filter)
        if safety:
            from baselines.safety.wrappers import SafeActionWrapper

            inner = SafeActionWrapper(inner, **shield_kwargs(safety))
        super().__init__(inner)
