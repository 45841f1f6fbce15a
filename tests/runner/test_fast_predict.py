"""A loaded agent's deterministic actions skip stable-baselines3's ``predict`` machinery, bit for bit the same."""

from __future__ import annotations

import numpy as np
import pytest

from tests.conftest import require

require("rl")

from funnel_env.metrics import without_timing  # noqa: E402
from runner.agents import load_agent, shipped_agents  # noqa: E402
from runner.inference import SB3Agent, deterministic_action_net, in_blocks  # noqa: E402
from runner.rollout import resolve_policy, run_episodes  # noqa: E402

AGENTS = shipped_agents()


@pytest.fixture(scope="module")
def observations():
    rng = np.random.default_rng(7)
    obs = rng.normal(scale=2.0, size=(400, 17))
    obs[:50] *= 50.0  # far outside the training range: saturated actions
    return obs


@pytest.mark.parametrize("path", AGENTS, ids=[p.stem for p in AGENTS])
def test_fast_actions_equal_predict_bit_for_bit(path, observations):
    agent = load_agent(path)
    assert agent._action_net is not None, f"{path.stem}: the fast path should apply to a standard MlpPolicy"
    fast, state = agent.predict(observations)
    slow = in_blocks(lambda x: agent.model.predict(x, deterministic=True)[0], agent.normalize_obs(observations))
    assert state is None
    assert fast.dtype == slow.dtype and fast.shape == slow.shape == (len(observations), 1)
    assert np.array_equal(fast, slow)


def test_other_calls_go_through_predict(observations):
    agent = load_agent(AGENTS[0])
    calls = []
    real = agent.model.predict

    def counting(*args, **kwargs):
        calls.append(kwargs.get("deterministic"))
        return real(*args, **kwargs)

    agent.model.predict = counting
    agent.predict(observations[:5])
    assert calls == []  # the fast path
    agent.predict(observations[:5], deterministic=False)
    single, _ = agent.predict(observations[0])
    assert calls == [False]  # a single observation: the fast path too, as a batch of one
    assert single.shape == (1,) and np.array_equal(single, agent.predict(observations[:1])[0][0])


def test_a_disagreeing_network_is_not_used(observations):
    agent = load_agent(AGENTS[0])
    model = agent.model
    real = model.predict
    model.predict = lambda obs, **kw: (real(obs, **kw)[0] + 1e-12, None)
    assert deterministic_action_net(model) is None


def test_an_unknown_policy_class_keeps_predict():
    class Model:
        policy = object()

    assert deterministic_action_net(Model()) is None


def test_episodes_are_the_same_with_and_without_the_fast_path():
    """A filtered agent's episodes (its actions feed the filter and the plant) match to the last bit."""
    path = next(p for p in AGENTS if p.stem == "sac_robust_filtered")
    out = []
    for fast in (True, False):
        spec = resolve_policy(str(path))
        assert isinstance(spec.agent, SB3Agent) and spec.safety
        if not fast:
            spec.agent._action_net = None
        out.append(run_episodes(spec, "mismatch", [3_000_000 + i for i in range(6)], horizon=1.0, record=True))
    a, b = out
    assert np.array_equal(a.u, b.u, equal_nan=True)
    assert np.array_equal(a.shield["u_agent"], b.shield["u_agent"], equal_nan=True)
    assert [without_timing(e) for e in a.episodes] == [without_timing(e) for e in b.episodes]  # but the CPU times


def test_bench_agents_prints_every_agent_with_equal_actions(capsys):
    from benchmarks.bench_agents import main

    main(["--n", "1", "3", "--repeat", "2"])
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("numerics: pinned")
    rows = [line.split() for line in lines[2:]]  # after the numerics line and the header
    assert sorted({r[0] for r in rows}) == sorted(p.stem for p in AGENTS)
    assert len(rows) == 2 * len(AGENTS)
    assert all(r[-1] == "True" for r in rows)
    with pytest.raises(SystemExit):
        main(["--repeat", "0"])
