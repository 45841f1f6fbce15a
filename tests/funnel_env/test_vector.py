"""FunnelArmVectorEnv: registration, equivalence with FunnelArm-v0 (1e-12), autoreset modes, bad inputs."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode, SyncVectorEnv

import funnel_env  # noqa: F401
from funnel_env.backends import dopri5_step_batch
from funnel_env.disturbances import paper_disturbance
from funnel_env.dynamics import dopri5_step
from funnel_env.env import FunnelArmEnv
from funnel_env.params import PAPER_PARAMS
from funnel_env.vector import INFO_KEYS, FunnelArmVectorEnv

try:
    import numba  # noqa: F401

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover - numba is in the dev extra
    HAVE_NUMBA = False

TOL = 1e-12
NEEDS_NUMBA = pytest.mark.skipif(not HAVE_NUMBA, reason="needs the fast extra (numba): pip install 'funnel-arm[fast]'")
BACKENDS = ["numpy", pytest.param("numba", marks=NEEDS_NUMBA)]


def _actions(rng: np.random.Generator, n: int, steps: int) -> np.ndarray:
    """Torques held in segments of 45 steps: weak ones (episodes run to the horizon) and ones beyond
    u_max (clipped, ``saturated``; beta leaves B after about 40 steps: episodes terminate)."""
    seg = steps // 45 + 1
    level = rng.choice([-8.0, -0.5, 0.5, 8.0], size=(seg, n))
    noise = rng.uniform(0.5, 1.0, size=(steps, n))
    return (np.repeat(level, 45, axis=0)[:steps] * noise)[:, :, None]


def _close(a, b) -> float:
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    assert a.shape == b.shape
    same_nan = np.isnan(a) & np.isnan(b)
    return float(np.max(np.where(same_nan, 0.0, np.abs(a - b)), initial=0.0))


def test_make_vec_returns_the_vector_env_with_the_single_env_spaces():
    env = gym.make_vec("FunnelArm-v0", num_envs=3, vectorization_mode="vector_entry_point", scenario="random")
    single = gym.make("FunnelArm-v0", scenario="random")
    assert isinstance(env.unwrapped, FunnelArmVectorEnv)
    assert env.num_envs == 3 and env.metadata["autoreset_mode"] is AutoresetMode.NEXT_STEP
    assert env.single_observation_space == single.observation_space
    assert env.single_action_space == single.action_space
    assert env.observation_space.shape == (3, 17) and env.action_space.shape == (3, 1)
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    assert set(k for k in info if not k.startswith("_")) == set(INFO_KEYS)
    assert all(info["_" + k].all() for k in INFO_KEYS)
    assert env.unwrapped.task == single.unwrapped.task


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(scenario="paper", horizon=0.5, x0=(0.02, -0.03, 0.1, 0.0)),
        dict(scenario="random", horizon=0.5, normalize_action=True),
        dict(scenario="mismatch", horizon=0.6, terminate_on_violation=True),
        dict(scenario="long", horizon=0.7, substeps=3),
    ],
)
@pytest.mark.parametrize("backend", BACKENDS)
def test_sub_env_i_seeded_s_follows_funnelarm_v0_seeded_s(kwargs, backend):
    n, steps, seed = 5, 150, 11
    venv = FunnelArmVectorEnv(n, backend=backend, **kwargs)
    assert venv.backend == backend
    envs = [FunnelArmEnv(**kwargs) for _ in range(n)]
    seeds = [seed + 7 * i for i in range(n)]
    obs, info = venv.reset(seed=seeds)
    ref = [e.reset(seed=s) for e, s in zip(envs, seeds, strict=True)]
    err = _close(obs, [o for o, _ in ref])
    for k in INFO_KEYS:
        err = max(err, _close(info[k], [i[k] for _, i in ref]))
    acts = _actions(np.random.default_rng(0), n, steps)
    if kwargs.get("normalize_action"):
        acts = acts / 5.0
    done = [False] * n
    n_term = n_trunc = n_sat = 0
    for a in acts:
        obs, rew, term, trunc, info = venv.step(a)
        for i, e in enumerate(envs):
            if done[i]:  # next-step autoreset: the vector env resets this step
                o, inf = e.reset()
                r, te, tr, done[i] = 0.0, False, False, False
            else:
                o, r, te, tr, inf = e.step(a[i])
                done[i] = te or tr
                n_term, n_trunc = n_term + te, n_trunc + tr
            assert (bool(term[i]), bool(trunc[i])) == (te, tr)
            err = max(err, _close(obs[i], o), abs(rew[i] - r))
            for k in INFO_KEYS:
                err = max(err, _close(info[k][i], inf[k]))
            n_sat += bool(inf["saturated"])
    assert err <= TOL
    assert n_term > 0 and n_trunc > 0 and n_sat > 0  # the comparison went through episode ends of both kinds


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("mode", [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP])
def test_matches_sync_vector_env_including_infos_and_autoreset(mode, backend):
    n, kw = 4, dict(scenario="random", horizon=0.5)
    venv = FunnelArmVectorEnv(n, autoreset_mode=mode, backend=backend, **kw)
    sync = SyncVectorEnv([lambda: FunnelArmEnv(**kw) for _ in range(n)], autoreset_mode=mode)
    o1, i1 = venv.reset(seed=3)
    o2, i2 = sync.reset(seed=3)
    assert _close(o1, o2) <= TOL
    ends = 0
    for a in _actions(np.random.default_rng(1), n, 120):
        o1, r1, te1, tr1, i1 = venv.step(a)
        o2, r2, te2, tr2, i2 = sync.step(a)
        assert (te1 == te2).all() and (tr1 == tr2).all()
        assert _close(o1, o2) <= TOL and _close(r1, r2) <= TOL
        assert set(i1) == set(i2)
        for k in INFO_KEYS:
            assert (i1["_" + k] == i2["_" + k]).all() and _close(i1[k], i2[k]) <= TOL, k
        if mode is AutoresetMode.SAME_STEP and "final_obs" in i2:
            m = i2["_final_obs"]
            assert (i1["_final_obs"] == m).all()
            assert _close(np.stack(i1["final_obs"][m]), np.stack(i2["final_obs"][m])) <= TOL
            for k in INFO_KEYS:
                assert _close(i1["final_info"][k][m], i2["final_info"][k][m]) <= TOL
            ends += m.sum()
        ends += (te1 | tr1).sum()
    assert ends > 0


def test_seeding_int_seeds_sub_env_i_with_seed_plus_i_and_repeats():
    venv = FunnelArmVectorEnv(3, scenario="random")
    o1, _ = venv.reset(seed=20)
    o2, _ = venv.reset(seed=[20, 21, 22])
    single = FunnelArmEnv(scenario="random")
    assert np.array_equal(o1, o2)
    assert np.array_equal(o1[2], single.reset(seed=22)[0])
    assert venv.np_random_seeds == [20, 21, 22]
    assert len({float(v) for v in o1[:, 16]}) == 3  # each sub-env drew its own target yf


def test_disabled_autoreset_with_reset_mask():
    venv = FunnelArmVectorEnv(3, autoreset_mode="disabled", horizon=0.05)
    venv.reset(seed=0)
    for _ in range(5):
        obs, _, _, trunc, _ = venv.step(np.zeros((3, 1)))
    assert trunc.all()
    mask = np.array([True, False, True])
    obs, info = venv.reset(options={"reset_mask": mask})
    assert np.array_equal(obs[:, 0], [0.0, 0.05, 0.0]) and np.array_equal(info["_t"], mask)
    obs, _, _, trunc, _ = venv.step(np.zeros((3, 1)))
    assert np.allclose(obs[[0, 2], 0], 0.01) and not trunc[0]


def test_bad_inputs_raise_value_errors_naming_the_parameter_and_lose_nothing():
    for bad in (0, -2, 1.5, True, "4"):
        with pytest.raises(ValueError, match="num_envs"):
            FunnelArmVectorEnv(bad)
    with pytest.raises(ValueError, match="dt"):
        FunnelArmVectorEnv(2, dt=-0.01)
    with pytest.raises(ValueError, match="scenario"):
        FunnelArmVectorEnv(2, scenario="nope")
    with pytest.raises(ValueError, match="autoreset_mode"):
        FunnelArmVectorEnv(2, autoreset_mode="sometimes")
    with pytest.raises(ValueError, match="render_mode"):
        FunnelArmVectorEnv(2, render_mode="human")
    venv = FunnelArmVectorEnv(3)
    with pytest.raises(RuntimeError, match="reset"):
        venv.step(np.zeros((3, 1)))
    with pytest.raises(ValueError, match="seed"):
        venv.reset(seed=[1, 2])
    venv.reset(seed=0)
    venv.step(np.full((3, 1), 1.0))
    before = venv.states
    for bad in (np.array([[0.0], [np.nan], [0.0]]), np.array([[np.inf]] * 3)):
        with pytest.raises(ValueError, match="actions must be finite"):
            venv.step(bad)
    for bad in (np.zeros((3, 2)), np.zeros(4), [[1.0]], "x"):
        with pytest.raises(ValueError, match="actions"):
            venv.step(bad)
    assert np.array_equal(venv.states, before)
    obs, *_ = venv.step(np.zeros(3))  # (N,) is accepted; the episode continues where it was
    assert np.allclose(obs[:, 0], 0.02)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("n", [7, 600])  # below and above the batch size where cos(beta) comes from sin(beta)
def test_dopri5_step_batch_matches_scalar_dopri5_step(n, backend):
    rng = np.random.default_rng(n)
    x = rng.uniform(-1.0, 1.0, (n, 4)) * [1.0, 0.8, 3.0, 3.0]
    x[:3, 1] = [1.4, -2.5, 3.0]  # |beta| > 1.2: the exact cosine branch
    k, c, d = (rng.uniform(0.8, 1.2, n) * v for v in (PAPER_PARAMS.k, PAPER_PARAMS.c, PAPER_PARAMS.d))
    u, t = rng.uniform(-5, 5, n), rng.uniform(0, 3, n)
    dist = paper_disturbance()
    xb = dopri5_step_batch(k, c, d, x, u, dist.evaluate, t, 0.01, 2, backend=backend)
    xs = [
        dopri5_step(PAPER_PARAMS.replace(m=k[i], c=c[i], d=d[i]), tuple(x[i]), u[i], dist, t[i], 0.01, 2)
        for i in range(n)
    ]
    assert np.max(np.abs(xb - np.array(xs))) <= TOL
    assert np.array_equal(x[:3, 1], [1.4, -2.5, 3.0])  # the input is not modified


def test_a_batched_scripted_policy_runs_on_the_vector_env_like_on_single_envs():
    baselines = pytest.importorskip("baselines")
    n, kw = 3, dict(scenario="random", horizon=0.8)
    venv = FunnelArmVectorEnv(n, **kw)
    policy = baselines.make_policy("funnel-lin", venv.task)
    obs, _ = venv.reset(seed=4)
    starts = np.ones(n, dtype=bool)
    rewards, ends = [], 0
    for _ in range(120):  # one autoreset at step 81: the policy restarts those sub-envs
        act, _ = policy.predict(obs, None, starts)
        obs, rew, term, trunc, info = venv.step(act)
        starts = term | trunc
        rewards.append(rew)
        ends += starts.sum()
    assert ends >= n  # every sub-env went through an autoreset, after which the policy restarted it
    for i in range(n):
        env, pol = FunnelArmEnv(**kw), baselines.make_policy("funnel-lin", venv.task)
        o, _ = env.reset(seed=4 + i)
        ref = []
        for _ in range(120):
            o, r, te, tr, _ = env.step(pol.act(o))
            ref.append(r)
            if te or tr:
                o, _ = env.reset()
                ref.append(0.0)
        assert np.max(np.abs(np.array(rewards)[:, i] - np.array(ref[:120]))) <= 1e-9


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("n", [2, 600])
def test_a_non_finite_state_terminates_and_autoresets_like_the_single_env(n, backend):
    x0 = (0.0, 0.0, 1e160, -1e160)  # inside the funnel, but the velocities overflow in the first step
    venv, env = FunnelArmVectorEnv(n, x0=x0, backend=backend), FunnelArmEnv(x0=x0)
    venv.reset(seed=0)
    env.reset(seed=0)
    obs, rew, term, trunc, _ = venv.step(np.zeros((n, 1)))
    with np.errstate(all="ignore"):
        o, r, te, tr, _ = env.step(np.zeros(1))
    assert te and term.all() and not trunc.any() and np.all(rew == r)
    assert np.array_equal(np.isnan(obs[0]), np.isnan(o)) and np.isnan(o).any()
    obs, rew, term, _, _ = venv.step(np.zeros((n, 1)))  # next-step autoreset: back at x0, t = 0
    assert np.all(rew == 0.0) and not term.any() and np.all(obs[:, 0] == 0.0) and np.all(obs[:, 3] == 1e160)


@NEEDS_NUMBA
@pytest.mark.parametrize("scenario", ["paper", "mismatch", "random"])
def test_numba_states_are_the_single_envs_bit_for_bit_where_the_disturbance_is_tabulated(scenario):
    """The same dopri5_substep on the same floats: equal states over 250 steps (random: phasors, 1e-14)."""
    n = 4
    venv = FunnelArmVectorEnv(n, scenario=scenario, backend="numba")
    envs = [FunnelArmEnv(scenario=scenario) for _ in range(n)]
    venv.reset(seed=5)
    for i, e in enumerate(envs):
        e.reset(seed=5 + i)
    rng = np.random.default_rng(0)
    worst = 0.0
    for _ in range(250):
        a = rng.uniform(-1.5, 1.5, (n, 1))
        _, _, term, trunc, _ = venv.step(a)
        assert not (term | trunc).any()
        for i, e in enumerate(envs):
            e.step(a[i])
            worst = max(worst, float(np.max(np.abs(venv.states[i] - e.state))))
    if scenario == "random":
        assert worst <= 1e-14
    else:
        assert worst == 0.0
