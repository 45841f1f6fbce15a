"""An agent's actions, and so every metric, on one seed do not depend on the batch it is evaluated in.

The agent's network sees blocks of 64 observations (:func:`runner.inference.in_blocks`) and the vector env's
disturbance is summed term by term, so one episode alone, in a batch of 3 or of 10 is the same bit for bit.
"""

from __future__ import annotations

import csv

import numpy as np
import pytest

from funnel_env.metrics import without_timing
from tests.conftest import require

require("rl")

from runner.agents import AGENTS_DIR, load_agent  # noqa: E402
from runner.rollout import resolve_policy, run_episodes  # noqa: E402

SEEDS = [2_000_000 + i for i in range(10)]


@pytest.mark.parametrize("name", ["ppo", "sac", "td3"])
@pytest.mark.parametrize("fast", [True, False], ids=["direct", "predict"])
def test_an_observation_s_action_does_not_depend_on_its_batch(name, fast):
    agent = load_agent(AGENTS_DIR / f"{name}.zip")
    if not fast:
        agent._action_net = None  # SB3's predict, on the same blocks
    obs = np.random.default_rng(11).normal(scale=2.0, size=(600, 17))
    whole = agent.predict(obs)[0]
    for n in (1, 3, 10, 63, 64, 65, 255, 256, 257):
        assert np.array_equal(agent.predict(obs[:n])[0], whole[:n]), n
    for i in (0, 5, 300, 599):
        assert np.array_equal(agent.predict(obs[i])[0], whole[i])


@pytest.mark.parametrize("name", ["sac", "sac_filtered"])
@pytest.mark.parametrize("scenario", ["random", "mismatch"])
def test_ten_seeds_in_one_batch_or_one_at_a_time_give_the_same_episodes(name, scenario):
    spec = resolve_policy(name)
    together = run_episodes(spec, scenario, SEEDS, horizon=2.0, record=True)
    for i, seed in enumerate(SEEDS):
        alone = run_episodes(spec, scenario, [seed], horizon=2.0, record=True)
        assert without_timing(alone.episodes[0]) == without_timing(together.episodes[i]), seed  # CPU times aside
        assert np.array_equal(alone.u[0], together.u[i], equal_nan=True), seed


@pytest.mark.slow
def test_evaluate_rows_of_a_seed_are_the_same_for_1_3_and_10_episodes(tmp_path, cli):
    rows = {}
    for n in (1, 3, 10):
        out = tmp_path / f"e{n}"
        argv = [
            "evaluate",
            "--policy",
            "sac",
            "--scenario",
            "random",
            "--episodes",
            str(n),
            "--horizon",
            "3",
            "--no-oracle",
            "--out",
            str(out),
        ]
        rc, _, err = cli(argv)
        assert rc == 0, err
        with open(out / "episodes.csv", newline="") as fh:
            rows[n] = list(csv.DictReader(fh))
    assert len(rows[10]) == 10
    for n in (1, 3):  # every column but the CPU times, as text: byte-identical
        assert [without_timing(r) for r in rows[n]] == [without_timing(r) for r in rows[10][:n]]
