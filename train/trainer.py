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
import signal
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from funnel_env.errors import ParamError
from runner.agents import save_agent, versions
from runner.algos import algo_class
from runner.errors import CheckpointError
from runner.files import atomic_write, probe_write, replace_dir
from runner.seeds import ENV_ID, EVAL_SEED_BASE, TRAIN_SEED_LIMIT
from train.run_config import MultiParamError, TrainConfig, option
from train.runs import (
    RUN_ENTRIES,
    VIOLATION_KEYS,
    _optimizers,
    identity_mismatch,
    load_checkpoint,
    lock_run_dir,
    optimizer_damage,
    save_checkpoint,
)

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
    "TrainConfig",
]


# -- environments ------------------------------------------------------------------------------------
def make_train_env(
    n_envs: int,
    seed: int,
    env_kwargs: dict[str, Any],
    safety: SafetySpec | None = None,
    intervention_penalty: float = 0.0,
) -> Any:
    """The training VecEnv (with episode statistics): the one place that picks the implementation.

    ``n_envs > 1`` uses the package's native batched env (:func:`train.sb3_vec.make_sb3_vec_env`)
    when it exists; otherwise (and for one env) SB3's ``DummyVecEnv`` over ``gym.make``. Sub-environment
    ``i`` is seeded with ``seed + i``. With ``safety`` (a :class:`~baselines.safety.SafetySpec`) the env is wrapped in
    :class:`train.safe_vec.SafeVecEnv`: every action the algorithm sends, its random warm-up included,
    goes through the residual and the filter, and ``intervention_penalty`` (checked by
    :class:`~train.run_config.TrainConfig`) is the reward's intervention term.
    """
    venv = _raw_train_env(n_envs, seed, env_kwargs)
    if safety:
        from train.safe_vec import SafeVecEnv

        venv = SafeVecEnv(venv, safety, intervention_penalty=intervention_penalty)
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


# -- optimizer steps and Ctrl-C --------------------------------------------------------------------------


def defer_interrupts(model: Any) -> dict[str, bool]:
    """Make every optimizer step of ``model`` atomic with respect to Ctrl-C.

    A SIGINT that arrives during ``optimizer.step()`` is held until the step is complete, then raised as
    :class:`KeyboardInterrupt` (only in the main thread, where Python handles signals). Returns a dict whose
    ``"cut"`` becomes True if a :class:`KeyboardInterrupt` still left a step half-way (from elsewhere than a
    signal): the optimizer state is then not trusted for a checkpoint.
    """
    cut_state = {"cut": False}
    for _, opt in _optimizers(model):
        if getattr(opt.step, "_funnel_arm_deferred", False):
            continue
        opt.step = _deferred_step(opt.step, cut_state)
    return cut_state


def _deferred_step(step: Callable[..., Any], cut_state: dict[str, bool]) -> Callable[..., Any]:
    def deferred(*args: Any, **kwargs: Any) -> Any:
        if threading.current_thread() is not threading.main_thread():
            return step(*args, **kwargs)
        pending: list[int] = []
        previous = signal.signal(signal.SIGINT, lambda signum, frame: pending.append(signum))
        try:
            result = step(*args, **kwargs)
        except KeyboardInterrupt:
            cut_state["cut"] = True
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


# -- the run directory ----------------------------------------------------------------------------------
def check_run_dir(out: str | Path, resume: bool) -> Path:
    """Create the run directory ``out`` (or check the one to resume) before any work; returns it.

    Raises
    ------
    ParamError
        Naming ``out`` if it is a file or cannot be written, or (a fresh run) holds anything of an earlier run
        (a :class:`~train.run_config.MultiParamError` that names ``resume`` too).
    CheckpointError
        To resume a directory that does not exist.
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ParamError("out", f"{{param}}: {out} is a file, not a directory")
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
            raise MultiParamError(
                "out",
                f"{{param}}: {out} already holds a training run ({', '.join(old)}); continue it with "
                "{param:resume} or choose another {param}",
            )
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe_write(out)
    except OSError as exc:
        raise ParamError("out", f"{{param}}: cannot write in {out} ({exc.strerror or exc})") from None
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
    cfg: TrainConfig,
    out: str | Path,
    *,
    resume: bool = False,
    progress_bar: bool = True,
    on_evaluation: Callable[[dict[str, Any]], bool | None] | None = None,
    command: str | None = None,
    resume_hint: str | None = None,
) -> Path:
    """Train (or resume) the run ``cfg`` in ``out``; returns the stem of the saved final agent (``out/model``).

    ``cfg`` was checked when it was made (:class:`train.run_config.TrainConfig`): nothing here checks it again.

    Parameters
    ----------
    cfg : TrainConfig
        The run: algorithm, scenario, steps, seed, hyperparameters, evaluation and checkpoints, safety.
    out : path
        Run directory.
    resume : bool
        Continue from ``out/checkpoint`` to ``cfg.total`` steps in total.
    progress_bar : bool
        Show stable-baselines3's progress bar.
    on_evaluation : callable, optional
        Called with each periodic evaluation (a row of ``eval.csv`` as a dict); if it returns False,
        training stops there and the run is saved as it is (``funnel-arm tune`` prunes trials this way).
    command : str, optional
        The command line recorded in the run's JSON (``command``).
    resume_hint : str, optional
        How to continue after Ctrl-C, for the message (default: the same command with ``resume``).

    Raises
    ------
    ParamError
        Naming ``out``: a file, a directory of an earlier run (a fresh run), or one that another process is
        writing (naming its pid).
    CheckpointError
        A checkpoint that cannot be resumed, or one of another run (:data:`train.runs.RUN_IDENTITY`).
    KeyboardInterrupt
        Ctrl-C: the checkpoint is written first (the last complete one is kept if the state is not whole).
    """
    import torch

    from train.callbacks import TrainCallback  # imports stable-baselines3

    torch.set_num_threads(1)
    run = cfg.run
    with lock_run_dir(out):
        fresh = resume and not_started(Path(out))
        out = check_run_dir(out, resume)
        resume = resume and not fresh
        venv = make_train_env(run.n_envs, cfg.seed, run.env_kwargs, cfg.safety, cfg.intervention_penalty)
        state = _initial_state(cfg)
        started = time.time()
        if resume:
            model, venv, wall_before = _resume(out, venv, state)
        else:
            model, wall_before = _new_model(cfg, venv, str(out / "tb")), 0.0
        done = int(model.num_timesteps)

        def meta() -> dict[str, Any]:
            return _description(cfg, state, model, command, wall_before + time.time() - started)

        cb = TrainCallback(out, cfg, state, meta, on_evaluation)
        remaining = run.total - done
        if remaining > 0:
            cut = defer_interrupts(model)
            try:
                model.learn(
                    remaining, callback=cb, reset_num_timesteps=not resume, progress_bar=progress_bar, tb_log_name="run"
                )
            except KeyboardInterrupt:
                _interrupted(model, out / "checkpoint", state, wall_before + time.time() - started, cut, resume_hint)
                raise
        state["wall_time_s"] = wall_before + time.time() - started
        venv = model.get_env()
        replace_dir(out / "checkpoint", lambda d: save_checkpoint(model, venv, d, state))
        stem = out / "model"
        save_agent(model, venv, stem, meta())
        return stem


def _initial_state(cfg: TrainConfig) -> dict[str, Any]:
    """The run's state (``checkpoint/state.json``) before any step: its identity and zero counts."""
    run = cfg.run
    return {
        "algo": cfg.algo,
        "scenario": cfg.scenario,
        "seed": cfg.seed,
        "n_envs": run.n_envs,
        "timesteps_total": run.total,
        "normalize": run.hp["normalize"],
        "env_kwargs": run.env_kwargs,
        "safety": cfg.safety.to_dict(),
        **cfg.penalty_dict(),
        "training_violations": {k: 0 for k in VIOLATION_KEYS},
        "time_to_success": None,
    }


