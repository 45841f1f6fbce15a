"""A training run's configuration, checked once when it is made: :class:`TrainConfig`.

``funnel-arm train``, the sweep, tuning and ``compare --retrain`` build a :class:`TrainConfig`, and
:func:`train.trainer.train` takes it. Its constructor checks every field and reads the hyperparameter file
(:func:`train.config.load_hyperparams`), checks the algorithm's keyword arguments and builds the environment
once with the composed keyword arguments, so a bad value fails before any work; nothing after it checks
again. What it derives is :attr:`TrainConfig.run` (:class:`ResolvedRun`)::

    from train.run_config import TrainConfig

    cfg = TrainConfig(algo="ppo", scenario="random", timesteps=100_000, seed=3)
    cfg.identity()               # the RUN_IDENTITY keys of its run (train.runs.RUN_IDENTITY)
    cfg.to_command("runs/ppo")   # the funnel-arm train line that trains it
    train(cfg, "runs/ppo")       # train.trainer.train

A bad value is a :class:`~funnel_env.errors.ParamError` naming the field (the command line prints its flag);
what is wrong in a hyperparameter file is a :class:`HyperparamError` naming the file.
"""

from __future__ import annotations

import copy
import math
import re
import shlex
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from baselines.safety.spec import SafetySpec
from funnel_env.errors import PARAM, ParamError
from funnel_env.vector import MAX_ARM_STEPS
from runner.seeds import ALGOS, ENV_ID, TRAIN_SEED_LIMIT
from train.config import (
    HYPERPARAMS_DIR,
    SCHEDULE_KEYS,
    check_intervention_penalty,
    check_timesteps,
    read_hyperparams,
    split_hyperparams,
)

__all__ = [
    "COMMAND_PARAMS",
    "EnvKwargsError",
    "HyperparamError",
    "MultiParamError",
    "ResolvedRun",
    "TrainConfig",
    "check_seed",
    "option",
]

COMMAND_PARAMS = (
    "algo",
    "scenario",
    "timesteps",
    "seed",
    "out",
    "n_envs",
    "eval_freq",
    "eval_episodes",
    "checkpoint_freq",
    "hyperparams",
    "env_kwarg",
    "residual",
    "residual_bound",
    "filter",
    "intervention_penalty",
    "resume",
    "no_progress",
)
"""The parameters of ``funnel-arm train`` in the order :meth:`TrainConfig.to_command` writes them, named as the
command's parser names them (its options' ``dest``); each is written as its option, :func:`option`."""


def option(param: str) -> str:
    """The command-line option of a command parameter: argparse's rule, ``n_envs`` -> ``--n-envs``.

    The train command's parser gives each option the ``dest`` of this rule, so that this is its flag (a test
    compares the two).
    """
    return "--" + param.replace("_", "-")


_OTHER = re.compile(r"\{param:([A-Za-z_][A-Za-z0-9_]*)\}")
"""Where a message names another parameter: ``{param:NAME}``."""


class MultiParamError(ParamError):
    """A ParamError whose message names other parameters of the same call too, ``{param:NAME}`` in its template.

    The other parameters are named as :attr:`param` is: by their names (``str()``); on the command line by the
    flags of the command's map when :meth:`naming` is given it, else (told with a flag) by their options
    (:func:`option`)::

        MultiParamError("out", "{param}: holds a run; continue it with {param:resume}")
        # Python: "out: holds a run; continue it with resume"; the command line: "--out: ... with --resume"
    """

    def naming(self, name: str, others: Mapping[str, str] | None = None) -> str:
        """The message with ``name`` for :attr:`param` and each other parameter named alike."""
        if others is None and name.startswith("-"):  # told with a flag, without the command's map
            others = {o: option(o) for o in _OTHER.findall(self.template)}
        text = _OTHER.sub(lambda m: (others or {}).get(m.group(1), m.group(1)), self.template)
        return text.replace(PARAM, name)


class EnvKwargsError(ParamError):
    """The environment refused its composed keyword arguments: a ParamError of ``env_overrides``;
    :attr:`reason` is the environment's message."""

    def __init__(self, param: str, template: str, reason: str = "") -> None:
        self.reason = reason
        super().__init__(param, template)

    def __reduce__(self) -> tuple[type[EnvKwargsError], tuple[str, str, str]]:  # type: ignore[override]
        return (type(self), (self.param, self.template, self.reason))


