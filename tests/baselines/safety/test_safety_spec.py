"""SafetySpec (baselines.safety.spec): checks, the JSON form of the shipped agents, the one default bound."""

from __future__ import annotations

import dataclasses
import json
import pickle
from pathlib import Path

import gymnasium as gym
import pytest

import funnel_env  # noqa: F401 - registers FunnelArm-v0
from baselines.safety import (
    DEFAULT_RESIDUAL_BOUND,
    FILTER_NAMES,
    FILTERS,
    PredictiveFilter,
    ResidualLaw,
    SafeActionWrapper,
    SafetySpec,
    SafeVectorEnv,
    Shield,
)
from funnel_arm.cli import main
from funnel_env.env import FunnelArmEnv
from funnel_env.errors import ParamError
from funnel_env.vector import FunnelArmVectorEnv

AGENTS = sorted(Path("train/agents").glob("*.json"))
POLICY_NAMES = "['funnel-hg', 'funnel-lin', 'funnel-naive', 'lqr', 'mpc', 'mpc-funnel']"


@pytest.mark.parametrize(
    ("args", "message"),
    [
        ((None, 1.0, None), "residual_bound needs a residual (residual NAME)"),
        ((None, 1.0, "predictive"), "residual_bound needs a residual (residual NAME)"),
        (("pid", None, None), f"residual must be one of {POLICY_NAMES} (the base policy), got 'pid'"),
        ((3, None, None), f"residual must be one of {POLICY_NAMES} (the base policy), got 3"),
        (
            (None, None, "cbf"),
            "filter_name must be one of ['predictive', 'robust', 'robust-single', 'threshold'], got 'cbf'",
        ),
        (("funnel-lin", 0.0, None), "residual_bound must be a finite number > 0 (N m), got 0.0"),
        (("funnel-lin", float("nan"), None), "residual_bound must be a finite number > 0 (N m), got nan"),
        (("funnel-lin", True, None), "residual_bound must be a finite number > 0 (N m), got True"),
        (("funnel-lin", "2", None), "residual_bound must be a finite number > 0 (N m), got '2'"),
        (("funnel-lin", 1e308, None), "residual_bound must lie in (0, 1000] N m, got 1e+308"),
    ],
)
def test_check_names_the_parameter_and_the_range(args, message):
    with pytest.raises(ParamError) as exc:  # checked once, by the constructor
        SafetySpec(*args)
    assert str(exc.value) == message
    assert message.startswith(exc.value.param)


def test_the_default_bound_is_used_wherever_no_bound_is_given():
    task = FunnelArmEnv().task
    assert SafetySpec("funnel-lin").residual_bound == DEFAULT_RESIDUAL_BOUND
    assert SafetySpec("funnel-lin", None, "predictive").to_dict()["residual_bound"] == DEFAULT_RESIDUAL_BOUND
    assert SafetySpec.from_dict({"residual": "funnel-lin", "filter": None}).residual_bound == DEFAULT_RESIDUAL_BOUND
    assert SafetySpec("funnel-lin").build_shield(task).residual.residual_bound == DEFAULT_RESIDUAL_BOUND
    assert Shield(task, "funnel-lin").residual.residual_bound == DEFAULT_RESIDUAL_BOUND
    assert ResidualLaw(task).residual_bound == DEFAULT_RESIDUAL_BOUND
    env = SafeActionWrapper(gym.make("FunnelArm-v0"), residual="funnel-lin")
    assert env.shield.residual.residual_bound == DEFAULT_RESIDUAL_BOUND
    venv = SafeVectorEnv(FunnelArmVectorEnv(2), SafetySpec("funnel-lin", filter_name="threshold"))
    assert venv.shield.residual.residual_bound == DEFAULT_RESIDUAL_BOUND and venv.shield.filter.name == "threshold"
    # a given bound is kept, and there is no bound without a residual
    assert SafetySpec("funnel-lin", 1.0).build_shield(task).residual.residual_bound == 1.0
    assert SafetySpec(filter_name="predictive").residual_bound is None


@pytest.mark.parametrize("path", AGENTS, ids=[p.stem for p in AGENTS])
def test_every_shipped_agent_description_loads_and_round_trips_byte_for_byte(path):
    doc = json.loads(path.read_text())
    stored = doc.get("safety", {})
    spec = SafetySpec.from_dict(doc.get("safety"))
    assert json.dumps(spec.to_dict()) == json.dumps(stored)  # the same keys, order and values
    assert SafetySpec.from_dict(spec.to_dict()) == spec
    assert bool(spec) == bool(stored)
    if stored:
        shield = spec.build_shield(FunnelArmEnv().task)
        assert (shield.residual is None) == (stored["residual"] is None)
        assert (shield.filter.name if shield.filter else None) == stored["filter"]


def test_the_shipped_agents_cover_every_kind_of_shield():
    kinds = {json.dumps(json.loads(p.read_text()).get("safety", {})) for p in AGENTS}
    assert "{}" in kinds and len(kinds) >= 3
    assert any('"residual": "funnel-lin"' in k for k in kinds)


