"""Train a stable-baselines3 agent (PPO, SAC, TD3) on FunnelArm-v0.

``funnel-arm train --algo sac --scenario random --timesteps 100000 --seed 0 --out runs/sac``

The hyperparameters come from ``train/hyperparams/<algo>.yml`` (rl-baselines3-zoo format, see
:mod:`train.config`). A run directory holds:

==========================  =====================================================================
``model.zip/.pkl/.json``    the final agent: SB3 model, VecNormalize statistics, and its description
                            (algorithm, hyperparameters, environment keyword arguments, seed,
                            timesteps, command, wall time, package versions)
``best.zip/.pkl/.json``     the agent with the best periodic evaluation so far
``checkpoint/``             the latest resumable state (model, replay buffer for SAC/TD3, VecNormalize
                            statistics, ``state.json`` with the timesteps done); every file is written
                            to a temporary file in the same directory and moved in place (``os.replace``)
``eval.csv``                periodic evaluation on held-out seeds: tracking metrics and violations
``tb/``                     TensorBoard logs (``eval/*`` holds the same metrics as ``eval.csv``)
==========================  =====================================================================

``--resume`` continues from ``checkpoint/``; Ctrl-C writes a checkpoint and exits (a Ctrl-C that arrives
during an optimizer step takes effect when the step is complete, so the checkpoint's optimizer state is
always whole; a checkpoint whose optimizer state is not is refused by name). The run directory is locked
while a run writes it (``.DIR.lock`` beside it): a second run into it ends at once naming the first one's
pid. A fresh run refuses a directory that holds anything of an earlier run (:data:`RUN_ENTRIES`).
``eval.csv`` is rewritten whole at every evaluation (temporary file, fsync, ``os.replace``), so a kill
never cuts or glues rows, and a resumed run first drops its rows after the checkpoint. Every flag, the
hyperparameters and the environment keyword arguments are checked before any work.
"""

from __future__ import annotations

import csv
import json
import math
import os
import signal
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from train.algos import algo_class
from train.config import (
    ENV_ID,
    EVAL_SEED_BASE,
    TRAIN_SEED_LIMIT,
    check_safety,
    load_hyperparams,
    shield_kwargs,
    split_hyperparams,
)
from train.errors import CheckpointError
from train.files import DirLock, atomic_write
from train.rollout import PolicySpec, run_episodes
from train.store import (
    RUN_ENTRIES,
    SB3Agent,
    _optimizers,
    load_checkpoint,
    optimizer_damage,
    save_agent,
    save_checkpoint,
    versions,
)
from train.wrappers import TRAINING_DEFAULTS

__all__ = [
    "algo_class",
    "make_train_env",
    "atomic_write",
    "save_agent",
    "save_checkpoint",
    "load_checkpoint",
    "train",
    "EVAL_COLUMNS",
]

VIOLATION_KEYS = ("episodes", "funnel_violation_episodes", "beta_exit_episodes", "violation_steps")
"""The counts of ``training_violations`` in a run's JSON: training episodes, those that left the output
funnel, those in which beta left B, and the training steps at which either happened (an episode still
running when training stops, or when a run is resumed, is not counted as an episode)."""
SUCCESS_LEVEL = 0.95
"""The held-out success rate whose first periodic evaluation is recorded as ``time_to_success``."""

EVAL_COLUMNS = (
    "timesteps",
    "scenario",
    "episodes",
    "rms_error",
    "max_abs_error",
    "violation_fraction",
    "success_rate",
    "min_beta_margin",
    "max_funnel_ratio",
    "max_abs_u",
    "paper_success",
    "paper_rms_error",
)