class HyperparamError(ValueError):
    """A hyperparameter file that cannot be used.

    ``str()`` is the message of ``funnel-arm train``; :attr:`file` is the file as the configuration names it
    and :attr:`reason` what is wrong (the message without the file's name in front, where it has it), so that
    a caller that names the file differently (the sweep: ``--hyperparams FILE: REASON``) can.
    """

    def __init__(self, file: str, reason: str, message: str) -> None:
        self.file, self.reason = file, reason
        super().__init__(message)

    def __reduce__(self) -> tuple[type[HyperparamError], tuple[str, str, str]]:  # survives a process pool or Ray
        return (type(self), (self.file, self.reason, str(self)))


@dataclass(frozen=True)
class ResolvedRun:
    """What a :class:`TrainConfig` derives from its hyperparameter file when it is made.

    Attributes
    ----------
    cls : type
        The stable-baselines3 class of the algorithm.
    hp_raw : dict
        The file's ``FunnelArm-v0`` entry as read (recorded in the run's JSON).
    hp : dict
        :func:`train.config.split_hyperparams` of it.
    hp_name : str
        The file as the run's JSON names it (``hyperparams_file``).
    total : int
        Steps in total: ``timesteps``, default the file's ``n_timesteps``.
    n_envs : int
        Parallel environments: ``n_envs``, default the file's.
    env_kwargs : dict
        The training environment's keyword arguments: the training defaults, the file's ``env_wrapper``
        entry, the overrides and the scenario.
    """

    cls: Any
    hp_raw: dict[str, Any]
    hp: dict[str, Any]
    hp_name: str
    total: int
    n_envs: int
    env_kwargs: dict[str, Any]


def check_seed(seed: Any) -> int:
    """``seed`` if it is a training seed (an integer in ``[0, TRAIN_SEED_LIMIT)``), else a ParamError naming it."""
    if isinstance(seed, bool) or not (isinstance(seed, int) and 0 <= seed < TRAIN_SEED_LIMIT):
        raise ParamError(
            "seed",
            f"{{param}} must be an integer in [0, {TRAIN_SEED_LIMIT}) (evaluation uses seeds above), got {seed!r}",
        )
    return seed


def _int_at_least(name: str, v: Any, lo: int, optional: bool = False) -> None:
    if optional and v is None:
        return
    if isinstance(v, bool) or not isinstance(v, int) or v < lo:
        raise ParamError(name, f"{{param}} must be an integer >= {lo}, got {v!r}")


