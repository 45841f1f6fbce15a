"""Train a stable-baselines3 agent (PPO, SAC, TD3) on FunnelArm-v0.

``funnel-arm train --algo sac --scenario random --timesteps 100000 --seed 0 --out runs/sac``

The hyperparameters come from ``train/hyperparams/<algo>.yml`` (rl-baselines3-zoo format, see
:mod:`train.config`). A run directory holds:

==========================  =====================================================================
``model.zip/.json``        the final agent: SB3 model with its VecNormalize statistics (weights as data,
                            :mod:`runner.weights`), and its description (algorithm, hyperparameters,
                            environment keyword arguments, seed, timesteps, command, wall time, versions)
``best.zip/.json``          the agent with the best periodic evaluation so far
``checkpoint/``             the latest resumable state: ``model.zip`` (model, optimizers, VecNormalize
                            statistics, replay buffer for SAC/TD3; nothing pickled) and ``state.json`` with
                            the timesteps done; every file is written to a temporary file in the same
                            directory and moved in place (``os.replace``)
``eval.csv``                periodic evaluation on held-out seeds: tracking metrics and violations
``tb/``                     TensorBoard logs (``eval/*`` holds the same metrics as ``eval.csv``)
==========================  =====================================================================

``--resume`` continues from ``checkpoint/``; Ctrl-C writes a checkpoint and exits (a Ctrl-C that arrives
during an optimizer step takes effect when the step is complete, so the checkpoint's optimizer state is
always whole; a checkpoint whose optimizer state is not is refused by name). The run directory is locked
while a run writes it (``.DIR.lock`` beside it): a second run into it ends at once naming the first one's
pid. A fresh run refuses a directory that holds anything of an earlier run (:data:`train.runs.RUN_ENTRIES`).
``--resume`` of a run that ended before its first checkpoint (a kill, a full disk) starts it again from step 0
in its place (with a note on stderr): nothing of it can be continued.
``eval.csv`` is rewritten whole at every evaluation (temporary file, fsync, ``os.replace``), so a kill
never cuts or glues rows, and a resumed run first drops its rows after the checkpoint. Every flag, the
hyperparameters and the environment keyword arguments are checked before any work.
"""

from __future__ import annotations

import json
import math
import signal
import sys
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from runner.agents import save_agent, versions
from runner.algos import algo_class
from runner.errors import CheckpointError
from runner.files import DirLock, atomic_write, probe_write, replace_dir
from runner.seeds import ENV_ID, EVAL_SEED_BASE, TRAIN_SEED_LIMIT
from train.config import SCHEDULE_KEYS, load_hyperparams, split_hyperparams
from train.runs import (
    RUN_ENTRIES,
    VIOLATION_KEYS,
    _optimizers,
    identity_mismatch,
    load_checkpoint,
    optimizer_damage,
    save_checkpoint,
)
from train.wrappers import TRAINING_DEFAULTS

if TYPE_CHECKING:
    from baselines.safety import SafetySpec

__all__ = [
    "algo_class",
    "make_train_env",
    "atomic_write",
    "save_agent",
    "save_checkpoint",
    "load_checkpoint",
    "train",
]


# -- environments ------------------------------------------------------------------------------------
def make_train_env(n_envs: int, seed: int, env_kwargs: dict[str, Any], safety: SafetySpec | None = None) -> Any:
    """The training VecEnv (with episode statistics): the one place that picks the implementation.

    ``n_envs > 1`` uses the package's native batched env (:func:`train.sb3_vec.make_sb3_vec_env`)
    when it exists; otherwise (and for one env) SB3's ``DummyVecEnv`` over ``gym.make``. Sub-environment
    ``i`` is seeded with ``seed + i``. With ``safety`` (a :class:`~baselines.safety.SafetySpec`) the env is wrapped in
    :class:`train.safe_vec.SafeVecEnv`: every action the algorithm sends, its random warm-up included,
    goes through the residual and the filter.
    """
    venv = _raw_train_env(n_envs, seed, env_kwargs)
    if safety:
        from train.safe_vec import SafeVecEnv

        venv = SafeVecEnv(venv, safety)
    return venv


