"""Fast, batch-invariant inference of a saved stable-baselines3 agent (:class:`SB3Agent`).

The deterministic action is computed by the policy's torch modules directly (:func:`deterministic_action_net`),
in blocks of exactly :data:`BLOCK_ROWS` rows (:func:`in_blocks`), so a row's action does not depend on the batch
it came in.
"""

from __future__ import annotations

from typing import Any

import numpy as np


class SB3Agent:
    """A saved stable-baselines3 model with its observation normalisation, behind ``predict``.

    Parameters
    ----------
    model : stable_baselines3.common.base_class.BaseAlgorithm
    normalizer : stable_baselines3.common.vec_env.VecNormalize or None
        The training run's VecNormalize (its statistics, as saved in ``NAME.zip``); its own
        ``normalize_obs`` is applied to every observation. None: observations are passed unchanged.
    config : dict
        The agent's JSON metadata.
    """

    def __init__(self, model: Any, normalizer: Any = None, config: dict | None = None) -> None:
        self.model = model
        self.normalizer = normalizer
        self.config = dict(config or {})
        self._action_net: Any = None

    def evaluation_only(self) -> SB3Agent:
        """Put the policy in evaluation mode once, for an agent that is only evaluated from now on; returns it.

        stable-baselines3's ``predict`` sets the policy's training mode on every call, walking all its torch
        modules (about 40 % of an agent's step in a batched evaluation); after this call that switch is a
        no-op, and switching back to training mode raises. Deterministic actions of a batch of observations
        then skip the rest of ``predict``'s machinery too (:func:`deterministic_action_net`). The actions
        are the same, bit for bit.
        """
        policy = self.model.policy
        policy.set_training_mode(False)
        policy.set_training_mode = _stay_in_evaluation_mode
        self._action_net = deterministic_action_net(self.model)
        return self

    @property
    def obs_rms(self) -> Any:
        """VecNormalize's observation statistics (None if observations are not normalised)."""
        return None if self.normalizer is None else self.normalizer.obs_rms

    def normalize_obs(self, obs: np.ndarray) -> np.ndarray:
        """Observations as the network saw them in training (``VecNormalize.normalize_obs``)."""
        return obs if self.normalizer is None else self.normalizer.normalize_obs(obs)

    def reset(self, n_envs: int = 1) -> None:
        """Nothing to forget (the networks are feed-forward); kept for the common policy interface."""

    def predict(
        self, observation: Any, state: Any = None, episode_start: Any = None, deterministic: bool = True
    ) -> tuple[np.ndarray, Any]:
        """stable-baselines3's ``predict`` on normalised observations, batch-invariant when deterministic.

        Deterministic actions are computed on blocks of :data:`BLOCK_ROWS` observations (the last one padded),
        so an observation's action is the same bit for bit whatever the batch it comes in (:func:`in_blocks`).
        After :meth:`evaluation_only`, they come from the policy's action network called directly
        (:func:`deterministic_action_net`): the same torch operations on the same tensors as ``predict``'s, so
        the same actions bit for bit, in less time (``python -m benchmarks.bench_agents``). Stochastic actions
        and a policy that is not a standard ``MlpPolicy`` go through ``predict`` (the latter on blocks too).
        """
        obs = self.normalize_obs(np.asarray(observation, dtype=np.float64))
        shape = self.model.observation_space.shape
        if not deterministic or obs.shape[-len(shape) :] != shape or obs.ndim not in (len(shape), len(shape) + 1):
            return self.model.predict(obs, state=state, episode_start=episode_start, deterministic=deterministic)
        single = obs.ndim == len(shape)
        batch = obs[None] if single else obs
        net = self._action_net
        if net is not None:
            actions = net(batch)
        else:
            actions = in_blocks(lambda x: self.model.predict(x, deterministic=True)[0], batch)
        return (actions[0] if single else actions), None


BLOCK_ROWS = 64
"""Observations per call of an agent's network. MKL's matrix products round differently for different batch
sizes, but a row's result in a block of a fixed size does not depend on the other rows or its place (measured
for blocks of 16 to 256 rows, with and without ``MKL_CBWR=COMPATIBLE``). 64 rows: the batches of the studies
(1 to 100 episodes) take one or two calls, and a wide network (PPO's 256 x 256) does not pay for 256 rows
when it acts for one episode (``python -m benchmarks.bench_agents``)."""