@dataclass(frozen=True)
class TrainConfig:
    """One training run's settings, checked when made (every field; the hyperparameter file read once).

    Parameters
    ----------
    algo : {"ppo", "sac", "td3"}
    scenario : str
        Training scenario (episodes drawn from seeds below :data:`runner.seeds.TRAIN_SEED_LIMIT`).
    timesteps : int, optional
        Total environment steps, in ``[1, train.config.MAX_TIMESTEPS]`` (default: the file's ``n_timesteps``).
    seed : int
        ``0 <= seed < TRAIN_SEED_LIMIT``; sub-environment ``i`` is seeded with ``seed + i``.
    n_envs : int, optional
        Parallel environments, in ``[1, MAX_ARM_STEPS]`` (:data:`funnel_env.vector.MAX_ARM_STEPS`; default: the
        file's ``n_envs``).
    hyperparams : str or Path, optional
        A zoo-format file (default ``train/hyperparams/<algo>.yml``); kept as the string it is given as.
    eval_freq : int
        Steps between held-out evaluations (0: none).
    eval_episodes : int
        Held-out episodes per evaluation, >= 1.
    checkpoint_freq : int
        Steps between checkpoints (0: at the end only).
    env_overrides : dict
        Environment keyword arguments over the file's.
    safety : SafetySpec
        A residual and/or a safety filter to train behind (:class:`baselines.safety.SafetySpec`); the run's
        JSON records it under ``safety``.
    intervention_penalty : float
        In [0, :data:`train.config.MAX_INTERVENTION_PENALTY`], only with a shield: the reward is lowered by this
        times the torque the shield changed over u_max (:class:`train.safe_vec.SafeVecEnv`); the run's JSON
        records it when it is not 0.

    Raises
    ------
    ParamError
        Naming the field of a bad value (``env_overrides`` also for the file's ``env_wrapper`` entry, with which
        it is composed).
    HyperparamError
        For a hyperparameter file that cannot be read or whose values the algorithm does not take.
    """

    algo: str = "sac"
    scenario: str = "random"
    timesteps: int | None = None
    seed: int = 0
    n_envs: int | None = None
    hyperparams: str | Path | None = None
    eval_freq: int = 10_000
    eval_episodes: int = 20
    checkpoint_freq: int = 10_000
    env_overrides: dict[str, Any] = field(default_factory=dict)
    safety: SafetySpec = field(default_factory=SafetySpec)
    intervention_penalty: float = 0.0
    run: ResolvedRun = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        from funnel_env.scenarios import get_scenario

        try:
            get_scenario(self.scenario)
        except ValueError as exc:
            raise ParamError("scenario", f"{{param}}: {exc}") from None
        check_seed(self.seed)
        _int_at_least("eval_freq", self.eval_freq, 0)
        _int_at_least("eval_episodes", self.eval_episodes, 1)
        _int_at_least("checkpoint_freq", self.checkpoint_freq, 0)
        if self.timesteps is not None:
            check_timesteps(self.timesteps)
        if self.n_envs is not None and (
            isinstance(self.n_envs, bool) or not isinstance(self.n_envs, int) or not 1 <= self.n_envs <= MAX_ARM_STEPS
        ):
            raise ParamError("n_envs", f"{{param}} must be an integer in [1, {MAX_ARM_STEPS}], got {self.n_envs!r}")
        if self.algo not in ALGOS:
            raise ParamError("algo", f"{{param}} must be one of {list(ALGOS)}, got {self.algo!r}")
        if self.hyperparams is not None:
            object.__setattr__(self, "hyperparams", str(self.hyperparams))
            if not Path(self.hyperparams).is_file():
                raise ParamError("hyperparams", f"{{param}}: {self.hyperparams} is not a file")
        if not isinstance(self.env_overrides, dict) or not all(isinstance(k, str) for k in self.env_overrides):
            raise ParamError(
                "env_overrides", f"{{param}} must be a dict of keyword arguments, got {self.env_overrides!r}"
            )
        object.__setattr__(self, "env_overrides", dict(self.env_overrides))
        if not isinstance(self.safety, SafetySpec):
            raise ParamError(
                "safety", f"{{param}} must be a baselines.safety.SafetySpec, got {type(self.safety).__name__}"
            )
        object.__setattr__(self, "intervention_penalty", check_intervention_penalty(self.intervention_penalty))
        if self.intervention_penalty and not self.safety:
            raise ParamError("intervention_penalty", "{param} needs a residual or a safety filter to penalise")
        object.__setattr__(self, "run", self._resolve())

    def _resolve(self) -> ResolvedRun:
        """Read the hyperparameter file, check it against the algorithm, compose and check the env kwargs."""
        from runner.algos import algo_class

        cls = algo_class(self.algo)
        hp_name = str(self.hyperparams or f"train/hyperparams/{self.algo}.yml")
        try:
            hp_raw = read_hyperparams(
                Path(self.hyperparams) if self.hyperparams else HYPERPARAMS_DIR / f"{self.algo}.yml"
            )
            hp = split_hyperparams(hp_raw)
        except ValueError as exc:
            raise HyperparamError(hp_name, str(exc), str(exc)) from None
        _check_algo_kwargs(cls, hp["algo_kwargs"], hp_name)
        total = self.timesteps if self.timesteps is not None else hp["n_timesteps"]
        n_envs = self.n_envs if self.n_envs is not None else hp["n_envs"]
        from train.wrappers import TRAINING_DEFAULTS

        env_kwargs = {**TRAINING_DEFAULTS, **hp["env_kwargs"], **self.env_overrides, "scenario": self.scenario}
        _check_env_kwargs(env_kwargs)
        return ResolvedRun(cls, hp_raw, hp, hp_name, int(total), int(n_envs), env_kwargs)

    def with_seed(self, seed: int) -> TrainConfig:
        """The same run with another training seed (only the seed is checked: the rest is this one's)."""
        new = copy.copy(self)
        object.__setattr__(new, "seed", check_seed(seed))
        return new

    @property
    def total(self) -> int:
        """Steps in total (``timesteps``, default the hyperparameter file's)."""
        return self.run.total

    def identity(self) -> dict[str, Any]:
        """The run's :data:`train.runs.RUN_IDENTITY`: what a resumed run, a sweep's plan and a retraining agree on."""
        return {
            "algo": self.algo,
            "seed": self.seed,
            "scenario": self.scenario,
            "n_envs": self.run.n_envs,
            "env_kwargs": self.run.env_kwargs,
            "safety": self.safety.to_dict(),
            "intervention_penalty": self.intervention_penalty,
        }

    def penalty_dict(self) -> dict[str, float]:
        """``{"intervention_penalty": w}`` for a run with one, else ``{}`` (the run's JSON entry)."""
        return {"intervention_penalty": self.intervention_penalty} if self.intervention_penalty else {}

    def to_command(self, out: str | Path, resume: bool = False) -> str:
        """The ``funnel-arm train`` command line that trains this run into ``out`` (without a progress bar).

        Every field is written as given (the steps, the environments, the hyperparameter file, the environment
        overrides and the safety options only when given), so that the train command parses it back to an equal
        configuration.
        """
        given: dict[str, Any] = {
            "algo": self.algo,
            "scenario": self.scenario,
            "timesteps": self.timesteps,
            "seed": self.seed,
            "out": shlex.quote(str(out)),
            "n_envs": self.n_envs,
            "eval_freq": self.eval_freq,
            "eval_episodes": self.eval_episodes,
            "checkpoint_freq": self.checkpoint_freq,
            "hyperparams": shlex.quote(str(self.hyperparams)) if self.hyperparams else None,
            "env_kwarg": [shlex.quote(f"{k}={_yaml_value(v)}") for k, v in self.env_overrides.items()] or None,
            "residual": self.safety.residual,
            "residual_bound": repr(float(self.safety.residual_bound)) if self.safety.residual else None,
            "filter": self.safety.filter_name,
            "intervention_penalty": repr(self.intervention_penalty) if self.intervention_penalty else None,
            "resume": resume or None,
            "no_progress": True,
        }
        parts = ["funnel-arm train"]
        for param in COMMAND_PARAMS:
            v = given[param]
            if v is True:
                parts.append(option(param))
            elif isinstance(v, list):
                parts += [f"{option(param)} {item}" for item in v]
            elif v is not None:
                parts.append(f"{option(param)} {v}")
        return " ".join(parts)


