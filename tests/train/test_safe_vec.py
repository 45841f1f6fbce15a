"""SB3 side of safe RL: SafeVecEnv over train.sb3_vec and DummyVecEnv, warm-up residuals, zero-initialised agents."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from tests.conftest import require

require("rl")
import torch  # noqa: E402
from stable_baselines3 import PPO, SAC, TD3  # noqa: E402
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize  # noqa: E402

import funnel_env  # noqa: E402, F401
from baselines.safety import Shield  # noqa: E402
from funnel_env.env import FunnelArmEnv  # noqa: E402
from train.safe_vec import SafeVecEnv, zero_init_action_output  # noqa: E402
from train.sb3_vec import make_sb3_vec_env  # noqa: E402

torch.set_num_threads(1)
KW = dict(scenario="random", horizon=0.5, normalize_action=True)


@pytest.mark.slow
def test_same_shielded_steps_on_the_batched_adapter_and_dummy_vec_env():
    n = 3
    ours = SafeVecEnv(make_sb3_vec_env(n, seed=5, monitor=False, **KW), residual="funnel-lin", filter_name="predictive")
    ref = SafeVecEnv(
        DummyVecEnv([lambda: gym.make("FunnelArm-v0", **KW) for _ in range(n)]),
        residual="funnel-lin",
        filter_name="predictive",
    )
    ref.seed(5)
    assert ours.action_space == gym.spaces.Box(-1.0, 1.0, (1,), np.float64)
    o1, o2 = ours.reset(), ref.reset()
    assert np.abs(o1 - o2).max() <= 1e-12
    rng = np.random.default_rng(0)
    n_done = 0
    for _ in range(120):  # several episodes of 50 steps: autoresets on both
        a = rng.uniform(-1, 1, (n, 1))
        o1, r1, d1, i1 = ours.step(a)
        o2, r2, d2, i2 = ref.step(a)
        assert np.abs(o1 - o2).max() <= 1e-12 and np.array_equal(d1, d2)
        for x, y in zip(i1, i2, strict=True):
            for key in ("u_agent", "u_applied", "u_base", "intervened", "filter_intervened", "filter_reason"):
                assert x[key] == pytest.approx(y[key], abs=1e-12), key
            assert x["u_applied"] == pytest.approx(x["u"], abs=1e-12)
        n_done += d1.sum()
    assert n_done >= 2 * n


def test_sac_warm_up_actions_are_residuals_and_zero_init_starts_from_the_base():
    venv = SafeVecEnv(make_sb3_vec_env(2, seed=0, **KW), residual="funnel-lin", residual_bound=1.0)
    model = SAC(
        "MlpPolicy",
        venv,
        learning_starts=40,
        batch_size=16,
        train_freq=1,
        gradient_steps=1,
        seed=0,
        policy_kwargs=dict(net_arch=[16, 16]),
    )
    seen = []

    orig = venv.step_wait

    def spy():
        out = orig()
        seen.extend((i["u_applied"] - i["u_base"]) for i in out[3])
        return out

    venv.step_wait = spy
    model.learn(40)
    res = np.array(seen)
    assert np.all(np.abs(res) <= 1.0 + 1e-12) and res.std() > 0.2  # uniform residuals in [-1, 1] N m
    layer = zero_init_action_output(model)
    assert float(layer.weight.detach().abs().sum()) == 0.0
    obs = venv.reset()
    act, _ = model.predict(obs, deterministic=True)
    np.testing.assert_allclose(act, 0.0, atol=1e-7)


@pytest.mark.parametrize("algo", [PPO, TD3])
def test_zero_init_of_ppo_and_td3(algo):
    venv = SafeVecEnv(make_sb3_vec_env(1, seed=0, **KW), residual="funnel-lin")
    model = algo("MlpPolicy", venv, seed=0, policy_kwargs=dict(net_arch=[8]))
    zero_init_action_output(model)
    obs = venv.reset()
    act, _ = model.predict(obs, deterministic=True)
    np.testing.assert_allclose(act, 0.0, atol=1e-7)
    if algo is TD3:
        for p, q in zip(model.actor.parameters(), model.actor_target.parameters(), strict=True):
            assert torch.equal(p, q)


def test_bad_input():
    with pytest.raises(ValueError, match="VecNormalize"):
        SafeVecEnv(VecNormalize(make_sb3_vec_env(1, **KW)), filter_name="predictive")
    with pytest.raises(ValueError, match="dt"):
        shield = Shield(FunnelArmEnv(**KW).task, safety_filter="predictive")
        SafeVecEnv(make_sb3_vec_env(1, dt=0.02, **KW), shield=shield)
    with pytest.raises(ValueError, match="residual_bound"):
        SafeVecEnv(make_sb3_vec_env(1, **KW), residual="funnel-lin", residual_bound=-2.0)
    with pytest.raises(ValueError, match="model"):
        zero_init_action_output(object())