def _raw_train_env(n_envs: int, seed: int, env_kwargs: dict[str, Any]) -> Any:
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import DummyVecEnv

    import funnel_env  # noqa: F401 - registers FunnelArm-v0

    if n_envs > 1:
        try:
            from train.sb3_vec import make_sb3_vec_env
        except ImportError:
            make_sb3_vec_env = None
        if make_sb3_vec_env is not None:
            return make_sb3_vec_env(n_envs, seed, monitor=True, **env_kwargs)
    return make_vec_env(ENV_ID, n_envs=n_envs, seed=seed, env_kwargs=env_kwargs, vec_env_cls=DummyVecEnv)


# -- files ---------------------------------------------------------------------------------------------


# -- optimizer steps and Ctrl-C --------------------------------------------------------------------------


def defer_interrupts(model: Any) -> dict[str, bool]:
    """Make every optimizer step of ``model`` atomic with respect to Ctrl-C.

    A SIGINT that arrives during ``optimizer.step()`` is held until the step is complete, then raised as
    :class:`KeyboardInterrupt` (only in the main thread, where Python handles signals). Returns a dict whose
    ``"cut"`` becomes True if a :class:`KeyboardInterrupt` still left a step half-way (from elsewhere than a
    signal): the optimizer state is then not trusted for a checkpoint.
    """
    flag = {"cut": False}
    for _, opt in _optimizers(model):
        if getattr(opt.step, "_funnel_arm_deferred", False):
            continue
        opt.step = _deferred_step(opt.step, flag)
    return flag


def _deferred_step(step: Callable[..., Any], flag: dict[str, bool]) -> Callable[..., Any]:
    def deferred(*args: Any, **kwargs: Any) -> Any:
        if threading.current_thread() is not threading.main_thread():
            return step(*args, **kwargs)
        pending: list[int] = []
        previous = signal.signal(signal.SIGINT, lambda signum, frame: pending.append(signum))
        try:
            result = step(*args, **kwargs)
        except KeyboardInterrupt:
            flag["cut"] = True
            raise
        finally:
            signal.signal(signal.SIGINT, previous)
        if pending:
            if callable(previous):
                previous(signal.SIGINT, None)  # default_int_handler raises KeyboardInterrupt
            elif previous != signal.SIG_IGN:
                raise KeyboardInterrupt
        return result

    deferred._funnel_arm_deferred = True  # type: ignore[attr-defined]
    return deferred


# -- periodic evaluation -----------------------------------------------------------------------------


# -- checks before any work ---------------------------------------------------------------------------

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


def check_algo_kwargs(cls: Any, kwargs: dict[str, Any], where: str) -> None:
    """Check the algorithm's keyword arguments from a hyperparameter file before any work.

    Parameters
    ----------
    cls : type
        The stable-baselines3 class.
    kwargs : dict
        ``split_hyperparams(...)["algo_kwargs"]``.
    where : str
        The file they came from (named in the messages).

    Raises
    ------
    ValueError
        For a key that ``cls`` does not take, or a value of the wrong kind or range.
    """
    import inspect

    from stable_baselines3.common.utils import LinearSchedule

    allowed = set(inspect.signature(cls.__init__).parameters) - {"self", "env", "seed", "tensorboard_log", "verbose"}
    for key, v in kwargs.items():
        if key not in allowed:
            raise ValueError(
                f"{where}: unknown hyperparameter {key!r} for {cls.__name__} (allowed: {', '.join(sorted(allowed))})"
            )
        if key in SCHEDULE_KEYS and isinstance(v, LinearSchedule):
            continue  # checked when "lin_X" was parsed (train.config.linear_schedule)
        if key in _NUMERIC_HP:
            kind, lo, lo_in, hi = _NUMERIC_HP[key]
            ok_type = (isinstance(v, int) if kind is int else isinstance(v, (int, float))) and not isinstance(v, bool)
            ok = ok_type and math.isfinite(v) and (v >= lo if lo_in else v > lo) and (hi is None or v <= hi)
            if not ok:
                rng = f"{'>=' if lo_in else '>'} {lo}" + (f" and <= {hi}" if hi is not None else "")
                kind_name = "an integer" if kind is int else "a number"
                raise ValueError(f"{where}: hyperparameter {key} must be {kind_name} {rng}, got {v!r}")


