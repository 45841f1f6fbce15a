"""Fuzz FunnelArm-v0 and FunnelArmVectorEnv (hypothesis): keyword arguments, seeds and actions.

Every case ends in success or a clean ``ValueError``, never another exception; a rejected action or
seed leaves the environment usable (the next valid step succeeds). Cases are cheap: a few steps, short
horizons, small ``num_envs`` (or values that fail validation before anything is allocated).
"""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import funnel_env  # noqa: F401
from funnel_env.vector import FunnelArmVectorEnv

pytestmark = pytest.mark.slow  # most tests of this file take more than a few seconds

FUZZ = {"deadline": None, "suppress_health_check": [HealthCheck.too_slow]}

WEIRD = st.sampled_from(
    [None, True, False, 0, -1, 1.5, float("nan"), float("inf"), -float("inf"), 1e308, "abc", "1", "", [1], {}, 1j]
)
NUMBERS = st.one_of(
    st.floats(0.001, 10.0),
    st.integers(0, 5),
    st.sampled_from([np.float32(0.5), np.float64(2.0), np.int64(2), np.int32(1)]),
)


def _kw(good: st.SearchStrategy, bad: st.SearchStrategy = WEIRD) -> st.SearchStrategy:
    return st.one_of(good, good, good, bad)


KWARGS = st.fixed_dictionaries(
    {},
    optional={
        "scenario": _kw(st.sampled_from(["paper", "random", "mismatch", "long"]), st.sampled_from(["moon", 3, None])),
        "dt": _kw(st.sampled_from([0.01, 0.02, 0.005, np.float32(0.01), np.float64(0.02)])),
        "horizon": _kw(st.sampled_from([0.1, 0.2, 0.06, 0.04, 0.015, np.float64(0.1)])),
        "u_max": _kw(st.sampled_from([5.0, 1.0, 10, np.float32(2.0)])),
        "substeps": _kw(st.sampled_from([None, 1, 2, 3, np.int64(2)])),
        "normalize_action": _kw(st.sampled_from([True, False, np.bool_(True)]), st.sampled_from(["False", "no", 1, 0])),
        "terminate_on_violation": _kw(st.booleans(), st.sampled_from(["yes", 2, None])),
        "x0": _kw(
            st.sampled_from([None, (0.0, 0.0, 0.0, 0.0), [0.1, -0.1, 0.0, 0.0], np.zeros(4)]),
            st.sampled_from(["abcd", {"a": 1}, [0, 0], [np.nan] * 4, (0, 0, 0, "x"), [[0, 0, 0, 0]], [0, 3.0, 0, 0]]),
        ),
        "alive_bonus": _kw(NUMBERS),
        "tracking_weight": _kw(NUMBERS),
        "effort_weight": _kw(NUMBERS),
        "ratio_clip": _kw(NUMBERS),
        "termination_penalty": _kw(NUMBERS),
        "imperfections": _kw(
            st.sampled_from(
                [None, {"obs_noise_std": 0.01}, {"input_delay": 1}, {"actuator_gain": 0.5}, {"torque_noise_std": 0.1}]
                + [{"plant_scale": {"m": 1.2}}, {"disturbance_scale": 0.0}]
            ),
            st.sampled_from(
                [{"input_delay": -1}, {"actuator_gain": 3}, {"plant_scale": {"q": 1}}, {"nope": 1}, "noisy", 5]
            ),
        ),
    },
)

SEEDS = st.one_of(
    st.none(),
    st.integers(0, 2**40),
    st.sampled_from([-1, 1.5, "7", True, np.int64(3), np.uint32(4), [1], 2**70]),
)


def _action_values() -> st.SearchStrategy:
    return st.one_of(
        st.floats(-10, 10),
        st.sampled_from([float("nan"), float("inf"), -float("inf"), 1e308, 1j, 0]),
    )


ACTIONS = st.one_of(
    _action_values().map(lambda v: np.array([v])),
    _action_values().map(lambda v: np.array(v)),
    _action_values().map(lambda v: [v]),
    st.sampled_from([None, "x", [1.0, 2.0], [[0.5]], np.zeros((1, 1)), np.zeros(0), np.array(["a"])]),
)