# -- environments ------------------------------------------------------------------------------------
def make_train_env(n_envs: int, seed: int, env_kwargs: dict[str, Any], safety: dict[str, Any] | None = None) -> Any:
    """The training VecEnv (with episode statistics): the one place that picks the implementation.

    ``n_envs > 1`` uses the package's native batched env (:func:`train.sb3_vec.make_sb3_vec_env`)
    when it exists; otherwise (and for one env) SB3's ``DummyVecEnv`` over ``gym.make``. Sub-environment
    ``i`` is seeded with ``seed + i``. With ``safety`` (:func:`check_safety`) the env is wrapped in
    :class:`train.safe_vec.SafeVecEnv`: every action the algorithm sends, its random warm-up included,
    goes through the residual and the filter.
    """
    venv = _raw_train_env(n_envs, seed, env_kwargs)
    if safety:
        from train.safe_vec import SafeVecEnv

        venv = SafeVecEnv(venv, **shield_kwargs(safety))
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
def evaluate_now(
    model: Any, venv: Any, scenario: str, n_eval: int, env_kwargs: dict[str, Any], safety: dict[str, Any] | None = None
) -> dict[str, Any]:
    """Evaluate the current model on ``n_eval`` held-out seeds of ``scenario`` and on ``paper``."""
    from stable_baselines3.common.vec_env import VecNormalize

    obs_rms = venv.obs_rms if isinstance(venv, VecNormalize) and venv.norm_obs else None
    clip = venv.clip_obs if isinstance(venv, VecNormalize) else 10.0
    agent = SB3Agent(model, obs_rms, clip)
    spec = PolicySpec(
        "agent",
        {k: env_kwargs[k] for k in ("normalize_action", "u_max", "dt") if k in env_kwargs},
        agent,
        safety=dict(safety or {}),
    )
    seeds = list(range(EVAL_SEED_BASE, EVAL_SEED_BASE + n_eval))
    s = run_episodes(spec, scenario, seeds).summary()
    p = run_episodes(spec, "paper", [EVAL_SEED_BASE]).summary()
    return {
        "timesteps": int(model.num_timesteps),
        "scenario": scenario,
        "episodes": n_eval,
        "rms_error": s["rms_error"],
        "max_abs_error": s["max_abs_error"],
        "violation_fraction": s["violation_fraction"],
        "success_rate": s["success_rate"],
        "min_beta_margin": s["min_beta_margin_min"],
        "max_funnel_ratio": s["max_funnel_ratio_max"],
        "max_abs_u": s["max_abs_u"],
        "paper_success": float(p["success_rate"]),
        "paper_rms_error": p["rms_error"],
    }


def _score(row: dict[str, Any]) -> tuple[float, float, float]:
    """Ordering of evaluations for ``best``: paper success, success rate, then small RMS error."""
    return (row["paper_success"], row["success_rate"], -row["rms_error"])


def read_eval_rows(path: Path, up_to: int | None = None) -> list[dict[str, str]]:
    """The complete rows of ``eval.csv`` (a row cut by a kill is dropped), those with ``timesteps <= up_to`` if given.

    Raises
    ------
    CheckpointError
        If the file exists but is not an ``eval.csv`` of funnel-arm (its header differs).
    """
    path = Path(path)
    if not path.is_file():
        return []
    with open(path, newline="") as fh:
        reader = csv.DictReader(fh)
        if reader.fieldnames is not None and tuple(reader.fieldnames) != EVAL_COLUMNS:
            raise CheckpointError(f"{path}: not an eval.csv of funnel-arm train (columns {reader.fieldnames})")
        rows = []
        for r in reader:
            try:
                ts = int(r["timesteps"])
                [float(r[k]) for k in ("paper_success", "success_rate", "rms_error")]
            except (TypeError, ValueError, KeyError):
                continue
            if None in r or any(v is None for v in r.values()):
                continue
            if up_to is None or ts <= up_to:
                rows.append(r)
    return rows


def write_eval_rows(path: Path, rows: list[dict[str, Any]]) -> None:
    """Rewrite ``eval.csv`` with ``rows`` atomically (temporary file, fsync, ``os.replace``).

    A kill leaves either the previous file or the new one, so rows are never cut or glued together.
    """

    def write(tmp: Path) -> None:
        with open(tmp, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=list(EVAL_COLUMNS), extrasaction="ignore")
            w.writeheader()
            w.writerows(rows)
            fh.flush()
            os.fsync(fh.fileno())

    atomic_write(path, write)


