"""Training and evaluation behind a shield: flags, the run's JSON, violations during training, evaluate/compare."""

from __future__ import annotations

import json

import numpy as np
import pytest

from funnel_env.errors import ParamError
from tests.conftest import require, tiny_hyperparams

require("rl")

from stable_baselines3.common.vec_env import VecEnvWrapper  # noqa: E402

import funnel_env  # noqa: E402, F401
from baselines.safety import SafetySpec  # noqa: E402
from funnel_arm.cli import main  # noqa: E402
from funnel_arm.experiments.evaluate import shielded  # noqa: E402
from runner.rollout import resolve_policy, run_episodes  # noqa: E402
from train import trainer as train_mod  # noqa: E402
from train.run_config import TrainConfig  # noqa: E402
from train.runs import VIOLATION_KEYS  # noqa: E402
from train.trainer import train  # noqa: E402

pytestmark = pytest.mark.slow  # most tests of this file take more than a few seconds


class _Recorder(VecEnvWrapper):
    """Keeps every step's infos and dones, independently of the training callback."""

    steps: list = []

    def reset(self):
        return self.venv.reset()

    def step_wait(self):
        obs, rew, dones, infos = self.venv.step_wait()
        _Recorder.steps.append(([dict(i) for i in infos], np.array(dones)))
        return obs, rew, dones, infos


def _recount(steps) -> dict[str, int]:
    n = len(steps[0][0])
    flags = [[False, False] for _ in range(n)]
    out = dict.fromkeys(VIOLATION_KEYS, 0)
    for infos, dones in steps:
        for i, (info, done) in enumerate(zip(infos, dones, strict=True)):
            f, b = info["funnel_ratio"] >= 1.0 or np.isnan(info["funnel_ratio"]), not info["beta_margin"] > 0.0
            out["violation_steps"] += f or b
            flags[i][0] |= f
            flags[i][1] |= b
            if done:
                out["episodes"] += 1
                out["funnel_violation_episodes"] += flags[i][0]
                out["beta_exit_episodes"] += flags[i][1]
                flags[i] = [False, False]
    return out


@pytest.mark.parametrize("algo", ["sac", "ppo"])
def test_training_violation_counts_match_a_recount_from_the_episodes(tmp_path, monkeypatch, algo):
    make = train_mod.make_train_env
    monkeypatch.setattr(train_mod, "make_train_env", lambda *a, **k: _Recorder(make(*a, **k)))
    _Recorder.steps = []
    hp = tiny_hyperparams(tmp_path, algo)
    # short episodes of the paper task with large random torques: many episodes, many of them violating
    stem = train(
        TrainConfig(
            algo=algo,
            scenario="paper",
            timesteps=800,
            seed=0,
            hyperparams=hp,
            eval_freq=400,
            eval_episodes=2,
            checkpoint_freq=0,
            env_overrides={"horizon": 0.5, "u_max": 50.0},
        ),
        tmp_path / "run",
        progress_bar=False,
    )
    doc = json.loads(stem.with_suffix(".json").read_text())
    counts = doc["training_violations"]
    assert counts == _recount(_Recorder.steps)
    assert counts["episodes"] > 3 and counts["funnel_violation_episodes"] + counts["beta_exit_episodes"] > 0
    assert doc["safety"] == {}
    assert "time_to_success" in doc


def test_a_filtered_residual_run_records_its_shield_and_keeps_the_funnel(tmp_path):
    hp = tiny_hyperparams(tmp_path, "sac")
    stem = train(
        TrainConfig(
            algo="sac",
            scenario="paper",
            timesteps=600,
            seed=0,
            hyperparams=hp,
            eval_freq=300,
            eval_episodes=1,
            checkpoint_freq=300,
            safety=SafetySpec("funnel-lin", 1.5, "predictive"),
        ),
        tmp_path / "safe",
        progress_bar=False,
    )
    doc = json.loads(stem.with_suffix(".json").read_text())
    assert doc["safety"] == {"residual": "funnel-lin", "residual_bound": 1.5, "filter": "predictive"}
    tv = doc["training_violations"]
    assert tv["episodes"] >= 1 and tv["funnel_violation_episodes"] == tv["beta_exit_episodes"] == 0
    assert tv["violation_steps"] == 0
    spec = resolve_policy(str(stem.with_suffix(".zip")))
    assert spec.safety == SafetySpec("funnel-lin", 1.5, "predictive")  # evaluated behind the same shield
    assert spec.safety.to_dict() == doc["safety"]
    s = run_episodes(spec, "paper", [2_000_000]).summary()
    assert s["success_rate"] == 1.0 and s["intervention_fraction"] is not None
    # a resume with another shield is refused
    with pytest.raises(ValueError, match="safety"):
        train(
            TrainConfig(
                algo="sac",
                scenario="paper",
                timesteps=900,
                seed=0,
                hyperparams=hp,
                safety=SafetySpec("funnel-lin", 1.5),
            ),
            tmp_path / "safe",
            resume=True,
            progress_bar=False,
        )