def test_filter_kwargs_reach_the_filter_and_the_json_form():
    task = FunnelArmEnv().task
    spec = SafetySpec(filter_name="predictive", filter_kwargs={"window": 7, "search": 0})
    assert spec.to_dict() == {
        "residual": None,
        "residual_bound": None,
        "filter": "predictive",
        "filter_kwargs": {"window": 7, "search": 0},
    }
    assert SafetySpec.from_dict(spec.to_dict()) == spec
    filt = spec.build_shield(task).filter
    assert isinstance(filt, PredictiveFilter) and (filt.window, filt.search) == (7, 0)
    with pytest.raises(ValueError, match=r"filter_kwargs \['window'\] given without a filter"):
        SafetySpec(filter_kwargs={"window": 3})
    with pytest.raises(ValueError, match="filter_kwargs must be a mapping"):
        SafetySpec(filter_name="predictive", filter_kwargs=[("window", 3)])


@pytest.mark.parametrize(
    ("doc", "words"),
    [
        (["funnel-lin"], "safety must be a mapping"),
        ({"residual": "funnel-lin", "bound": 1.0}, "safety: unknown keys ['bound']"),
        ({"residual": "pid", "residual_bound": 1.0, "filter": None}, "residual must be one of"),
        ({"residual": None, "residual_bound": None, "filter": "mpsc"}, "filter_name must be one of"),
    ],
)
def test_from_dict_refuses_what_is_not_a_safety_entry(doc, words):
    with pytest.raises(ValueError, match="^" + words.replace("[", r"\[").replace("]", r"\]")):
        SafetySpec.from_dict(doc)


def test_a_spec_is_frozen_hashable_and_picklable():
    spec = SafetySpec("funnel-lin", 1.0, "predictive")
    with pytest.raises(dataclasses.FrozenInstanceError):
        spec.residual_bound = 3.0  # type: ignore[misc]
    assert pickle.loads(pickle.dumps(spec)) == spec  # sweep jobs carry it to worker processes
    assert len({spec, SafetySpec("funnel-lin", 1.0, "predictive"), SafetySpec()}) == 2
    assert not SafetySpec() and SafetySpec.from_dict({}) == SafetySpec() == SafetySpec.from_dict(None)
    assert SafetySpec().to_dict() == {}


def test_the_registry_offers_every_filter_in_one_order():
    assert FILTER_NAMES == tuple(FILTERS) == ("threshold", "predictive", "robust", "robust-single")


def test_wrappers_take_a_spec_or_a_shield_but_not_both_with_keywords():
    task = FunnelArmEnv().task
    with pytest.raises(ValueError, match="either shield or residual/filter arguments"):
        SafeActionWrapper(gym.make("FunnelArm-v0"), SafetySpec("funnel-lin"), filter_name="predictive")
    with pytest.raises(ValueError, match="shield must be a baselines.safety.Shield or SafetySpec, got dict"):
        SafeVectorEnv(FunnelArmVectorEnv(2), {"residual": "funnel-lin"})
    with pytest.raises(ValueError, match=r"got str \(a filter by name: filter_name='robust'\)"):
        SafeActionWrapper(gym.make("FunnelArm-v0"), "robust")
    built = Shield(task, "funnel-lin", 1.5)
    assert SafeActionWrapper(gym.make("FunnelArm-v0"), built).shield is built


@pytest.mark.parametrize(
    ("argv", "line"),
    [
        (
            ["evaluate", "--policy", "lqr", "--residual-bound", "2"],
            "funnel-arm evaluate: --residual-bound needs a residual (--residual NAME)",
        ),
        (
            ["evaluate", "--policy", "lqr", "--residual", "pid"],
            f"funnel-arm evaluate: --residual must be one of {POLICY_NAMES} (the base policy), got 'pid'",
        ),
        (
            ["evaluate", "--policy", "lqr", "--residual", "funnel-lin", "--residual-bound", "2000"],
            "funnel-arm evaluate: --residual-bound must lie in (0, 1000] N m, got 2000.0",
        ),
    ],
)
def test_the_cli_messages_name_the_flags(argv, line, capsys):
    assert main(argv) == 2
    assert capsys.readouterr().err == line + "\n"


def test_the_zoo_wrapper_builds_its_shield_from_a_spec():
    from train.wrappers import FunnelArmTraining

    env = FunnelArmTraining(gym.make("FunnelArm-v0"), residual="funnel-lin", filter_name="predictive")
    shield = env.env.shield
    assert shield.residual.residual_bound == DEFAULT_RESIDUAL_BOUND and shield.filter.name == "predictive"
    with pytest.raises(ValueError, match=r"^residual_bound needs a residual"):
        FunnelArmTraining(gym.make("FunnelArm-v0"), residual_bound=1.0, filter_name="predictive")
