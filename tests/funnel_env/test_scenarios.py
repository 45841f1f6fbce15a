"""The scenarios (see the docs, The environment): what they publish and what they draw per episode."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest

import funnel_env  # noqa: F401
from funnel_env.disturbances import paper_disturbance
from funnel_env.env import OBS_INDEX
from funnel_env.params import PAPER_PARAMS
from funnel_env.reference import PAPER_REFERENCE
from funnel_env.scenarios import SCENARIOS, Scenario, get_scenario


def test_scenario_table():
    assert sorted(SCENARIOS) == ["long", "mismatch", "paper", "random"]
    assert {n: s.horizon for n, s in SCENARIOS.items()} == {"paper": 3.0, "long": 8.0, "random": 3.0, "mismatch": 3.0}
    for s in SCENARIOS.values():
        assert s.nominal == PAPER_PARAMS and s.reference.tf == 3.0 and get_scenario(s.name) is s
    with pytest.raises(ValueError, match="scenario must be one of"):
        get_scenario("nope")


@pytest.mark.parametrize("name", ["paper", "long"])
def test_paper_and_long_are_the_paper_every_episode(name):
    sc = get_scenario(name)
    rng = np.random.default_rng(0)
    for _ in range(3):
        ep = sc.sample(rng)
        assert ep.plant == PAPER_PARAMS and ep.reference == PAPER_REFERENCE and ep.disturbance == paper_disturbance()


def test_mismatch_perturbs_the_plant_but_publishes_the_nominal_model():
    env = gym.make("FunnelArm-v0", scenario="mismatch").unwrapped
    plants = []
    for seed in range(6):
        env.reset(seed=seed)
        p = env.episode.plant
        plants.append((p.m, p.c, p.d))
        assert env.task.params == PAPER_PARAMS  # what a controller is told
        for name in ("m", "c", "d"):
            ratio = getattr(p, name) / getattr(PAPER_PARAMS, name)
            assert 0.8 <= ratio <= 1.2 and ratio != 1.0
        assert (p.l, p.s) == (PAPER_PARAMS.l, PAPER_PARAMS.s)
        assert env.episode.reference == PAPER_REFERENCE and env.episode.disturbance == paper_disturbance()
    assert len(set(plants)) == 6
    # the perturbed plant really is what gets simulated: same actions, different motion than the paper
    paper = gym.make("FunnelArm-v0", scenario="paper").unwrapped
    env.reset(seed=0)
    paper.reset(seed=0)
    for _ in range(50):
        a, b = env.step(np.array([2.0]))[0], paper.step(np.array([2.0]))[0]
    assert abs(a[OBS_INDEX["beta"]] - b[OBS_INDEX["beta"]]) > 1e-4


def test_random_changes_disturbance_and_target_per_reset():
    env = gym.make("FunnelArm-v0", scenario="random").unwrapped
    seen_yf, seen_dist = set(), set()
    obs, _ = env.reset(seed=123)
    for _ in range(8):
        ep = env.episode
        assert math.pi / 8 <= ep.reference.yf <= 3 * math.pi / 8
        assert obs[OBS_INDEX["ref_yf"]] == ep.reference.yf and obs[OBS_INDEX["ref_y0"]] == 0.0
        assert ep.plant == PAPER_PARAMS and ep.disturbance != paper_disturbance()
        assert len(ep.disturbance.freq) == 3 and ep.disturbance.bound <= 0.45
        seen_yf.add(ep.reference.yf)
        seen_dist.add(ep.disturbance)
        obs, _ = env.reset()  # no seed: the env's RNG moves on
    assert len(seen_yf) == 8 and len(seen_dist) == 8
    # the episode's reference is what the observation tracks, late in the episode too
    env.reset(seed=1)
    for _ in range(299):
        obs, *_ = env.step(np.array([0.0]))
    assert obs[OBS_INDEX["y_ref"]] == pytest.approx(float(env.episode.reference(obs[0])), abs=1e-13)


def test_a_custom_scenario_can_be_passed():
    sc = Scenario("short", 0.5, target_range=(0.1, 0.2))
    env = gym.make("FunnelArm-v0", scenario=sc).unwrapped
    obs, _ = env.reset(seed=0)
    assert env.n_steps == 50 and 0.1 <= obs[OBS_INDEX["ref_yf"]] <= 0.2


def test_reset_option_plant_factors_sets_a_plant_of_the_published_set():
    from funnel_env.vector import FunnelArmVectorEnv

    env = gym.make("FunnelArm-v0", scenario="mismatch").unwrapped
    env.reset(seed=7)
    drawn = env.episode
    env.reset(seed=7, options={"plant_factors": (1.2, 0.8, 0.9)})
    ep = env.episode
    nom = env.task.params
    assert (ep.plant.m, ep.plant.c, ep.plant.d) == (1.2 * nom.m, 0.8 * nom.c, 0.9 * nom.d)
    assert ep.plant.l == nom.l and ep.plant.s == nom.s
    assert ep.reference == drawn.reference and ep.disturbance == drawn.disturbance  # the rest drawn as without it
    assert env.task.uncertainty.contains(nom, ep)
    for bad, what in (
        ((1.21, 1.0, 1.0), "m must lie in the published set [0.8, 1.2]"),
        ((1.0, 1.0, float("nan")), "d must lie"),
        ((1.0, 1.0), "three factors"),
    ):
        with pytest.raises(ValueError, match=r"options\['plant_factors'\]") as exc:
            env.reset(seed=8, options={"plant_factors": bad})
        assert what.split(" [")[0] in str(exc.value)
        assert env.episode is ep  # nothing changed
    paper = gym.make("FunnelArm-v0", scenario="paper").unwrapped
    with pytest.raises(ValueError, match=r"published set \[1, 1\]"):
        paper.reset(options={"plant_factors": (1.1, 1.0, 1.0)})
    # the vector env: one row per sub-env, the same plants and episodes as the single env
    F = np.array([[0.8, 0.8, 0.8], [1.0, 1.0, 1.0], [1.2, 0.8, 0.9]])
    venv = FunnelArmVectorEnv(3, scenario="mismatch")
    obs, _ = venv.reset(seed=[5, 6, 7], options={"plant_factors": F})
    assert venv.episodes[2] == ep
    assert [e.plant.m for e in venv.episodes] == [0.8 * nom.m, nom.m, 1.2 * nom.m]
    one, _ = env.reset(seed=5, options={"plant_factors": F[0]})
    np.testing.assert_allclose(obs[0], one, rtol=0, atol=1e-15)
    for bad in (F[:2], "1 1 1", [["a", 1, 1]] * 3):
        with pytest.raises(ValueError, match=r"shape \(3,\) or \(3, 3\)"):
            venv.reset(seed=1, options={"plant_factors": bad})
    with pytest.raises(ValueError, match=r"\[1\]: the factor of c"):
        venv.reset(seed=1, options={"plant_factors": [[1, 1, 1], [1, 0.5, 1], [1, 1, 1]]})
    assert venv.episodes[2] == ep