def test_residual_agent_starts_as_its_base_policy(tmp_path):
    hp = tiny_hyperparams(tmp_path, "sac", learning_starts=10_000)  # no gradient step: the zero-initialised agent
    stem = train(
        TrainConfig(
            algo="sac",
            scenario="paper",
            timesteps=300,
            seed=0,
            hyperparams=hp,
            eval_freq=0,
            checkpoint_freq=0,
            safety=SafetySpec("funnel-lin"),
        ),
        tmp_path / "res",
        progress_bar=False,
    )
    agent = run_episodes(resolve_policy(str(stem.with_suffix(".zip"))), "paper", [2_000_000], record=True)
    base = run_episodes(resolve_policy("funnel-lin"), "paper", [2_000_000], record=True)
    np.testing.assert_allclose(agent.u, base.u, atol=1e-9)


@pytest.mark.parametrize(
    ("args", "name"),
    [
        (("funnel-lin", 0.0, None), "residual_bound"),
        (("funnel-lin", float("nan"), None), "residual_bound"),
        (("funnel-lin", -1.0, None), "residual_bound"),
        (("pid", 1.0, None), "residual"),
        ((None, None, "cbf"), "filter_name"),
        ((None, 1.0, None), "residual_bound"),
    ],
)
def test_bad_shields_are_value_errors_naming_the_parameter(args, name):
    with pytest.raises(ParamError, match=name) as exc:
        SafetySpec(*args)
    assert exc.value.param == name


def test_random_agent_behind_the_predictive_filter_keeps_the_paper_funnel_and_is_seeded():
    spec = shielded(resolve_policy("random"), SafetySpec(filter_name="predictive"))
    assert spec.name == "random+predictive"
    a = run_episodes(spec, "paper", [2_000_000], record=True)
    b = run_episodes(spec, "paper", [2_000_000], record=True)
    np.testing.assert_array_equal(a.u, b.u)
    s = a.summary()
    assert s["success_rate"] == 1.0 and s["violation_fraction"] == 0.0 and 0.0 < s["intervention_fraction"] < 1.0
    bare = run_episodes(resolve_policy("random"), "paper", [2_000_000]).summary()
    assert bare["success_rate"] == 0.0  # the same random agent without the filter fails


def test_cli_evaluate_and_compare_take_the_shield_flags(tmp_path, capsys):
    assert main(["evaluate", "--policy", "random", "--filter", "predictive", "--scenario", "paper"]) == 0
    out = capsys.readouterr().out
    assert "random+predictive" in out and "intervention_fraction" in out
    code = main(
        [
            "compare",
            "--out",
            str(tmp_path / "c"),
            "--policies",
            "funnel-lin",
            "--agents",
            "--scenarios",
            "paper",
            "--residual",
            "funnel-lin",
            "--residual-bound",
            "1",
        ]
    )
    assert code == 0
    assert (tmp_path / "c" / "paper_shield.png").stat().st_size > 1000
    rows = (tmp_path / "c" / "benchmark.csv").read_text().splitlines()
    assert ",intervention_fraction,mean_correction," in rows[0]
    assert rows[1].startswith("funnel-lin+res(funnel-lin),paper")
    with pytest.raises(SystemExit) as e:
        main(["evaluate", "--policy", "lqr", "--residual", "funnel-lin", "--residual-bound", "0"])
    assert e.value.code == 2
