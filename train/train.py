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

``--resume`` continues from ``checkpoint/``; Ctrl-C writes a checkpoint and exits.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import platform
import shlex
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from train.config import (
    ALGOS,
    ENV_ID,
    EVAL_SEED_BASE,
    TRAIN_SEED_LIMIT,
    load_hyperparams,
    split_hyperparams,
)
from train.evaluate import CheckpointError, PolicySpec, SB3Agent, load_model, read_description, run_episodes
from train.wrappers import TRAINING_DEFAULTS

__all__ = [
    "algo_class",
    "make_train_env",
    "atomic_write",
    "save_agent",
    "save_checkpoint",
    "load_checkpoint",
    "train",
    "add_arguments",
    "run",
    "EVAL_COLUMNS",
]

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


def algo_class(algo: str, what: str = "algo") -> Any:
    """The stable-baselines3 class for ``algo`` (ppo, sac, td3)."""
    import stable_baselines3 as sb3

    name = str(algo).lower()
    if name not in ALGOS:
        raise CheckpointError(f"{what}: algo must be one of {list(ALGOS)}, got {algo!r}")
    return {"ppo": sb3.PPO, "sac": sb3.SAC, "td3": sb3.TD3}[name]


def versions() -> dict[str, str]:
    """Versions of Python and the packages a saved agent depends on."""
    from importlib.metadata import PackageNotFoundError, version

    out = {"python": platform.python_version()}
    for pkg in ("funnel-arm", "stable-baselines3", "torch", "gymnasium", "numpy", "scipy"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:  # pragma: no cover
            out[pkg] = "unknown"
    return out


# -- environments ------------------------------------------------------------------------------------
def make_train_env(n_envs: int, seed: int, env_kwargs: dict[str, Any]) -> Any:
    """The training VecEnv (with episode statistics): the one place that picks the implementation.

    ``n_envs > 1`` uses the package's native batched env (:func:`train.sb3_vec.make_sb3_vec_env`)
    when it exists; otherwise (and for one env) SB3's ``DummyVecEnv`` over ``gym.make``. Sub-environment
    ``i`` is seeded with ``seed + i``.
    """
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
def atomic_write(path: Path, write: Callable[[Path], None]) -> None:
    """Call ``write(tmp)`` for a temporary file beside ``path``, then move it to ``path`` (``os.replace``).

    ``write`` gets a path with the same suffix as ``path`` (SB3 appends ``.zip`` otherwise).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    try:
        write(Path(tmp))
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; saved agents are shared files
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _write_json(path: Path, doc: dict[str, Any]) -> None:
    atomic_write(path, lambda p: p.write_text(json.dumps(doc, indent=2, default=str)))


def save_agent(model: Any, venv: Any, stem: Path, meta: dict[str, Any]) -> None:
    """Save ``stem.zip`` (model), ``stem.pkl`` (VecNormalize statistics, if any) and ``stem.json`` (meta)."""
    from stable_baselines3.common.vec_env import VecNormalize

    stem = Path(stem)
    atomic_write(stem.with_suffix(".zip"), lambda p: model.save(p))
    if isinstance(venv, VecNormalize):
        atomic_write(stem.with_suffix(".pkl"), lambda p: venv.save(p))
    _write_json(stem.with_suffix(".json"), meta)


def save_checkpoint(model: Any, venv: Any, ckpt: Path, state: dict[str, Any]) -> None:
    """A resumable checkpoint in ``ckpt/``: model, replay buffer (off-policy), VecNormalize stats, state.json.

    ``state.json`` is written last, so a checkpoint interrupted half-way still has the previous state.
    """
    from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
    from stable_baselines3.common.vec_env import VecNormalize

    ckpt = Path(ckpt)
    atomic_write(ckpt / "model.zip", lambda p: model.save(p))
    if isinstance(model, OffPolicyAlgorithm):
        atomic_write(ckpt / "replay_buffer.pkl", lambda p: model.save_replay_buffer(p))
    if isinstance(venv, VecNormalize):
        atomic_write(ckpt / "vecnormalize.pkl", lambda p: venv.save(p))
    _write_json(ckpt / "state.json", {**state, "timesteps_done": int(model.num_timesteps)})


def load_checkpoint(ckpt: Path, venv: Any, tensorboard_log: str | None) -> tuple[Any, Any, dict[str, Any]]:
    """Load ``ckpt/`` onto a fresh training env; returns ``(model, venv, state)``.

    Raises
    ------
    CheckpointError
        If a file is missing, corrupt, or the model does not fit the environment (the message names the file).
    """
    from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
    from stable_baselines3.common.vec_env import VecNormalize

    ckpt = Path(ckpt)
    spath = ckpt / "state.json"
    if not spath.is_file():
        raise CheckpointError(f"cannot resume: {spath} not found (no checkpoint in {ckpt})")
    state, cls = read_description(spath, "checkpoint state")
    mpath = ckpt / "model.zip"
    if not mpath.is_file():
        raise CheckpointError(f"cannot resume: {mpath} not found")
    if state.get("normalize") is not None:
        vpath = ckpt / "vecnormalize.pkl"
        if not vpath.is_file():
            raise CheckpointError(f"cannot resume: {vpath} not found (the run uses VecNormalize)")
        try:
            venv = VecNormalize.load(str(vpath), venv)
        except Exception as exc:
            raise CheckpointError(
                f"{vpath}: cannot load VecNormalize statistics ({type(exc).__name__}: {exc})"
            ) from None
    model = load_model(cls, mpath, env=venv, tensorboard_log=tensorboard_log)
    if isinstance(model, OffPolicyAlgorithm):
        rpath = ckpt / "replay_buffer.pkl"
        if not rpath.is_file():
            raise CheckpointError(f"cannot resume: {rpath} not found ({cls.__name__} needs its replay buffer)")
        try:
            model.load_replay_buffer(rpath)
        except Exception as exc:
            raise CheckpointError(f"{rpath}: cannot load the replay buffer ({type(exc).__name__}: {exc})") from None
    return model, venv, state


# -- periodic evaluation -----------------------------------------------------------------------------
def evaluate_now(model: Any, venv: Any, scenario: str, n_eval: int, env_kwargs: dict[str, Any]) -> dict[str, Any]:
    """Evaluate the current model on ``n_eval`` held-out seeds of ``scenario`` and on ``paper``."""
    from stable_baselines3.common.vec_env import VecNormalize

    obs_rms = venv.obs_rms if isinstance(venv, VecNormalize) and venv.norm_obs else None
    clip = venv.clip_obs if isinstance(venv, VecNormalize) else 10.0
    agent = SB3Agent(model, obs_rms, clip)
    spec = PolicySpec(
        "agent", {k: env_kwargs[k] for k in ("normalize_action", "u_max", "dt") if k in env_kwargs}, agent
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


def _make_callback(
    out: Path,
    scenario: str,
    eval_freq: int,
    n_eval: int,
    ckpt_freq: int,
    env_kwargs: dict[str, Any],
    state: dict[str, Any],
    meta: Callable[[], dict[str, Any]],
) -> Any:
    from stable_baselines3.common.callbacks import BaseCallback

    class TrainCallback(BaseCallback):
        """Periodic evaluation (TensorBoard + eval.csv + best.*) and atomic checkpoints."""

        def __init__(self) -> None:
            super().__init__()
            self.last_eval = 0
            self.last_ckpt = 0
            self.best: tuple | None = None

        def _on_training_start(self) -> None:
            self.last_eval = self.last_ckpt = self.num_timesteps
            csv_path = out / "eval.csv"
            if csv_path.is_file():
                with open(csv_path) as fh:
                    rows = [r for r in csv.DictReader(fh) if r.get("paper_success")]
                if rows:
                    self.best = max(
                        _score({k: float(r[k]) for k in ("paper_success", "success_rate", "rms_error")}) for r in rows
                    )

        def _on_step(self) -> bool:
            if eval_freq and self.num_timesteps - self.last_eval >= eval_freq:
                self.last_eval = self.num_timesteps
                self.evaluate()
            if ckpt_freq and self.num_timesteps - self.last_ckpt >= ckpt_freq:
                self.last_ckpt = self.num_timesteps
                wall = meta()["wall_time_s"]
                save_checkpoint(self.model, self.training_env, out / "checkpoint", {**state, "wall_time_s": wall})
            return True

        def evaluate(self) -> None:
            row = evaluate_now(self.model, self.training_env, scenario, n_eval, env_kwargs)
            for k in EVAL_COLUMNS[3:]:
                self.logger.record(f"eval/{k}", row[k])
            self.logger.dump(self.num_timesteps)
            new = not (out / "eval.csv").is_file()
            with open(out / "eval.csv", "a", newline="") as fh:
                w = csv.DictWriter(fh, fieldnames=list(EVAL_COLUMNS))
                if new:
                    w.writeheader()
                w.writerow(row)
            if self.best is None or _score(row) > self.best:
                self.best = _score(row)
                save_agent(self.model, self.training_env, out / "best", {**meta(), "evaluation": row})

    return TrainCallback()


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
    """
    import numpy as np
    import torch
    from stable_baselines3.common.noise import NormalActionNoise
    from stable_baselines3.common.vec_env import VecNormalize

    from funnel_env.scenarios import get_scenario

    torch.set_num_threads(1)
    get_scenario(scenario)
    if not (isinstance(seed, int) and 0 <= seed < TRAIN_SEED_LIMIT):
        raise ValueError(
            f"seed must be an integer in [0, {TRAIN_SEED_LIMIT}) (evaluation uses seeds above), got {seed!r}"
        )
    cls = algo_class(algo)
    hp_raw = load_hyperparams(algo, hyperparams)
    hp = split_hyperparams(hp_raw)
    total = int(timesteps if timesteps is not None else hp["n_timesteps"])
    if total < 1:
        raise ValueError(f"timesteps must be >= 1, got {total}")
    n_envs = int(n_envs if n_envs is not None else hp["n_envs"])
    if n_envs < 1:
        raise ValueError(f"n_envs must be >= 1, got {n_envs}")
    env_kwargs = {**TRAINING_DEFAULTS, **hp["env_kwargs"], **(env_overrides or {}), "scenario": scenario}
    out = Path(out)
    if not resume and (out / "checkpoint" / "state.json").exists():
        raise ValueError(f"out: {out} already holds a training run; continue it with --resume or choose another --out")
    out.mkdir(parents=True, exist_ok=True)
    tb = str(out / "tb")
    venv = make_train_env(n_envs, seed, env_kwargs)
    state = {
        "algo": algo,
        "scenario": scenario,
        "seed": seed,
        "n_envs": n_envs,
        "timesteps_total": total,
        "normalize": hp["normalize"],
        "env_kwargs": env_kwargs,
    }
    started = time.time()
    if resume:
        model, venv, old = load_checkpoint(out / "checkpoint", venv, tb)
        for k in ("algo", "scenario", "seed", "n_envs", "env_kwargs"):
            if old.get(k) != state[k]:
                raise CheckpointError(
                    f"{out / 'checkpoint' / 'state.json'}: the checkpoint has {k} = {old.get(k)!r}, "
                    f"this run {state[k]!r}"
                )
        wall_before = float(old.get("wall_time_s", 0.0))
    else:
        if hp["normalize"] is not None:
            venv = VecNormalize(venv, **{"gamma": hp["algo_kwargs"].get("gamma", 0.99), **hp["normalize"]})
        kwargs = dict(hp["algo_kwargs"])
        if hp["noise_std"] is not None:
            n_act = venv.action_space.shape[0]
            kwargs["action_noise"] = NormalActionNoise(np.zeros(n_act), hp["noise_std"] * np.ones(n_act))
        model = cls(env=venv, seed=seed, tensorboard_log=tb, verbose=0, device="cpu", **kwargs)
        wall_before = 0.0
    done = int(model.num_timesteps)

    def meta() -> dict[str, Any]:
        return {
            **state,
            "env_id": ENV_ID,
            "hyperparams": hp_raw,
            "hyperparams_file": str(hyperparams or f"train/hyperparams/{algo}.yml"),
            "timesteps_done": int(model.num_timesteps),
            "wall_time_s": round(wall_before + time.time() - started, 1),
            "command": command,
            "eval_seeds": f"{EVAL_SEED_BASE} + i",
            "train_seeds": f"{seed} + env index (< {TRAIN_SEED_LIMIT})",
            "versions": versions(),
        }

    cb = _make_callback(out, scenario, eval_freq, n_eval, ckpt_freq, env_kwargs, state, meta)
    remaining = total - done
    if remaining > 0:
        try:
            model.learn(
                remaining, callback=cb, reset_num_timesteps=not resume, progress_bar=progress_bar, tb_log_name="run"
            )
        except KeyboardInterrupt:
            state["wall_time_s"] = wall_before + time.time() - started
            save_checkpoint(model, model.get_env(), out / "checkpoint", state)
            print(
                f"\ninterrupted at {model.num_timesteps} steps: checkpoint saved in {out / 'checkpoint'}; "
                f"continue with the same command and --resume",
                file=sys.stderr,
            )
            raise
    state["wall_time_s"] = wall_before + time.time() - started
    venv = model.get_env()
    save_checkpoint(model, venv, out / "checkpoint", state)
    stem = out / "model"
    save_agent(model, venv, stem, meta())
    return stem


# -- CLI ---------------------------------------------------------------------------------------------
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``funnel-arm train``."""
    parser.add_argument("--algo", choices=ALGOS, default="sac", help="algorithm (default sac)")
    parser.add_argument("--scenario", default="random", help="training scenario (default random)")
    parser.add_argument("--timesteps", type=int, default=None, help="total steps (default: the file's n_timesteps)")
    parser.add_argument("--seed", type=int, default=0, help=f"training seed in [0, {TRAIN_SEED_LIMIT}) (default 0)")
    parser.add_argument("--out", required=True, help="run directory")
    parser.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint")
    parser.add_argument("--n-envs", type=int, default=None, help="parallel environments (default: the file's)")
    parser.add_argument("--hyperparams", default=None, help="zoo-format YAML (default train/hyperparams/ALGO.yml)")
    parser.add_argument("--eval-freq", type=int, default=10_000, help="steps between evaluations (0: none)")
    parser.add_argument("--eval-episodes", type=int, default=20, help="held-out episodes per evaluation")
    parser.add_argument("--checkpoint-freq", type=int, default=10_000, help="steps between checkpoints (0: end only)")
    parser.add_argument(
        "--env-kwarg",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="environment keyword argument over the file's (YAML value), e.g. tracking_weight=2",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def parse_env_kwargs(items: list[str]) -> dict[str, Any]:
    """``["key=value", ...]`` with YAML values."""
    import yaml

    out: dict[str, Any] = {}
    for it in items:
        if "=" not in it:
            raise ValueError(f"--env-kwarg must be KEY=VALUE, got {it!r}")
        k, v = it.split("=", 1)
        out[k.strip()] = yaml.safe_load(v)
    return out


def run(args: argparse.Namespace) -> int:
    """``funnel-arm train``."""
    command = "funnel-arm " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if sys.argv else None
    try:
        t0 = time.time()
        stem = train(
            args.algo,
            args.scenario,
            args.timesteps,
            args.seed,
            args.out,
            resume=args.resume,
            n_envs=args.n_envs,
            hyperparams=args.hyperparams,
            eval_freq=args.eval_freq,
            n_eval=args.eval_episodes,
            ckpt_freq=args.checkpoint_freq,
            progress_bar=not args.no_progress,
            env_overrides=parse_env_kwargs(args.env_kwarg),
            command=command,
        )
    except KeyboardInterrupt:
        return 130
    except ValueError as exc:  # CheckpointError included
        print(f"funnel-arm train: {exc}", file=sys.stderr)
        return 2
    print(f"saved {stem}.zip (+ .pkl, .json) after {time.time() - t0:.0f} s")
    return 0