def _make_callback(
    out: Path,
    scenario: str,
    eval_freq: int,
    n_eval: int,
    ckpt_freq: int,
    env_kwargs: dict[str, Any],
    state: dict[str, Any],
    meta: Callable[[], dict[str, Any]],
    on_evaluation: Callable[[dict[str, Any]], bool | None] | None = None,
) -> Any:
    from stable_baselines3.common.callbacks import BaseCallback

    class TrainCallback(BaseCallback):
        """Periodic evaluation (TensorBoard + eval.csv + best.*) and atomic checkpoints."""

        def __init__(self) -> None:
            super().__init__()
            self.last_eval = 0
            self.last_ckpt = 0
            self.best: tuple | None = None
            self.rows: list[dict[str, Any]] = []
            self.episode_flags: list[list[bool]] = []  # per sub-env: (left the funnel, left B) this episode
            self.logged_steps = -1

        def _on_training_start(self) -> None:
            self.last_eval = self.last_ckpt = self.num_timesteps
            # a resumed run continues the log of its checkpoint: rows written after it are dropped
            self.rows = read_eval_rows(out / "eval.csv", up_to=self.num_timesteps)
            if self.rows:
                self.best = max(
                    _score({k: float(r[k]) for k in ("paper_success", "success_rate", "rms_error")}) for r in self.rows
                )
            if (out / "eval.csv").is_file():
                write_eval_rows(out / "eval.csv", self.rows)

        def _on_step(self) -> bool:
            self.count_violations(self.locals["infos"], self.locals["dones"])
            if eval_freq and self.num_timesteps - self.last_eval >= eval_freq:
                self.last_eval = self.num_timesteps
                row = self.evaluate()
                if on_evaluation is not None and on_evaluation(row) is False:  # e.g. a tuning trial pruned
                    return False
            if ckpt_freq and self.num_timesteps - self.last_ckpt >= ckpt_freq:
                self.last_ckpt = self.num_timesteps
                wall = meta()["wall_time_s"]
                save_checkpoint(self.model, self.training_env, out / "checkpoint", {**state, "wall_time_s": wall})
            return True

        def count_violations(self, infos: Any, dones: Any) -> None:
            """Add this step of every training sub-env to ``state["training_violations"]``."""
            tv = state["training_violations"]
            flags = self.episode_flags
            if len(flags) != len(infos):
                flags[:] = [[False, False] for _ in infos]
            for i, (info, done) in enumerate(zip(infos, dones, strict=True)):
                funnel = not info["funnel_ratio"] < 1.0  # NaN (a non-finite state) counts
                beta = not info["beta_margin"] > 0.0
                if funnel or beta:
                    tv["violation_steps"] += 1
                flags[i][0] |= funnel
                flags[i][1] |= beta
                if done:
                    tv["episodes"] += 1
                    tv["funnel_violation_episodes"] += flags[i][0]
                    tv["beta_exit_episodes"] += flags[i][1]
                    flags[i] = [False, False]
            if dones.any() or tv["violation_steps"] != self.logged_steps:
                self.logged_steps = tv["violation_steps"]
                for k, v in tv.items():
                    self.logger.record(f"train_violations/{k}", v)

        def evaluate(self) -> dict[str, Any]:
            row = evaluate_now(self.model, self.training_env, scenario, n_eval, env_kwargs, state.get("safety"))
            if state.get("time_to_success") is None and row["success_rate"] >= SUCCESS_LEVEL:
                state["time_to_success"] = {
                    "success_level": SUCCESS_LEVEL,
                    "timesteps": int(self.num_timesteps),
                    "wall_time_s": meta()["wall_time_s"],
                }
            for k in EVAL_COLUMNS[3:]:
                self.logger.record(f"eval/{k}", row[k])
            self.logger.dump(self.num_timesteps)
            self.rows.append(row)
            write_eval_rows(out / "eval.csv", self.rows)
            if self.best is None or _score(row) > self.best:
                self.best = _score(row)
                save_agent(self.model, self.training_env, out / "best", {**meta(), "evaluation": row})
            return row

    return TrainCallback()