def _resume(out: Path, venv: Any, state: dict[str, Any]) -> tuple[Any, Any, float]:
    """Load ``out/checkpoint`` into ``venv``, check that it is this run, carry its counts into ``state``.

    Returns the model, the (normalised) environment and the wall time already spent.
    """
    model, venv, old = load_checkpoint(out / "checkpoint", venv, str(out / "tb"))
    bad = identity_mismatch(old, state)
    if bad is not None:
        k, got, wanted = bad
        raise CheckpointError(
            f"{out / 'checkpoint' / 'state.json'}: the checkpoint has {k} = {got!r}, this run {wanted!r}"
        )
    state["training_violations"] = {k: int(old.get("training_violations", {}).get(k, 0)) for k in VIOLATION_KEYS}
    state["time_to_success"] = old.get("time_to_success")
    return model, venv, float(old.get("wall_time_s", 0.0))


def _new_model(cfg: TrainConfig, venv: Any, tb: str) -> Any:
    """A fresh SB3 model on ``venv`` (wrapped in VecNormalize if the settings say so; a residual starts at zero)."""
    import numpy as np
    from stable_baselines3.common.noise import NormalActionNoise
    from stable_baselines3.common.vec_env import VecNormalize

    run = cfg.run
    hp = run.hp
    if hp["normalize"] is not None:
        venv = VecNormalize(venv, **{"gamma": hp["algo_kwargs"].get("gamma", 0.99), **hp["normalize"]})
    kwargs = dict(hp["algo_kwargs"])
    if hp["noise_std"] is not None:
        n_act = venv.action_space.shape[0]
        kwargs["action_noise"] = NormalActionNoise(np.zeros(n_act), hp["noise_std"] * np.ones(n_act))
    try:
        model = run.cls(env=venv, seed=cfg.seed, tensorboard_log=tb, verbose=0, device="cpu", **kwargs)
    except (AssertionError, TypeError, ValueError) as exc:
        raise ValueError(f"{run.hp_name}: hyperparameters rejected by {run.cls.__name__}: {exc}") from None
    if cfg.safety.residual:
        from train.safe_vec import zero_init_action_output

        zero_init_action_output(model)  # the agent starts from a zero residual: the base policy itself
    return model


def _description(
    cfg: TrainConfig, state: dict[str, Any], model: Any, command: str | None, wall: float
) -> dict[str, Any]:
    """The agent's description (``NAME.json``) now: the run's state, settings, progress and versions."""
    return {
        **state,
        "env_id": ENV_ID,
        "hyperparams": cfg.run.hp_raw,
        "hyperparams_file": cfg.run.hp_name,
        "timesteps_done": int(model.num_timesteps),
        "wall_time_s": round(wall, 1),
        "command": command,
        "eval_seeds": f"{EVAL_SEED_BASE} + i",
        "train_seeds": f"{cfg.seed} + env index (< {TRAIN_SEED_LIMIT})",
        "versions": versions(),
    }


def _interrupted(
    model: Any, ckpt: Path, state: dict[str, Any], wall: float, cut: dict[str, bool], hint: str | None
) -> None:
    """After Ctrl-C: write the checkpoint if the model's state is whole, else keep the last complete one."""
    hint = hint or f"continue with the same command and {option('resume')}"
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
        else f"no checkpoint is written (there is no complete one yet); {option('resume')} starts the run again"
    )
    print(f"\ninterrupted at {model.num_timesteps} steps inside an optimizer step ({damage}): {where}", file=sys.stderr)
