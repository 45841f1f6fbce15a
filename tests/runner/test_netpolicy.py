"""The network policy's compiled kernel (runner.netpolicy): its tanh, its agreement with the float64 reference,
a row's bits alone and anywhere in a batch, the numpy twin's bits, and the observations it refuses."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import funnel_env  # noqa: F401
from runner.agents import AGENTS_DIR
from runner.netpolicy import MLP, N_FEATURES, NetPolicy, kernels, load_net, mlp_numpy, tanh_rational

pytestmark = pytest.mark.skipif(kernels() is None, reason="the compiled kernel needs numba (the fast extra)")

SETTINGS = {"deadline": None, "max_examples": 30, "suppress_health_check": [HealthCheck.too_slow]}
TANH_BOUND = 6e-8
"""The largest difference of :func:`tanh_rational` from tanh (float64) on float32 inputs (its docstring)."""
REFERENCE_TOL = 1e-5
"""Kernel against the float64 reference, relative to ``1 + |output|`` (float32 sums of up to 128 products;
measured 4e-7 on the random nets here, 2.3e-6 on the shipped network, whose outputs reach 4.8)."""


def _net(seed: int = 0, hidden: tuple[int, ...] = (128, 128)) -> MLP:
    rng = np.random.default_rng(seed)
    sizes = [N_FEATURES, *hidden, 1]
    ws = [rng.normal(size=(a, b)) / np.sqrt(a) for a, b in zip(sizes[:-1], sizes[1:], strict=True)]
    bs = [rng.normal(size=b) * 0.1 for b in sizes[1:]]
    return MLP(ws, bs, rng.normal(size=N_FEATURES), rng.uniform(0.5, 2.0, N_FEATURES))


@pytest.fixture(scope="module")
def task():
    import gymnasium as gym

    return gym.make("FunnelArm-v0", scenario="random").unwrapped.task


def _observations(n: int, seed: int) -> np.ndarray:
    """``n`` observation-like rows (finite, times in [0, 3) s)."""
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n, 17)) * 0.3
    obs[:, 0] = rng.uniform(0.0, 3.0, n)
    return obs


def test_tanh_rational_is_within_its_bound_odd_and_the_same_compiled_and_in_numpy():
    x = np.concatenate([np.linspace(-12.0, 12.0, 2_000_001), [0.0, 1e-30, 8.99, 9.0, 9.01, 50.0, 1e30]])
    x = x.astype(np.float32)
    compiled = np.empty_like(x)
    kernels()["tanh_array"](x, compiled)
    err = np.abs(compiled.astype(float) - np.tanh(x.astype(float)))
    assert err.max() <= TANH_BOUND
    assert np.array_equal(compiled, tanh_rational(x))  # numpy on the array: the same operations, the same bits
    neg = np.empty_like(x)
    kernels()["tanh_array"](-x, neg)
    assert np.array_equal(neg, -compiled) and compiled[np.flatnonzero(x == 0)[0]] == 0.0
    assert compiled.dtype == np.float32 and np.all(np.abs(compiled) <= 1.0)


@pytest.mark.parametrize("hidden", [(128, 128), (16,), (7, 5, 3), "shipped"])
def test_the_kernel_is_the_float64_reference_within_the_tolerance(hidden):
    net = load_net(AGENTS_DIR / "mpc_net")[0] if hidden == "shipped" else _net(1, hidden)
    x = np.random.default_rng(2).normal(size=(2000, N_FEATURES)) * net.std + net.mean
    ref = net(x)
    got = net.infer(x)
    assert got.dtype == np.float32
    assert np.max(np.abs(got - ref) / (1.0 + np.abs(ref))) <= REFERENCE_TOL
    assert not np.array_equal(got, ref.astype(np.float32))  # really another computation (float32, rational tanh)


def test_the_numpy_twin_gives_the_kernels_bits():
    for net in (_net(3), load_net(AGENTS_DIR / "mpc_net")[0]):
        x = (np.random.default_rng(4).normal(size=(257, N_FEATURES)) * net.std + net.mean).astype(np.float32)
        assert np.array_equal(mlp_numpy(x, net)[:, 0], net.infer(x))


@settings(**SETTINGS)
@given(seed=st.integers(0, 2**31), positions=st.lists(st.integers(0, 255), min_size=1, max_size=5, unique=True))
def test_a_row_has_the_same_bits_alone_and_anywhere_in_a_batch_of_256(seed, positions):
    net = _net(seed % 7)
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(256, N_FEATURES)) * net.std + net.mean
    row = rng.normal(size=N_FEATURES) * net.std + net.mean
    alone = net.infer(row[None])[0]
    batch = x.copy()
    batch[positions] = row
    got = net.infer(batch)
    assert all(got[i] == alone for i in positions)
    assert np.array_equal(net.infer(batch[::-1])[::-1], got)


@settings(**SETTINGS)
@given(seed=st.integers(0, 2**31), position=st.integers(0, 255))
def test_the_policys_torque_has_the_same_bits_alone_and_as_any_row_of_256(task, seed, position):
    net = load_net(AGENTS_DIR / "mpc_net")[0]
    obs = _observations(256, seed)
    batch, alone = NetPolicy(task, net), NetPolicy(task, net)
    for _ in range(3):  # the first step starts the episodes (the general path), the next ones the short path
        b = batch.predict(obs)[0]
        a = alone.predict(obs[position])[0]
        assert a.shape == (1,) and b.shape == (256, 1) and a[0] == b[position, 0]
        obs[:, 0] += task.dt
    assert alone._u_prev[0] == batch._u_prev[position]


def test_the_general_path_and_the_numpy_path_give_the_short_paths_bits(task):
    net = load_net(AGENTS_DIR / "mpc_net")[0]
    obs = _observations(5, 7)
    fast, general, plain = NetPolicy(task, net), NetPolicy(task, net), NetPolicy(task, net)
    plain._step = None  # as without numba: features() and mlp_numpy
    for _ in range(4):
        a = fast.predict(obs)[0]
        assert np.array_equal(general.predict(obs.tolist())[0], a)  # a list: Policy.act's path
        assert np.array_equal(plain.predict(obs)[0], a)
        obs[:, 0] += task.dt


@pytest.mark.parametrize("bad", ["nan", "inf_in_batch", "shape", "empty"])
def test_a_bad_observation_is_refused_and_changes_nothing(task, bad):
    net = _net(5)
    policy = NetPolicy(task, net)
    obs = _observations(3, 8)
    policy.predict(obs)
    before = (policy._x_prev.copy(), policy._u_prev.copy(), policy._t_prev.copy())
    nxt = obs.copy()
    nxt[:, 0] += task.dt
    if bad == "nan":
        policy.reset(1)
        with pytest.raises(ValueError, match="finite"):
            policy.predict(np.full(17, np.nan))
        with pytest.raises(ValueError, match="finite"):
            policy.act(np.full(17, np.nan))
        return
    if bad == "inf_in_batch":
        nxt[1, 4] = np.inf
        with pytest.raises(ValueError, match=r"obs\[1, 4\].*finite"):
            policy.predict(nxt)
    elif bad == "shape":
        with pytest.raises(ValueError, match="shape"):
            policy.predict(nxt[:, :16].copy())
    else:
        with pytest.raises(ValueError, match="empty"):
            policy.predict(np.empty((0, 17)))
    after = (policy._x_prev, policy._u_prev, policy._t_prev)
    assert all(np.array_equal(x, y) for x, y in zip(before, after, strict=True))


@pytest.mark.slow
def test_the_kernel_compiled_for_this_cpu_gives_the_generic_kernels_bits(tmp_path):
    """Native code (this CPU's vector width, FMA if it has it) against the pinned generic CPU's: the same bits,
    since no operation is fused or reordered."""
    import os
    import subprocess
    import sys

    code = (
        "import numpy as np, funnel_env\n"
        "from runner.netpolicy import load_net\nfrom runner.agents import AGENTS_DIR\n"
        "net = load_net(AGENTS_DIR / 'mpc_net')[0]\n"
        "x = np.random.default_rng(0).normal(size=(301, net.mean.size)) * net.std + net.mean\n"
        "np.save(r'{out}', net.infer(x))\n"
    )
    root = str(Path(__file__).resolve().parents[2])  # this checkout, not an installed copy
    path = os.pathsep.join([root, *filter(None, [os.environ.get("PYTHONPATH")])])
    env = {**os.environ, "FUNNEL_ARM_NATIVE_MATH": "1", "FUNNEL_ARM_CACHE_DIR": "off", "PYTHONPATH": path}
    out = tmp_path / "native.npy"
    subprocess.run([sys.executable, "-c", code.format(out=out)], env=env, check=True, timeout=300)
    net = load_net(AGENTS_DIR / "mpc_net")[0]
    x = np.random.default_rng(0).normal(size=(301, net.mean.size)) * net.std + net.mean
    assert np.array_equal(np.load(out), net.infer(x))