# -- checks before any work ---------------------------------------------------------------------------
RUN_ENTRIES += ("eval.csv", "tb")
"""What a run directory holds; a fresh run refuses a directory with any of them (``--resume`` continues it)."""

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

    allowed = set(inspect.signature(cls.__init__).parameters) - {"self", "env", "seed", "tensorboard_log", "verbose"}
    for key, v in kwargs.items():
        if key not in allowed:
            raise ValueError(
                f"{where}: unknown hyperparameter {key!r} for {cls.__name__} (allowed: {', '.join(sorted(allowed))})"
            )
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
    if not resume and out.is_dir():
        old = [e for e in RUN_ENTRIES if (out / e).exists()]
        if old:
            raise ValueError(
                f"{out_name}: {out} already holds a training run ({', '.join(old)}); continue it with {resume_name} "
                f"(needs checkpoint/state.json) or choose another {out_name}"
            )
    try:
        out.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".write-test.", dir=out)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise ValueError(f"{out_name}: cannot write in {out} ({exc.strerror or exc})") from None
    return out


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
    residual: str | None = None,
    residual_bound: float | None = None,
    filter: str | None = None,  # noqa: A002 - the flag's name
    resume_hint: str | None = None,
    on_evaluation: Callable[[dict[str, Any]], bool | None] | None = None,
    flags: Mapping[str, str] | None = None,
) -> Path:
    """Train (or resume) one agent; returns the stem of the saved final agent (``out/model``).

    Parameters
    ----------
    algo : {"ppo", "sac", "td3"}
    scenario : str
        Training scenario (episodes drawn from seeds below :data:`train.config.TRAIN_SEED_LIMIT`).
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
    residual, residual_bound, filter : optional
        Train a residual on a scripted policy and/or behind a safety filter (:func:`check_safety`); the
        agent's output layer then starts at zero, and the run's JSON records them under ``safety``.
    resume_hint : str, optional
        How to continue after Ctrl-C, for the message (default: the same command with ``resume``).
    on_evaluation : callable, optional
        Called with each periodic evaluation (a row of ``eval.csv`` as a dict); if it returns False,
        training stops there and the run is saved as it is (``funnel-arm tune`` prunes trials this way).
    flags : mapping, optional
        How messages name the parameters ``out``, ``resume``, ``env_overrides`` and ``residual`` (default:
        these names; the command line passes its options, e.g. ``{"out": "--out"}``).

    Raises
    ------
    ValueError
        For bad input, or a run directory that another process is writing (naming its pid).
    KeyboardInterrupt
        Ctrl-C: the checkpoint is written first (the last complete one is kept if the state is not whole).
    """
    import numpy as np
    import torch
    from stable_baselines3.common.noise import NormalActionNoise
    from stable_baselines3.common.vec_env import VecNormalize

    from funnel_env.scenarios import get_scenario

    torch.set_num_threads(1)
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
    names = {k: k for k in ("out", "resume", "env_overrides", "residual")} | dict(flags or {})
    check_env_kwargs(env_kwargs, names["env_overrides"])
    safety = check_safety(residual, residual_bound, filter, residual_name=names["residual"])
    with DirLock(out, names["out"]):
        out = check_run_dir(out, resume, names["out"], names["resume"])
        tb = str(out / "tb")
        venv = make_train_env(n_envs, seed, env_kwargs, safety)
        state = {
            "algo": algo,
            "scenario": scenario,
            "seed": seed,
            "n_envs": n_envs,
            "timesteps_total": total,
            "normalize": hp["normalize"],
            "env_kwargs": env_kwargs,
            "safety": safety,
            "training_violations": {k: 0 for k in VIOLATION_KEYS},
            "time_to_success": None,
        }
        started = time.time()
        if resume:
            model, venv, old = load_checkpoint(out / "checkpoint", venv, tb, out_name=names["out"])
            for k in ("algo", "scenario", "seed", "n_envs", "env_kwargs", "safety"):
                if old.get(k, {} if k == "safety" else None) != state[k]:
                    raise CheckpointError(
                        f"{out / 'checkpoint' / 'state.json'}: the checkpoint has {k} = {old.get(k)!r}, "
                        f"this run {state[k]!r}"
                    )
            wall_before = float(old.get("wall_time_s", 0.0))
            state["training_violations"] = {
                k: int(old.get("training_violations", {}).get(k, 0)) for k in VIOLATION_KEYS
            }
            state["time_to_success"] = old.get("time_to_success")
        else:
            if hp["normalize"] is not None:
                venv = VecNormalize(venv, **{"gamma": hp["algo_kwargs"].get("gamma", 0.99), **hp["normalize"]})
            kwargs = dict(hp["algo_kwargs"])
            if hp["noise_std"] is not None:
                n_act = venv.action_space.shape[0]
                kwargs["action_noise"] = NormalActionNoise(np.zeros(n_act), hp["noise_std"] * np.ones(n_act))
            try:
                model = cls(env=venv, seed=seed, tensorboard_log=tb, verbose=0, device="cpu", **kwargs)
            except (AssertionError, TypeError, ValueError) as exc:
                raise ValueError(f"{hp_name}: hyperparameters rejected by {cls.__name__}: {exc}") from None
            if safety.get("residual"):
                from train.safe_vec import zero_init_action_output

                zero_init_action_output(model)  # the agent starts from a zero residual: the base policy itself
            wall_before = 0.0
        done = int(model.num_timesteps)

        def meta() -> dict[str, Any]:
            return {
                **state,
                "env_id": ENV_ID,
                "hyperparams": hp_raw,
                "hyperparams_file": hp_name,
                "timesteps_done": int(model.num_timesteps),
                "wall_time_s": round(wall_before + time.time() - started, 1),
                "command": command,
                "eval_seeds": f"{EVAL_SEED_BASE} + i",
                "train_seeds": f"{seed} + env index (< {TRAIN_SEED_LIMIT})",
                "versions": versions(),
            }

        cb = _make_callback(out, scenario, eval_freq, n_eval, ckpt_freq, env_kwargs, state, meta, on_evaluation)
        remaining = total - done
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
        save_checkpoint(model, venv, out / "checkpoint", state)
        stem = out / "model"
        save_agent(model, venv, stem, meta())
        return stem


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
        save_checkpoint(model, model.get_env(), ckpt, state)
        print(f"\ninterrupted at {model.num_timesteps} steps: checkpoint saved in {ckpt}; {hint}", file=sys.stderr)
        return
    try:
        kept = json.loads((ckpt / "state.json").read_text()).get("timesteps_done")
    except (OSError, ValueError, AttributeError):
        kept = None
    where = (
        f"the last complete checkpoint ({kept} steps, in {ckpt}) is kept; {hint}"
        if kept is not None
        else f"no checkpoint is written (there is no complete one yet); start the run afresh in another {out_name}"
    )
    print(f"\ninterrupted at {model.num_timesteps} steps inside an optimizer step ({damage}): {where}", file=sys.stderr)