def check_env_kwargs(env_kwargs: dict[str, Any], name: str = "env_overrides") -> None:
    """Build the environment once with ``env_kwargs`` so that a bad key or value fails before any work.

    ``name``: how the message names the overrides (the command line passes ``--env-kwarg``).

    Raises
    ------
    ValueError
        Naming ``name`` (or the hyperparameters' ``env_wrapper``) and the environment's message.
    """
    import gymnasium as gym

    import funnel_env  # noqa: F401 - registers FunnelArm-v0

    try:
        gym.make(ENV_ID, **env_kwargs).close()
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} (or the hyperparameters' env_wrapper): {exc}") from None


def check_run_dir(out: str | Path, resume: bool, out_name: str = "out", resume_name: str = "resume") -> Path:
    """Create the run directory ``out`` (or check the one to resume) before any work; returns it.

    ``out_name``, ``resume_name``: how messages name ``out`` and ``resume`` (the command line passes its options).

    Raises
    ------
    ValueError
        If ``out`` is a file or cannot be written, or (a fresh run) holds anything of an earlier run.
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"{out_name}: {out} is a file, not a directory")
    if resume and not out.is_dir():
        raise CheckpointError(f"cannot resume: {out / 'checkpoint' / 'state.json'} not found ({out} does not exist)")
    if resume and not_started(out):
        old = [e for e in RUN_ENTRIES if (out / e).exists()]
        print(
            f"note: {out} holds a run that ended before its first checkpoint ({', '.join(old)}); nothing of it can "
            "be continued: starting it again from step 0",
            file=sys.stderr,
            flush=True,
        )
        for e in old:
            _remove(out / e)
    if not resume and out.is_dir():
        old = [e for e in RUN_ENTRIES if (out / e).exists()]
        if old:
            raise ValueError(
                f"{out_name}: {out} already holds a training run ({', '.join(old)}); continue it with {resume_name} "
                f"or choose another {out_name}"
            )
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe_write(out)
    except OSError as exc:
        raise ValueError(f"{out_name}: cannot write in {out} ({exc.strerror or exc})") from None
    return out


def not_started(out: Path) -> bool:
    """Whether the run directory ``out`` holds a run that ended before its first checkpoint and its final agent."""
    if (out / "checkpoint" / "state.json").is_file() or (out / "model.zip").is_file():
        return False
    return any((out / e).exists() for e in RUN_ENTRIES)


def _remove(path: Path) -> None:
    """Remove a file, a link or a directory tree (links are not followed)."""
    import shutil

    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    else:
        path.unlink(missing_ok=True)


# -- training ------------------------------------------------------------------------------------------
def train(
    algo: str,
    scenario: str,
    timesteps: int | None,
    seed: int,
    out: str | Path,
    resume: bool = False,
    n_envs: int | None = None,
    hyperparams: str | Path | None = None,
    eval_freq: int = 10_000,
    n_eval: int = 20,
    ckpt_freq: int = 10_000,
    progress_bar: bool = True,
    env_overrides: dict[str, Any] | None = None,
    command: str | None = None,
    safety: SafetySpec | None = None,
    resume_hint: str | None = None,
    on_evaluation: Callable[[dict[str, Any]], bool | None] | None = None,
    flags: Mapping[str, str] | None = None,
) -> Path:
    """Train (or resume) one agent; returns the stem of the saved final agent (``out/model``).

    Parameters
    ----------
    algo : {"ppo", "sac", "td3"}
    scenario : str
        Training scenario (episodes drawn from seeds below :data:`runner.seeds.TRAIN_SEED_LIMIT`).
    timesteps : int or None
        Total environment steps (default: the file's ``n_timesteps``).
    seed : int
        ``0 <= seed < TRAIN_SEED_LIMIT``.
    out : path
        Run directory.
    resume : bool
        Continue from ``out/checkpoint`` to ``timesteps`` in total.
    n_envs : int, optional
        Override the file's ``n_envs``.
    hyperparams : path, optional
        A zoo-format file (default ``train/hyperparams/<algo>.yml``).
    eval_freq, n_eval, ckpt_freq : int
        Steps between evaluations, held-out episodes per evaluation, steps between checkpoints.
    env_overrides : dict, optional
        Extra environment keyword arguments (over the file's).
    safety : SafetySpec, optional
        Train a residual on a scripted policy and/or behind a safety filter
        (:class:`baselines.safety.SafetySpec`); with a residual the agent's output layer starts at zero. The
        run's JSON records it under ``safety`` (:meth:`~baselines.safety.SafetySpec.to_dict`).
    resume_hint : str, optional
        How to continue after Ctrl-C, for the message (default: the same command with ``resume``).
    on_evaluation : callable, optional
        Called with each periodic evaluation (a row of ``eval.csv`` as a dict); if it returns False,
        training stops there and the run is saved as it is (``funnel-arm tune`` prunes trials this way).
    flags : mapping, optional
        How messages name the parameters ``out``, ``resume`` and ``env_overrides`` (default: these names;
        the command line passes its options, e.g. ``{"out": "--out"}``).

    Raises
    ------
    ValueError
        For bad input, or a run directory that another process is writing (naming its pid).
    KeyboardInterrupt
        Ctrl-C: the checkpoint is written first (the last complete one is kept if the state is not whole).
    """
    import torch

    from train.callbacks import TrainCallback  # imports stable-baselines3

    torch.set_num_threads(1)
    run = _check_run_inputs(algo, scenario, timesteps, seed, n_envs, hyperparams, eval_freq, n_eval, ckpt_freq,
                            env_overrides)  # fmt: skip
    safety = _check_safety(safety)
    names = {k: k for k in ("out", "resume", "env_overrides")} | dict(flags or {})
    check_env_kwargs(run.env_kwargs, names["env_overrides"])
    with DirLock(out, names["out"]):
        fresh = resume and not_started(Path(out))
        out = check_run_dir(out, resume, names["out"], names["resume"])
        resume = resume and not fresh
        venv = make_train_env(run.n_envs, seed, run.env_kwargs, safety)
        state = _initial_state(run, scenario, seed, safety)
        started = time.time()
        if resume:
            model, venv, wall_before = _resume(out, venv, state, names["out"])
        else:
            model, wall_before = _new_model(run, venv, seed, str(out / "tb"), safety), 0.0
        done = int(model.num_timesteps)

        def meta() -> dict[str, Any]:
            return _description(run, state, model, seed, command, wall_before + time.time() - started)

        cb = TrainCallback(out, scenario, eval_freq, n_eval, ckpt_freq, run.env_kwargs, state, meta, on_evaluation)
        remaining = run.total - done
        if remaining > 0:
            cut = defer_interrupts(model)
            try:
                model.learn(
                    remaining, callback=cb, reset_num_timesteps=not resume, progress_bar=progress_bar, tb_log_name="run"
                )
            except KeyboardInterrupt:
                wall = wall_before + time.time() - started
                _interrupted(model, out / "checkpoint", state, wall, cut, resume_hint, names["out"], names["resume"])
                raise
        state["wall_time_s"] = wall_before + time.time() - started
        venv = model.get_env()
        replace_dir(out / "checkpoint", lambda d: save_checkpoint(model, venv, d, state))
        stem = out / "model"
        save_agent(model, venv, stem, meta())
        return stem


@dataclass(frozen=True)
class _RunInputs:
    """What :func:`train` derives from its arguments before any work: the algorithm and its settings."""

    algo: str
    cls: Any
    hp_raw: dict[str, Any]
    hp: dict[str, Any]
    hp_name: str
    total: int
    n_envs: int
    env_kwargs: dict[str, Any]


def _check_run_inputs(
    algo: str,
    scenario: str,
    timesteps: int | None,
    seed: int,
    n_envs: int | None,
    hyperparams: str | Path | None,
    eval_freq: int,
    n_eval: int,
    ckpt_freq: int,
    env_overrides: dict[str, Any] | None,
) -> _RunInputs:
    """Check every argument of :func:`train` and read the hyperparameters (ValueError naming the bad one)."""
    from funnel_env.scenarios import get_scenario

    get_scenario(scenario)
    if isinstance(seed, bool) or not (isinstance(seed, int) and 0 <= seed < TRAIN_SEED_LIMIT):
        raise ValueError(
            f"seed must be an integer in [0, {TRAIN_SEED_LIMIT}) (evaluation uses seeds above), got {seed!r}"
        )
    for name, v, lo in (("eval_freq", eval_freq, 0), ("n_eval", n_eval, 1), ("ckpt_freq", ckpt_freq, 0)):
        if isinstance(v, bool) or not isinstance(v, int) or v < lo:
            raise ValueError(f"{name} must be an integer >= {lo}, got {v!r}")
    cls = algo_class(algo)
    hp_raw = load_hyperparams(algo, hyperparams)
    hp = split_hyperparams(hp_raw)
    hp_name = str(hyperparams or f"train/hyperparams/{algo}.yml")
    check_algo_kwargs(cls, hp["algo_kwargs"], hp_name)
    total = int(timesteps if timesteps is not None else hp["n_timesteps"])
    if total < 1:
        raise ValueError(f"timesteps must be >= 1, got {total}")
    n_envs = int(n_envs if n_envs is not None else hp["n_envs"])
    if n_envs < 1:
        raise ValueError(f"n_envs must be >= 1, got {n_envs}")
    env_kwargs = {**TRAINING_DEFAULTS, **hp["env_kwargs"], **(env_overrides or {}), "scenario": scenario}
    return _RunInputs(algo, cls, hp_raw, hp, hp_name, total, n_envs, env_kwargs)


def _check_safety(safety: SafetySpec | None) -> SafetySpec:
    """The run's shield (the empty one for None); ValueError for anything but a SafetySpec."""
    from baselines.safety import SafetySpec

    safety = SafetySpec() if safety is None else safety
    if not isinstance(safety, SafetySpec):
        raise ValueError(f"safety must be a baselines.safety.SafetySpec or None, got {type(safety).__name__}")
    return safety


def _initial_state(run: _RunInputs, scenario: str, seed: int, safety: SafetySpec) -> dict[str, Any]:
    """The run's state (``checkpoint/state.json``) before any step: its identity and zero counts."""
    return {
        "algo": run.algo,
        "scenario": scenario,
        "seed": seed,
        "n_envs": run.n_envs,
        "timesteps_total": run.total,
        "normalize": run.hp["normalize"],
        "env_kwargs": run.env_kwargs,
        "safety": safety.to_dict(),
        "training_violations": {k: 0 for k in VIOLATION_KEYS},
        "time_to_success": None,
    }


def _resume(out: Path, venv: Any, state: dict[str, Any], out_name: str = "out") -> tuple[Any, Any, float]:
    """Load ``out/checkpoint`` into ``venv``, check that it is this run, carry its counts into ``state``.

    Returns the model, the (normalised) environment and the wall time already spent.
    """
    model, venv, old = load_checkpoint(out / "checkpoint", venv, str(out / "tb"), out_name=out_name)
    bad = identity_mismatch(old, state)
    if bad is not None:
        k, got, wanted = bad
        raise CheckpointError(
            f"{out / 'checkpoint' / 'state.json'}: the checkpoint has {k} = {got!r}, this run {wanted!r}"
        )
    state["training_violations"] = {k: int(old.get("training_violations", {}).get(k, 0)) for k in VIOLATION_KEYS}
    state["time_to_success"] = old.get("time_to_success")
    return model, venv, float(old.get("wall_time_s", 0.0))


def _new_model(run: _RunInputs, venv: Any, seed: int, tb: str, safety: SafetySpec) -> Any:
    """A fresh SB3 model on ``venv`` (wrapped in VecNormalize if the settings say so; a residual starts at zero)."""
    import numpy as np
    from stable_baselines3.common.noise import NormalActionNoise
    from stable_baselines3.common.vec_env import VecNormalize

    hp = run.hp
    if hp["normalize"] is not None:
        venv = VecNormalize(venv, **{"gamma": hp["algo_kwargs"].get("gamma", 0.99), **hp["normalize"]})
    kwargs = dict(hp["algo_kwargs"])
    if hp["noise_std"] is not None:
        n_act = venv.action_space.shape[0]
        kwargs["action_noise"] = NormalActionNoise(np.zeros(n_act), hp["noise_std"] * np.ones(n_act))
    try:
        model = run.cls(env=venv, seed=seed, tensorboard_log=tb, verbose=0, device="cpu", **kwargs)
    except (AssertionError, TypeError, ValueError) as exc:
        raise ValueError(f"{run.hp_name}: hyperparameters rejected by {run.cls.__name__}: {exc}") from None
    if safety.residual:
        from train.safe_vec import zero_init_action_output

        zero_init_action_output(model)  # the agent starts from a zero residual: the base policy itself
    return model


def _description(
    run: _RunInputs, state: dict[str, Any], model: Any, seed: int, command: str | None, wall: float
) -> dict[str, Any]:
    """The agent's description (``NAME.json``) now: the run's state, settings, progress and versions."""
    return {
        **state,
        "env_id": ENV_ID,
        "hyperparams": run.hp_raw,
        "hyperparams_file": run.hp_name,
        "timesteps_done": int(model.num_timesteps),
        "wall_time_s": round(wall, 1),
        "command": command,
        "eval_seeds": f"{EVAL_SEED_BASE} + i",
        "train_seeds": f"{seed} + env index (< {TRAIN_SEED_LIMIT})",
        "versions": versions(),
    }


def _interrupted(
    model: Any,
    ckpt: Path,
    state: dict[str, Any],
    wall: float,
    cut: dict[str, bool],
    hint: str | None,
    out_name: str = "out",
    resume_name: str = "resume",
) -> None:
    """After Ctrl-C: write the checkpoint if the model's state is whole, else keep the last complete one."""
    hint = hint or f"continue with the same command and {resume_name}"
    damage = optimizer_damage(model) if cut["cut"] else None
    if damage is None:
        state["wall_time_s"] = wall
        replace_dir(ckpt, lambda d: save_checkpoint(model, model.get_env(), d, state))
        print(f"\ninterrupted at {model.num_timesteps} steps: checkpoint saved in {ckpt}; {hint}", file=sys.stderr)
        return
    try:
        kept = json.loads((ckpt / "state.json").read_text()).get("timesteps_done")
    except (OSError, ValueError, AttributeError):
        kept = None
    where = (
        f"the last complete checkpoint ({kept} steps, in {ckpt}) is kept; {hint}"
        if kept is not None
        else f"no checkpoint is written (there is no complete one yet); {resume_name} starts the run again"
    )
    print(f"\ninterrupted at {model.num_timesteps} steps inside an optimizer step ({damage}): {where}", file=sys.stderr)
