"""TrainConfig: checked once when made (each bad field named), its command line and its run identity."""

from __future__ import annotations

import shlex
import shutil
from pathlib import Path

import pytest

from tests.conftest import require

require("rl")

from baselines.safety import SafetySpec  # noqa: E402
from funnel_arm import cli  # noqa: E402
from funnel_arm.commands import train as train_command  # noqa: E402
from funnel_env.errors import ParamError  # noqa: E402
from runner.seeds import TRAIN_SEED_LIMIT  # noqa: E402
from train.run_config import COMMAND_PARAMS, HyperparamError, TrainConfig, option  # noqa: E402
from train.runs import RUN_IDENTITY  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]


def _train_parser():
    parser = cli.build_parser()
    return next(a for a in parser._actions if a.dest == "command").choices["train"]


@pytest.mark.parametrize(
    ("field", "value", "words"),
    [
        ("algo", "dqn", "must be one of"),
        ("scenario", "moon", "scenario must be one of"),
        ("timesteps", 0, "integer in [1, 1000000000]"),
        ("timesteps", 1.5, "integer in [1, 1000000000]"),
        ("timesteps", 10**19, "integer in [1, 1000000000]"),
        ("seed", TRAIN_SEED_LIMIT, f"[0, {TRAIN_SEED_LIMIT})"),
        ("seed", True, "integer"),
        ("n_envs", 0, "integer in [1, "),
        ("n_envs", 10**9, "integer in [1, "),
        ("hyperparams", "no-such.yml", "is not a file"),
        ("eval_freq", -1, "integer >= 0"),
        ("eval_episodes", 0, "integer >= 1"),
        ("checkpoint_freq", -1, "integer >= 0"),
        ("env_overrides", {"bogus": 1}, "unknown argument"),
        ("env_overrides", {"dt": 0}, "dt must be"),
        ("env_overrides", [("dt", 0.01)], "dict of keyword arguments"),
        ("safety", {"residual": "lqr"}, "SafetySpec"),
    ],
)
def test_each_bad_field_is_named_by_the_constructor(field, value, words):
    with pytest.raises(ParamError) as info:
        TrainConfig(**{field: value})
    err = info.value
    assert err.param == field and str(err).startswith(field) and words in str(err), str(err)
    assert "--" not in str(err)  # the library names its parameters, not the command's flags


def test_the_command_line_names_each_field_by_its_flag():
    flags = cli.flag_map(_train_parser(), train_command.PARAM_FLAGS)
    for field, flag in (
        ("timesteps", "--timesteps"),
        ("eval_episodes", "--eval-episodes"),
        ("checkpoint_freq", "--checkpoint-freq"),
        ("env_overrides", "--env-kwarg"),
    ):
        value = {"env_overrides": {"bogus": 1}}.get(field, -5)
        with pytest.raises(ParamError) as info:
            TrainConfig(**{field: value})
        assert cli.error_line(info.value, flags).startswith(flag), cli.error_line(info.value, flags)


def test_a_bad_hyperparameter_file_names_the_file(tmp_path):
    path = tmp_path / "hp.yml"
    path.write_text((ROOT / "train/hyperparams/sac.yml").read_text().replace("gamma: 0.99", "gamma: 2"))
    with pytest.raises(HyperparamError) as info:
        TrainConfig(hyperparams=path)
    assert (info.value.file, str(info.value)) == (str(path), f"{path}: {info.value.reason}")
    assert "gamma" in info.value.reason


def test_options_are_the_train_commands_own_flags():
    """to_command() spells each parameter by argparse's rule: the train parser's flags are that rule's."""
    flags = cli.flag_map(_train_parser(), {})
    assert {p: flags[p] for p in COMMAND_PARAMS} == {p: option(p) for p in COMMAND_PARAMS}