def _yaml_value(v: Any) -> str:
    """``v`` as the YAML value of a ``KEY=VALUE`` override (flow style, on one line)."""
    import yaml

    text = yaml.safe_dump(v, default_flow_style=True, width=math.inf).strip()
    return text[: -len("...")].strip() if text.endswith("\n...") or text.endswith("...") else text


# hyperparameters with a plain numeric meaning: name -> (kind, lower bound, lower bound included, upper bound)
_NUMERIC_HP: dict[str, tuple[type, float, bool, float | None]] = {
    "learning_rate": (float, 0.0, False, None),
    "gamma": (float, 0.0, True, 1.0),
    "gae_lambda": (float, 0.0, True, 1.0),
    "tau": (float, 0.0, False, 1.0),
    "clip_range": (float, 0.0, False, None),
    "vf_coef": (float, 0.0, True, None),
    "max_grad_norm": (float, 0.0, False, None),
    "target_policy_noise": (float, 0.0, True, None),
    "target_noise_clip": (float, 0.0, True, None),
    "batch_size": (int, 1, True, None),
    "buffer_size": (int, 1, True, None),
    "learning_starts": (int, 0, True, None),
    "n_steps": (int, 1, True, None),
    "n_epochs": (int, 1, True, None),
    "gradient_steps": (int, -1, True, None),
    "policy_delay": (int, 1, True, None),
}


def _check_algo_kwargs(cls: Any, kwargs: dict[str, Any], where: str) -> None:
    """HyperparamError for a key of the file that ``cls`` does not take, or a value of the wrong kind or range."""
    import inspect

    from stable_baselines3.common.utils import LinearSchedule

    allowed = set(inspect.signature(cls.__init__).parameters) - {"self", "env", "seed", "tensorboard_log", "verbose"}
    for key, v in kwargs.items():
        if key not in allowed:
            reason = f"unknown hyperparameter {key!r} for {cls.__name__} (allowed: {', '.join(sorted(allowed))})"
            raise HyperparamError(where, reason, f"{where}: {reason}")
        if key in SCHEDULE_KEYS and isinstance(v, LinearSchedule):
            continue  # checked when "lin_X" was parsed (train.config.linear_schedule)
        if key in _NUMERIC_HP:
            kind, lo, lo_in, hi = _NUMERIC_HP[key]
            ok_type = (isinstance(v, int) if kind is int else isinstance(v, (int, float))) and not isinstance(v, bool)
            ok = ok_type and math.isfinite(v) and (v >= lo if lo_in else v > lo) and (hi is None or v <= hi)
            if not ok:
                rng = f"{'>=' if lo_in else '>'} {lo}" + (f" and <= {hi}" if hi is not None else "")
                kind_name = "an integer" if kind is int else "a number"
                reason = f"hyperparameter {key} must be {kind_name} {rng}, got {v!r}"
                raise HyperparamError(where, reason, f"{where}: {reason}")


def _check_env_kwargs(env_kwargs: dict[str, Any]) -> None:
    """Build the environment once with ``env_kwargs``: a bad key or value is a ParamError of ``env_overrides``."""
    import gymnasium as gym

    import funnel_env  # noqa: F401 - registers FunnelArm-v0

    try:
        gym.make(ENV_ID, **env_kwargs).close()
    except (TypeError, ValueError) as exc:
        raise EnvKwargsError(
            "env_overrides", f"{{param}} (or the hyperparameters' env_wrapper): {exc}", str(exc)
        ) from None
