"""The reward's intervention term behind a shield: its value, its checks, the run's JSON, resume and compare."""

from __future__ import annotations

import json
import shlex

import numpy as np
import pytest

from funnel_env.errors import ParamError
from tests.conftest import require, tiny_hyperparams

require("rl")

from stable_baselines3.common.vec_env import DummyVecEnv  # noqa: E402

import funnel_env  # noqa: E402, F401
from baselines.safety import SafetySpec  # noqa: E402
from funnel_arm import cli  # noqa: E402
from funnel_arm.commands import train as train_command  # noqa: E402
from train.config import MAX_INTERVENTION_PENALTY  # noqa: E402
from train.run_config import TrainConfig  # noqa: E402
from train.safe_vec import SafeVecEnv  # noqa: E402
from train.trainer import train  # noqa: E402


def _venv(n: int = 4):
    import gymnasium as gym

    return DummyVecEnv([lambda: gym.make("FunnelArm-v0", scenario="random", normalize_action=True)] * n)


def _rollout(w: float, steps: int = 40):
    """Rewards and infos of one seeded rollout of random actions behind the robust filter, penalty ``w``."""
    venv = SafeVecEnv(_venv(), SafetySpec(filter_name="robust"), intervention_penalty=w)
    venv.seed(3)
    venv.reset()
    rng = np.random.default_rng(0)
    rewards, infos = [], []
    for _ in range(steps):
        _, r, _, info = venv.step(rng.uniform(-1, 1, (venv.num_envs, 1)))
        rewards.append(np.array(r, dtype=float))
        infos.append(info)
    return np.array(rewards), infos


def test_the_penalty_is_w_times_the_changed_torque_over_u_max():
    base, infos0 = _rollout(0.0)
    cut, infos = _rollout(2.5)
    changed = np.array([[abs(i["u_applied"] - i["u_agent"]) for i in step] for step in infos])
    assert changed.max() > 0.5  # the filter did replace torques of the random agent
    u_max = 5.0
    np.testing.assert_allclose(base - cut, 2.5 * changed / u_max, rtol=0, atol=1e-5)
    np.testing.assert_allclose([[i["intervention_penalty"] for i in s] for s in infos], 2.5 * changed / u_max)
    # the applied torques and the observations are those without the penalty: only the reward changes
    assert [[i["u_applied"] for i in s] for s in infos] == [[i["u_applied"] for i in s] for s in infos0]
    assert all("intervention_penalty" not in i for s in infos0 for i in s)


@pytest.mark.parametrize("value", [-0.1, MAX_INTERVENTION_PENALTY + 1, float("nan"), float("inf"), True, "1"])
def test_a_bad_penalty_is_named_with_its_range(value):
    with pytest.raises(ParamError, match=r"^intervention_penalty must be a number in \[0, 100\]") as info:
        TrainConfig(safety=SafetySpec(filter_name="robust"), intervention_penalty=value)
    assert info.value.param == "intervention_penalty"
    with pytest.raises(ParamError, match="^intervention_penalty"):
        SafeVecEnv(_venv(1), SafetySpec(filter_name="robust"), intervention_penalty=value)


def test_a_penalty_needs_a_shield_and_the_command_line_names_its_flag():
    with pytest.raises(ParamError, match="needs a residual or a safety filter") as info:
        TrainConfig(intervention_penalty=1.0)
    parser = next(a for a in cli.build_parser()._actions if a.dest == "command").choices["train"]
    flags = cli.flag_map(parser, train_command.PARAM_FLAGS)
    assert cli.error_line(info.value, flags).startswith("--intervention-penalty needs")


def test_to_command_writes_the_penalty_and_parses_back(tmp_path):
    cfg = TrainConfig(safety=SafetySpec(filter_name="robust"), intervention_penalty=1.5)
    line = cfg.to_command(tmp_path / "r")
    assert "--filter robust --intervention-penalty 1.5 --no-progress" in line
    args = cli.build_parser().parse_args(shlex.split(line)[1:])
    assert train_command.config_of(args) == cfg
    assert "--intervention-penalty" not in TrainConfig(safety=SafetySpec(filter_name="robust")).to_command("r")
    assert cfg.identity()["intervention_penalty"] == 1.5


@pytest.mark.slow
def test_a_run_records_its_penalty_and_a_resume_with_another_is_refused(tmp_path):
    hp = tiny_hyperparams(tmp_path, "sac")

    def cfg(timesteps: int, w: float) -> TrainConfig:
        return TrainConfig(
            algo="sac",
            scenario="paper",
            timesteps=timesteps,
            hyperparams=hp,
            eval_freq=0,
            checkpoint_freq=200,
            safety=SafetySpec(filter_name="robust"),
            intervention_penalty=w,
        )

    stem = train(cfg(200, 0.5), tmp_path / "run", progress_bar=False)
    doc = json.loads(stem.with_suffix(".json").read_text())
    assert doc["intervention_penalty"] == 0.5 and doc["safety"]["filter"] == "robust"
    with pytest.raises(ValueError, match="intervention_penalty"):
        train(cfg(400, 0.0), tmp_path / "run", resume=True, progress_bar=False)
    stem = train(cfg(400, 0.5), tmp_path / "run", resume=True, progress_bar=False)
    assert json.loads(stem.with_suffix(".json").read_text())["timesteps_done"] == 400
    plain = train(cfg(200, 0.0), tmp_path / "plain", progress_bar=False)
    assert "intervention_penalty" not in json.loads(plain.with_suffix(".json").read_text())
