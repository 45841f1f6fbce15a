"""EnvConfig and the env-side validation: numpy scalars, booleans, messages that name their parameter."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import funnel_env  # noqa: F401
from funnel_env.config import EnvConfig, RewardWeights
from funnel_env.env import FunnelArmEnv
from funnel_env.vector import MAX_ARM_STEPS, FunnelArmVectorEnv


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(tracking_weight=np.float32(1.0)),
        dict(tracking_weight=np.int64(2)),
        dict(effort_weight=np.float64(0.5), ratio_clip=np.int32(3)),
        dict(u_max=np.float32(4.0), horizon=np.float32(1.5)),
        dict(substeps=np.int64(2)),
        dict(normalize_action=np.bool_(True)),
    ],
)
def test_numpy_scalars_are_accepted_where_python_numbers_are(kwargs):
    env = gym.make("FunnelArm-v0", **kwargs)
    env.reset(seed=0)
    env.step(env.action_space.sample())
    for k, v in kwargs.items():
        got = getattr(env.unwrapped.config.reward, k, None) if k in RewardWeights.__dataclass_fields__ else None
        if got is not None:
            assert got == float(v)


def test_float32_dt_is_the_value_written_not_blamed_on_horizon():
    env = FunnelArmEnv(dt=np.float32(0.01))
    assert env.dt == 0.01 and env.n_steps == 300


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        (dict(normalize_action="False"), "normalize_action"),
        (dict(terminate_on_violation="no"), "terminate_on_violation"),
        (dict(normalize_action=1), "normalize_action"),
        (dict(dt=True), "dt"),
        (dict(u_max=np.bool_(True)), "u_max"),
        (dict(horizon="3"), "horizon"),
        (dict(substeps=2.0), "substeps"),
        (dict(x0="abcd"), "x0"),
        (dict(x0={"a": 1}), "x0"),
        (dict(x0=[0, 0, 0]), "x0"),
        (dict(tracking_weight=-1.0), "tracking_weight"),
        (dict(ratio_clip=0.0), "ratio_clip"),
        (dict(bogus=1), "bogus"),
        (dict(dt=1e308), "dt"),
        (dict(dt=2.0), "dt"),
        (dict(horizon=1e308), "horizon"),
        (dict(dt=1e-9), r"dt must lie in \[1e-06, 1\] s"),
        (dict(dt=1e-6, horizon=100.0), "horizon"),
        (dict(substeps=10**6), "substeps"),
        (dict(scenario=3), "scenario"),
    ],
)
def test_bad_arguments_name_their_own_parameter(kwargs, name):
    with pytest.raises(ValueError, match=name):
        gym.make("FunnelArm-v0", **kwargs)
    with pytest.raises(ValueError, match=name):
        FunnelArmVectorEnv(2, **kwargs)


def test_config_object_builds_the_same_env_as_the_keywords():
    cfg = EnvConfig.from_kwargs("random", horizon=0.5, normalize_action=True, tracking_weight=2.0)
    a, b = FunnelArmEnv(config=cfg), FunnelArmEnv("random", horizon=0.5, normalize_action=True, tracking_weight=2.0)
    assert a.config == b.config and a.task == b.task
    oa, _ = a.reset(seed=4)
    ob, _ = b.reset(seed=4)
    assert np.array_equal(oa, ob)
    assert np.array_equal(a.step(np.array([0.3]))[0], b.step(np.array([0.3]))[0])
    v = FunnelArmVectorEnv(2, config=cfg)
    assert v.config == cfg and v.reward_weights["tracking_weight"] == 2.0
    with pytest.raises(ValueError, match="not both"):
        FunnelArmEnv(config=cfg, dt=0.02)


def test_vector_env_validates_every_seed_before_touching_state():
    venv = FunnelArmVectorEnv(4, "random")
    venv.reset(seed=0)
    with pytest.raises(ValueError, match="seed"):
        venv.reset(seed=[10, 11, -1, 13])
    assert venv.np_random_seeds == [0, 1, 2, 3]
    after_bad, _ = venv.reset()  # the generators are those of seed=0, drawn once
    fresh = FunnelArmVectorEnv(4, "random")
    fresh.reset(seed=0)
    expected, _ = fresh.reset()
    assert np.array_equal(after_bad, expected)
    for bad in (1.5, "7", [1, 2], [1, 2, 3, True], -3):
        with pytest.raises(ValueError, match="seed"):
            venv.reset(seed=bad)


def test_vector_env_rejects_complex_actions():
    venv = FunnelArmVectorEnv(2)
    venv.reset(seed=0)
    with pytest.raises(ValueError, match="complex"):
        venv.step(np.array([[1 + 1j], [0.5 + 0j]]))
    with pytest.raises(ValueError, match="one finite number"):
        FunnelArmEnv().step(np.array([1 + 1j]))


def test_vector_env_bounds_num_envs_times_substeps_up_front():
    with pytest.raises(ValueError, match=r"num_envs x substeps must be <= 1048576"):
        FunnelArmVectorEnv(10**7)
    with pytest.raises(ValueError, match="num_envs x substeps"):
        FunnelArmVectorEnv(MAX_ARM_STEPS // 2 + 1, substeps=2)