def in_blocks(fn: Any, obs: np.ndarray, rows: int = BLOCK_ROWS) -> np.ndarray:
    """``fn`` (a batch -> a batch of results, row by row) on ``obs`` in blocks of exactly ``rows`` rows.

    The last block is padded with zero rows, whose results are dropped; a row's result is then the same whatever
    the batch ``obs`` it came in.
    """
    n = len(obs)
    out = []
    for i in range(0, max(n, 1), rows):
        block = obs[i : i + rows]
        k = len(block)
        if k < rows:
            block = np.concatenate([block, np.zeros((rows - k, *obs.shape[1:]), dtype=obs.dtype)])
        out.append(np.asarray(fn(block))[:k])
    return out[0] if len(out) == 1 else np.concatenate(out)


def _torch_net(policy: Any) -> Any:
    """The deterministic pre-squash action of ``policy`` as a function of a float32 batch, or None.

    As stable-baselines3 2.x computes it in ``policy._predict(obs, deterministic=True)`` for its ``MlpPolicy``
    classes with the flatten feature extractor and no gSDE: SAC ``tanh(mu(latent_pi(x)))`` (the mode of the
    squashed Gaussian), TD3 ``mu(x)`` (``mu`` ends in ``tanh``), PPO ``action_net(forward_actor(x))`` (the
    mean of the diagonal Gaussian). The flatten extractor is the identity on a batch of vectors.
    """
    import torch
    from stable_baselines3.common.distributions import DiagGaussianDistribution
    from stable_baselines3.common.policies import ActorCriticPolicy
    from stable_baselines3.common.torch_layers import FlattenExtractor
    from stable_baselines3.sac.policies import SACPolicy
    from stable_baselines3.td3.policies import TD3Policy

    if isinstance(policy, SACPolicy):
        actor = policy.actor
        if actor.use_sde or type(actor.features_extractor) is not FlattenExtractor:
            return None
        return lambda x: torch.tanh(actor.mu(actor.latent_pi(x)))
    if isinstance(policy, TD3Policy):
        td3_actor = policy.actor
        if type(td3_actor.features_extractor) is not FlattenExtractor:
            return None
        return lambda x: td3_actor.mu(x)
    if type(policy) is ActorCriticPolicy:
        extractor = policy.features_extractor if policy.share_features_extractor else policy.pi_features_extractor
        if policy.use_sde or type(policy.action_dist) is not DiagGaussianDistribution:
            return None
        if type(extractor) is not FlattenExtractor:
            return None
        return lambda x: policy.action_net(policy.mlp_extractor.forward_actor(x))
    return None


def deterministic_action_net(model: Any, probe: int = 64) -> Any:
    """``obs (n, d) -> actions (n, 1)``: ``model.predict(obs, deterministic=True)[0]`` on blocks of
    :data:`BLOCK_ROWS` rows (:func:`in_blocks`) without its overhead, or None.

    The policy's action network (:func:`_torch_net`) on ``torch.as_tensor(block).float()`` under
    ``torch.no_grad()``, followed by ``predict``'s own post-processing (``unscale_action`` for a squashed
    policy, else the clip to the action space). Before it is used it is compared with ``predict`` on the
    same blocks of ``probe`` random observations (a fixed seed): None unless every action is equal bit for
    bit (and for policies other than the standard ``MlpPolicy`` of PPO, SAC and TD3).

    Parameters
    ----------
    model : stable_baselines3.common.base_class.BaseAlgorithm
        In evaluation mode.
    probe : int
        Random observations of the check.
    """
    import torch

    policy = model.policy
    core = _torch_net(policy)
    if core is None:
        return None
    space = model.action_space
    low, high = space.low, space.high
    device = policy.device  # a property that walks the parameters: once

    def block(obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            a = core(torch.as_tensor(obs, device=device).float())
        a = a.cpu().numpy().reshape((-1, *space.shape))
        return policy.unscale_action(a) if policy.squash_output else np.clip(a, low, high)

    def net(obs: np.ndarray) -> np.ndarray:
        return in_blocks(block, obs)

    obs = np.random.default_rng(0).normal(scale=3.0, size=(probe, *model.observation_space.shape))
    try:
        a, b = net(obs), in_blocks(lambda x: model.predict(x, deterministic=True)[0], obs)
        same = a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b)
    except Exception:  # noqa: BLE001 - any surprise: keep predict
        return None
    return net if same else None


def _stay_in_evaluation_mode(mode: bool) -> None:
    if mode:
        raise RuntimeError("this agent was loaded for evaluation only (SB3Agent.evaluation_only)")