def _clean(call, *args, accept: tuple[type[Exception], ...] = (ValueError,), **kwargs):
    """``(True, result)`` on success, ``(False, None)`` on a ValueError; anything else propagates."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return True, call(*args, **kwargs)
    except accept:
        return False, None


# FunnelArm-v0's reset checks its seed itself (gymnasium.Env.reset would raise gymnasium.error.Error).
_RESET_ERRORS = (ValueError,)


@settings(max_examples=300, **FUZZ)
@given(kwargs=KWARGS, seed=SEEDS, actions=st.lists(ACTIONS, min_size=1, max_size=4))
def test_fuzz_single_env(kwargs, seed, actions):
    # without gymnasium's passive checker, whose state breaks when the first reset raises (pinned below)
    ok, env = _clean(gym.make, "FunnelArm-v0", disable_env_checker=True, **kwargs)
    if not ok:
        return
    ok, _ = _clean(env.reset, seed=seed, accept=_RESET_ERRORS)
    if not ok:
        env.reset(seed=0)
    for a in actions:
        ok, out = _clean(env.step, a)
        if ok and (out[2] or out[3]):
            env.reset()
    _, _, term, trunc, _ = env.step(np.zeros(1))  # still usable after every rejected input
    assert isinstance(term, bool) and isinstance(trunc, bool)
    env.close()


NUM_ENVS = st.one_of(st.integers(1, 4), st.sampled_from([0, -1, 1.5, True, "2", np.int64(2), 10**7]))


def _vector_actions(n: int) -> st.SearchStrategy:
    vals = _action_values()
    return st.one_of(
        st.lists(vals, min_size=n, max_size=n).map(lambda v: np.array(v).reshape(n, 1)),
        st.lists(vals, min_size=n, max_size=n).map(np.array),
        st.lists(vals, min_size=0, max_size=n + 2).map(np.array),
        st.sampled_from([None, "x", np.zeros((n, 2)), np.zeros((n, 1, 1)), np.zeros(())]),
    )


def _vector_seeds(n: int) -> st.SearchStrategy:
    return st.one_of(
        SEEDS,
        st.lists(st.one_of(st.none(), st.integers(0, 100), st.sampled_from([-1, 1.5])), min_size=0, max_size=n + 1),
    )


@settings(max_examples=250, **FUZZ)
@given(
    num_envs=NUM_ENVS,
    kwargs=KWARGS,
    data=st.data(),
)
def test_fuzz_vector_env(num_envs, kwargs, data):
    ok, env = _clean(FunnelArmVectorEnv, num_envs, **kwargs)
    if not ok:
        return
    n = env.num_envs
    reference = FunnelArmVectorEnv(n, **kwargs)
    seed = data.draw(_vector_seeds(n), label="seed")
    ok, _ = _clean(env.reset, seed=seed)
    if not ok:  # a rejected seed changed nothing: the same episodes as an env that never saw it
        env.reset(seed=0)
        reference.reset(seed=0)
        obs, _, _, _, _ = env.step(np.zeros((n, 1)))
        ref, _, _, _, _ = reference.step(np.zeros((n, 1)))
        np.testing.assert_array_equal(obs, ref)
    for _ in range(data.draw(st.integers(1, 3), label="steps")):
        _clean(env.step, data.draw(_vector_actions(n), label="actions"))
    obs, rew, term, trunc, _ = env.step(np.zeros((n, 1)))  # still usable
    assert obs.shape == (n, 17) and rew.shape == term.shape == trunc.shape == (n,)
    env.close()
    reference.close()


@pytest.mark.parametrize("seed", [-1, 1.5, "7", [1], True])
def test_single_env_bad_seed_is_a_value_error(seed):
    env = gym.make("FunnelArm-v0")
    with pytest.raises(ValueError, match="seed"):
        env.reset(seed=seed)


def test_single_env_numpy_integer_seed_is_accepted():
    env = gym.make("FunnelArm-v0")
    a, _ = env.reset(seed=np.int64(3))
    b, _ = gym.make("FunnelArm-v0").reset(seed=3)
    np.testing.assert_array_equal(a, b)


@pytest.mark.xfail(strict=True, reason="gymnasium 1.x PassiveEnvChecker: after a first reset that raised, step fails")
def test_env_usable_after_a_rejected_first_reset():
    env = gym.make("FunnelArm-v0")
    with pytest.raises((ValueError, gym.error.Error)):
        env.reset(seed=-1)
    env.reset(seed=0)
    env.step(np.zeros(1))  # TypeError inside gymnasium's env checker
