"""Imperfections (funnel_env.imperfections) in FunnelArm-v0 and the vector env, both backends."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import funnel_env  # noqa: F401
from funnel_env.env import FunnelArmEnv
from funnel_env.imperfections import Imperfections
from funnel_env.vector import INFO_KEYS, FunnelArmVectorEnv

try:
    import numba  # noqa: F401

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover - numba is in the dev extra
    HAVE_NUMBA = False

NEEDS_NUMBA = pytest.mark.skipif(not HAVE_NUMBA, reason="needs the fast extra (numba): pip install 'funnel-arm[fast]'")
BACKENDS = ["numpy", pytest.param("numba", marks=NEEDS_NUMBA)]

NEW = [
    dict(obs_noise_std=(0.01, 0.02, 0.1, 0.2)),
    dict(input_delay=3),
    dict(actuator_gain=0.4),
    dict(actuator_gain=1.7, input_delay=1),
    dict(torque_noise_std=0.5),
    dict(plant_scale={"m": 1.2, "d": 0.7}),
    dict(plant_scale={"l": 0.9}),
    dict(disturbance_scale=3.0),
    dict(obs_noise_std=0.01, input_delay=2, actuator_gain=0.8, torque_noise_std=0.3, disturbance_scale=0.5),
]


def _run_single(env, seed, actions):
    out = [env.reset(seed=seed)]
    for a in actions:
        out.append(env.step(a))
    return out


def _same(a, b) -> bool:
    return np.array_equal(np.asarray(a, dtype=float), np.asarray(b, dtype=float), equal_nan=True)


@pytest.mark.parametrize("scenario", ["paper", "random", "mismatch"])
def test_neutral_imperfections_are_todays_env_bit_for_bit(scenario):
    rng = np.random.default_rng(3)
    acts = rng.uniform(-3, 3, (300, 1))
    plain = _run_single(FunnelArmEnv(scenario), 7, acts)
    for neutral in (Imperfections(), {"obs_noise_std": 0.0, "input_delay": 0, "actuator_gain": 1.0}):
        env = FunnelArmEnv(scenario, imperfections=neutral)
        assert env.imperfections.neutral
        other = _run_single(env, 7, acts)
        for x, y in zip(plain, other, strict=True):
            for u, v in zip(x, y, strict=True):
                if isinstance(u, dict):
                    assert u == v
                else:
                    assert _same(u, v)


@pytest.mark.parametrize("backend", BACKENDS)
def test_neutral_imperfections_leave_the_vector_env_unchanged(backend):
    rng = np.random.default_rng(4)
    acts = rng.uniform(-8, 8, (200, 3, 1))
    a, b = (FunnelArmVectorEnv(3, "random", backend=backend, imperfections=i) for i in (None, Imperfections()))
    oa, _ = a.reset(seed=1)
    ob, _ = b.reset(seed=1)
    assert _same(oa, ob)
    for act in acts:
        ra, rb = a.step(act), b.step(act)
        for x, y in zip(ra[:4], rb[:4], strict=True):
            assert _same(x, y)
        assert set(ra[4]) == set(rb[4])


@pytest.mark.parametrize("imp", NEW, ids=[",".join(d) for d in NEW])
@pytest.mark.parametrize("backend", BACKENDS)
def test_vector_env_equals_funnelarm_v0_for_every_imperfection(imp, backend):
    n, steps = 4, 160
    kw = dict(scenario="random", horizon=0.6, imperfections=imp)
    venv = FunnelArmVectorEnv(n, backend=backend, **kw)
    envs = [FunnelArmEnv(**kw) for _ in range(n)]
    seeds = [21 + 3 * i for i in range(n)]
    obs, info = venv.reset(seed=seeds)
    keys = INFO_KEYS + (("u_applied",) if venv.imperfections.actuator else ())
    err = 0.0
    for i, (e, s) in enumerate(zip(envs, seeds, strict=True)):
        o, inf = e.reset(seed=s)
        err = max(err, np.max(np.abs(obs[i] - o)))
        for k in keys:
            err = max(err, abs(float(info[k][i]) - float(inf[k])))
    rng = np.random.default_rng(0)
    acts = np.repeat(rng.choice([-6.0, -1.0, 1.0, 6.0], (steps // 40 + 1, n)), 40, axis=0)[:steps, :, None]
    done = [False] * n
    ends = 0
    for a in acts:
        obs, rew, term, trunc, info = venv.step(a)
        for i, e in enumerate(envs):
            if done[i]:
                o, inf = e.reset()
                r, te, tr, done[i] = 0.0, False, False, False
            else:
                o, r, te, tr, inf = e.step(a[i])
                done[i] = te or tr
                ends += done[i]
            assert (bool(term[i]), bool(trunc[i])) == (te, tr)
            err = max(err, np.max(np.abs(obs[i] - o)), abs(rew[i] - r))
            for k in keys:
                err = max(err, abs(float(info[k][i]) - float(inf[k])))
    assert err <= 1e-12
    assert ends >= n  # the comparison went through episode ends (autoresets)


@pytest.mark.parametrize("k", [1, 4])
def test_a_delay_of_k_steps_is_the_actions_applied_k_steps_late(k):
    rng = np.random.default_rng(5)
    acts = rng.uniform(-2, 2, (120, 1))
    late = np.concatenate([np.zeros((k, 1)), acts[:-k]])
    delayed, plain = FunnelArmEnv("random", imperfections={"input_delay": k}), FunnelArmEnv("random")
    delayed.reset(seed=2)
    plain.reset(seed=2)
    for a, b in zip(acts, late, strict=True):
        _, _, _, _, i1 = delayed.step(a)
        _, _, _, _, i2 = plain.step(b)
        assert np.array_equal(delayed.state, plain.state)
        assert i1["u_applied"] == i2["u"] and i1["u"] == float(a[0])


def test_actuator_response_follows_its_recurrence():
    g = 0.3
    env = FunnelArmEnv(imperfections={"actuator_gain": g})
    env.reset(seed=0)
    prev = 0.0
    for u in (2.0, 2.0, -1.0, 4.0, 9.0):  # 9 is clipped to u_max = 5 first
        _, _, _, _, info = env.step(np.array([u]))
        prev = prev + g * (min(u, 5.0) - prev)
        assert info["u_applied"] == pytest.approx(prev, abs=1e-15)


def test_torque_noise_has_its_standard_deviation_and_is_seeded():
    sd = 0.4

    def draws(seed):
        env = FunnelArmEnv(horizon=3.0, imperfections={"torque_noise_std": sd})
        env.reset(seed=seed)
        return np.array([env.step(np.zeros(1))[4]["u_applied"] for _ in range(300)])

    d = draws(1)
    assert np.array_equal(d, draws(1)) and not np.array_equal(d, draws(2))
    assert abs(d.mean()) < 4 * sd / np.sqrt(len(d)) and d.std() == pytest.approx(sd, rel=0.15)


def test_measurement_noise_changes_the_observation_but_not_the_truth():
    acts = np.random.default_rng(6).uniform(-2, 2, (100, 1))
    zero = FunnelArmEnv(imperfections={"obs_noise_std": 0.0})
    noisy, plain = FunnelArmEnv(imperfections={"obs_noise_std": (0.01, 0.01, 0.05, 0.05)}), FunnelArmEnv()
    for e in (zero, noisy, plain):
        e.reset(seed=0)
    sigma = plain.episode.plant.sigma
    for a in acts:
        oz, _, _, _, _ = zero.step(a)
        on, rn, _, _, inn = noisy.step(a)
        op, rp, _, _, inp = plain.step(a)
        assert np.array_equal(oz, op)
        assert np.array_equal(noisy.state, plain.state)
        assert (inn["y"], inn["error"], inn["funnel_ratio"], inn["beta_margin"], rn) == (
            inp["y"],
            inp["error"],
            inp["funnel_ratio"],
            inp["beta_margin"],
            rp,
        )
        assert not np.array_equal(on[1:5], op[1:5])
        # the derived entries are computed from the noisy measurement
        assert on[5] == pytest.approx(on[1] + sigma * on[2], abs=1e-15)
        assert on[10] == pytest.approx(on[5] - on[7], abs=1e-15)
        assert on[14] == pytest.approx(np.cos(on[2]) - 2 / 3, abs=1e-15)


def test_plant_and_disturbance_scale_change_the_episode_not_the_task():
    env = FunnelArmEnv("mismatch", imperfections={"plant_scale": {"m": 1.25, "l": 0.8}, "disturbance_scale": 2.0})
    plain = FunnelArmEnv("mismatch")
    env.reset(seed=3)
    plain.reset(seed=3)
    p, q = env.episode.plant, plain.episode.plant
    assert p.m == pytest.approx(1.25 * q.m) and p.l == pytest.approx(0.8 * q.l) and p.s == pytest.approx(0.8 * q.s)
    assert (p.c, p.d) == (q.c, q.d)
    assert env.task == plain.task and env.task.params == plain.scenario.nominal
    for t in (0.0, 0.37, 1.2):
        assert env.episode.disturbance(t) == pytest.approx(2.0 * plain.episode.disturbance(t), abs=1e-15)


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("obs_noise_std", -0.1),
        ("obs_noise_std", (0.1, 0.1)),
        ("obs_noise_std", float("nan")),
        ("input_delay", -1),
        ("input_delay", 1.5),
        ("actuator_gain", 0.0),
        ("actuator_gain", 2.5),
        ("torque_noise_std", -1.0),
        ("plant_scale", {"m": float("inf")}),
        ("plant_scale", {"m": 0.0}),
        ("plant_scale", {"k": 1.1}),
        ("disturbance_scale", float("nan")),
        ("disturbance_scale", -1.0),
    ],
)
def test_bad_imperfections_raise_value_error_naming_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        Imperfections(**{field: value})
    with pytest.raises(ValueError, match=field):
        gym.make("FunnelArm-v0", imperfections={field: value})


def test_unknown_imperfection_is_named():
    with pytest.raises(ValueError, match="unknown field.*'latency'"):
        FunnelArmEnv(imperfections={"latency": 2})
    with pytest.raises(ValueError, match="imperfections must be"):
        FunnelArmEnv(imperfections=3)