def _configs(tmp_path: Path) -> list[TrainConfig]:
    hp = tmp_path / "h p" / "sac.yml"  # a space: quoted in the command line
    hp.parent.mkdir()
    shutil.copy(ROOT / "train/hyperparams/sac.yml", hp)
    return [
        TrainConfig(),
        TrainConfig(
            algo="ppo",
            scenario="paper",
            timesteps=300,
            seed=7,
            n_envs=2,
            eval_freq=0,
            eval_episodes=3,
            checkpoint_freq=0,
        ),
        TrainConfig(
            algo="sac",
            timesteps=180_000,
            seed=2,
            n_envs=1,
            hyperparams=str(hp),
            safety=SafetySpec("funnel-lin", 1.0, "predictive"),
        ),
        TrainConfig(
            algo="td3",
            env_overrides={"tracking_weight": 2.5, "x0": [0.1, 0.0, 0.0, 0.0], "u_max": 50},
            safety=SafetySpec(filter_name="robust"),
        ),
        TrainConfig(safety=SafetySpec("funnel-lin")),  # the default bound, written as a number
    ]


def test_to_command_parses_back_to_an_equal_config(tmp_path):
    parser = cli.build_parser()
    for cfg in _configs(tmp_path):
        for resume in (False, True):
            line = cfg.to_command(tmp_path / "r u n", resume)
            argv = shlex.split(line)
            assert argv[:2] == ["funnel-arm", "train"], line
            args = parser.parse_args(argv[1:])
            assert train_command.config_of(args) == cfg, line
            assert (args.out, args.resume, args.no_progress) == (str(tmp_path / "r u n"), resume, True)


def test_to_command_is_the_command_line_a_sweep_run_records(tmp_path):
    """The ``command`` of a sweep run's JSON, as the sweep wrote it before the configuration existed."""
    cfg = _configs(tmp_path)[2]
    hp = shlex.quote(cfg.hyperparams)
    assert cfg.to_command("/r u/sac-res-filter/seed-2", resume=True) == (
        "funnel-arm train --algo sac --scenario random --timesteps 180000 --seed 2 --out '/r u/sac-res-filter/seed-2' "
        f"--n-envs 1 --eval-freq 10000 --eval-episodes 20 --checkpoint-freq 10000 --hyperparams {hp} "
        "--residual funnel-lin --residual-bound 1.0 --filter predictive --resume --no-progress"
    )
    plain = TrainConfig(algo="ppo", timesteps=300_000, seed=0, n_envs=16)
    assert plain.to_command("/r/ppo/seed-0") == (
        "funnel-arm train --algo ppo --scenario random --timesteps 300000 --seed 0 --out /r/ppo/seed-0 --n-envs 16 "
        "--eval-freq 10000 --eval-episodes 20 --checkpoint-freq 10000 --no-progress"
    )


def test_identity_is_the_run_identity_of_its_run():
    cfg = TrainConfig(
        algo="ppo", seed=4, env_overrides={"tracking_weight": 2.0}, safety=SafetySpec(filter_name="robust")
    )
    ident = cfg.identity()
    assert tuple(ident) == RUN_IDENTITY
    assert (ident["algo"], ident["seed"], ident["n_envs"], ident["safety"]) == (
        "ppo",
        4,
        16,
        {"residual": None, "residual_bound": None, "filter": "robust"},
    )
    assert ident["env_kwargs"]["tracking_weight"] == 2.0 and ident["env_kwargs"]["scenario"] == "random"
    other = cfg.with_seed(5)
    assert other.identity() == {**ident, "seed": 5} and other.run is cfg.run  # the file is not read again
    with pytest.raises(ParamError, match="^seed must be"):
        cfg.with_seed(-1)


def test_a_config_is_frozen_and_equal_by_its_fields():
    a, b = TrainConfig(algo="ppo", seed=1), TrainConfig(algo="ppo", seed=1)
    assert a == b and a != TrainConfig(algo="ppo", seed=2)
    with pytest.raises(AttributeError):
        a.seed = 3  # type: ignore[misc]
