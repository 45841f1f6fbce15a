"""The stable-baselines3 VecEnv over FunnelArmVectorEnv: DummyVecEnv semantics, SB3 wrappers, PPO/SAC."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from tests.conftest import require

require("rl")
import torch  # noqa: E402
from stable_baselines3 import PPO, SAC  # noqa: E402
from stable_baselines3.common.monitor import Monitor  # noqa: E402
from stable_baselines3.common.vec_env import DummyVecEnv, VecCheckNan, VecNormalize  # noqa: E402

import funnel_env  # noqa: E402, F401
from funnel_env.scenarios import Episode  # noqa: E402
from train.sb3_vec import FunnelArmSB3VecEnv, make_sb3_vec_env  # noqa: E402

torch.set_num_threads(1)


def test_same_observations_rewards_dones_and_infos_as_dummy_vec_env():
    n, kw = 4, dict(scenario="random", horizon=0.5)
    ours = FunnelArmSB3VecEnv(n, **kw)
    ref = DummyVecEnv([lambda: gym.make("FunnelArm-v0", **kw) for _ in range(n)])
    assert ours.seed(5) == ref.seed(5)
    assert np.abs(ours.reset() - ref.reset()).max() <= 1e-12
    assert [i.keys() for i in ours.reset_infos] == [i.keys() for i in ref.reset_infos]
    rng = np.random.default_rng(1)
    err, n_done, n_timeout = 0.0, 0, 0
    act = np.zeros((n, 1))
    for t in range(120):
        if t % 40 == 0:
            act = rng.choice([-8.0, -1.0, 1.0, 8.0], size=(n, 1))
        o1, r1, d1, i1 = ours.step(act)
        o2, r2, d2, i2 = ref.step(act)
        assert o1.flags.c_contiguous and r1.dtype == r2.dtype and d1.dtype == d2.dtype
        assert np.array_equal(d1, d2)
        err = max(err, np.abs(o1 - o2).max(), np.abs(r1 - r2).max())
        for a, b in zip(i1, i2, strict=True):
            assert a.keys() == b.keys()
            for k in a:
                err = max(err, float(np.max(np.abs(np.asarray(a[k], float) - np.asarray(b[k], float)))))
            n_timeout += a["TimeLimit.truncated"]
        n_done += d1.sum()
        for a, b in zip(ours.reset_infos, ref.reset_infos, strict=True):
            assert a.keys() == b.keys()
    assert err <= 1e-12
    assert n_done > n_timeout > 0  # terminations and time limits both happened


def test_sb3_wrappers_attributes_and_bad_inputs():
    env = VecCheckNan(VecNormalize(make_sb3_vec_env(3, seed=0, horizon=0.2)), raise_exception=True)
    obs = env.reset()
    assert obs.shape == (3, 17) and np.isfinite(obs).all()
    ended = []
    for _ in range(25):
        obs, rew, done, info = env.step(np.full((3, 1), 0.5))
        ended += [info[i] for i in np.flatnonzero(done)]
    assert len(ended) == 3 and all(i["TimeLimit.truncated"] and i["terminal_observation"].shape == (17,) for i in ended)
    with pytest.raises(ValueError):
        env.step(np.array([[0.0], [np.nan], [0.0]]))  # VecCheckNan refuses it before the env sees it
    base = FunnelArmSB3VecEnv(2, scenario="mismatch")
    base.reset()
    assert base.get_attr("dt") == [0.01, 0.01] and base.get_attr("render_mode") == [None, None]
    episodes = base.get_attr("episode")
    assert all(isinstance(e, Episode) for e in episodes) and episodes[0].plant != episodes[1].plant
    assert base.env_method("torque_to_action", 9.0, indices=[1]) == [5.0]
    assert base.env_is_wrapped(Monitor) == [False, False]
    with pytest.raises(AttributeError):
        base.get_attr("no_such_attribute")
    with pytest.raises(ValueError, match="indices"):
        base.set_attr("u_max", 3.0, indices=[0])
    with pytest.raises(ValueError, match="actions must be finite"):
        base.step(np.array([[np.nan], [0.0]]))
    with pytest.raises(ValueError, match="n_envs"):
        FunnelArmSB3VecEnv(0)
    with pytest.raises(ValueError, match="seed"):
        make_sb3_vec_env(2, seed=-1)
    with pytest.raises(ValueError, match="info_keys"):
        FunnelArmSB3VecEnv(2, info_keys=("t", "nope"))


def test_tiny_ppo_and_sac_learn_on_it():
    env = VecNormalize(make_sb3_vec_env(4, seed=0, horizon=0.3, normalize_action=True))
    model = PPO("MlpPolicy", env, n_steps=64, batch_size=64, n_epochs=1, seed=0, device="cpu")
    model.learn(256)
    assert model.num_timesteps >= 256 and len(model.ep_info_buffer) > 0  # VecMonitor saw whole episodes
    sac_env = make_sb3_vec_env(2, seed=1, horizon=0.3, normalize_action=True, info_keys=())
    sac = SAC("MlpPolicy", sac_env, learning_starts=32, batch_size=32, seed=0, device="cpu")
    sac.learn(96)
    assert sac.num_timesteps >= 96 and sac.replay_buffer.size() > 0
    action, _ = sac.predict(sac_env.reset(), deterministic=True)
    assert action.shape == (2, 1) and np.all(np.abs(action) <= 1.0)
