"""A training run's directory: its resumable checkpoint, its evaluation rows and the keys that identify it.

A run directory holds the final and best agents (:mod:`runner.agents`), ``eval.csv`` (:data:`EVAL_COLUMNS`) and
``checkpoint/`` (:data:`RUN_ENTRIES`; the checkpoint's ``model.zip`` also holds the optimizers and the replay
buffer). :data:`RUN_IDENTITY` names the description keys that identify a run.
"""

from __future__ import annotations

import csv
import json
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from funnel_env.errors import ParamError
from runner.agents import normalizer_of, read_description
from runner.errors import CheckpointError, LegacyFormatError
from runner.files import DirLock, atomic_write, write_csv, write_json
from runner.weights import is_legacy_sb3_zip, read_model, vecnormalize_from_state, write_model


def save_checkpoint(model: Any, venv: Any, ckpt: Path, state: dict[str, Any]) -> None:
    """A resumable checkpoint in ``ckpt/``: ``model.zip`` (model, optimizers, VecNormalize statistics and, off-policy,
    the replay buffer: one file, :func:`runner.weights.write_model`), then ``state.json``.

    Each file is written atomically and ``state.json`` last, so a checkpoint interrupted half-way still has the
    previous state.
    """
    from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm

    ckpt = Path(ckpt)
    off_policy = isinstance(model, OffPolicyAlgorithm)
    atomic_write(ckpt / "model.zip", lambda p: write_model(model, p, normalizer_of(venv), replay_buffer=off_policy))
    write_json(ckpt / "state.json", {**state, "timesteps_done": int(model.num_timesteps)})


def load_checkpoint(ckpt: Path, venv: Any, tensorboard_log: str | None) -> tuple[Any, Any, dict[str, Any]]:
    """Load ``ckpt/`` onto a fresh training env; returns ``(model, venv, state)``.

    The messages' advice speaks of the train command's own option for the run directory (:func:`option`).

    Raises
    ------
    LegacyFormatError
        For a checkpoint in the pickled format (written by an earlier version), before anything in it is read.
    CheckpointError
        If a file is missing, corrupt, or the model does not fit the environment (the message names the file).
    """
    from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm

    from train.run_config import option

    out_name = option("out")
    ckpt = Path(ckpt)
    spath = ckpt / "state.json"
    if not spath.is_file():
        raise CheckpointError(f"cannot resume: {spath} not found (no checkpoint in {ckpt})")
    state, cls = read_description(spath, "checkpoint state")
    mpath = ckpt / "model.zip"
    if not mpath.is_file():
        raise CheckpointError(f"cannot resume: {mpath} not found")
    if is_legacy_sb3_zip(mpath):
        raise LegacyFormatError(
            f"cannot resume: {mpath} is a checkpoint in the pickled format of stable-baselines3, which could run "
            f"code when loaded; it is not loaded (start the run afresh in another {out_name})"
        )
    normalize = state.get("normalize") is not None

    def make_env(vn_state: Any) -> Any:
        if not normalize:
            return venv
        if vn_state is None:
            raise CheckpointError(f"cannot resume: {mpath} has no VecNormalize statistics (the run uses VecNormalize)")
        return vecnormalize_from_state(vn_state, venv)

    model, _, _ = read_model(mpath, cls, make_env, tensorboard_log, replay_buffer=issubclass(cls, OffPolicyAlgorithm))
    damage = optimizer_damage(model)
    if damage is not None:
        raise CheckpointError(
            f"cannot resume: {mpath} has a damaged optimizer state ({damage}; a step was cut half-way); move "
            f"{ckpt} away to resume from nothing, or start the run afresh in another {out_name}"
        )
    return model, model.get_env(), state


RUN_ENTRIES = (
    "model.zip",
    "model.pkl",
    "model.json",
    "best.zip",
    "best.pkl",
    "best.json",
    "checkpoint",
    "eval.csv",
    "tb",
)
"""What a run directory holds; a fresh run refuses a directory with any of them (``--resume`` continues it)."""


@contextmanager
def lock_run_dir(directory: str | Path, param: str = "out") -> Iterator[DirLock]:
    """:class:`runner.files.DirLock` on a run directory while the block runs; a refusal is a ParamError naming
    ``param`` (the directory is a file, or another process writes it)."""
    try:
        lock = DirLock(directory).acquire()
    except ParamError as exc:
        raise exc.renamed(param) from None
    except ValueError as exc:
        raise ParamError(param, str(exc)) from None
    try:
        yield lock
    finally:
        lock.release()


RUN_IDENTITY = ("algo", "seed", "scenario", "n_envs", "env_kwargs", "safety", "intervention_penalty")
"""The keys of a run's description (``model.json``, ``checkpoint/state.json``) that identify the run: a resumed
run, a sweep's plan and a retraining must agree on them."""


def identity_mismatch(doc: dict[str, Any], want: dict[str, Any]) -> tuple[str, Any, Any] | None:
    """The first :data:`RUN_IDENTITY` key on which ``doc`` and ``want`` differ, as ``(key, doc's, want's)``.

    A missing ``safety`` is the empty one (runs written before safety existed), a missing
    ``intervention_penalty`` 0 (it is written only when it is not). Returns None if they agree.
    """
    for k in RUN_IDENTITY:
        got, wanted = doc.get(k), want.get(k)
        if k == "safety":
            got, wanted = got or {}, wanted or {}
        elif k == "intervention_penalty":
            got, wanted = got or 0.0, wanted or 0.0
        if got != wanted:
            return k, doc.get(k), want.get(k)
    return None


def read_retrain_config(zpath: Path) -> dict[str, Any]:
    """The training configuration recorded in a saved agent's JSON (for ``--retrain``), checked.

    Raises
    ------
    ValueError
        Naming the JSON file if it is missing, not JSON, or lacks a key that retraining needs.
    """
    jpath = Path(zpath).with_suffix(".json")
    try:
        meta = json.loads(jpath.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{jpath}: cannot read the agent description ({exc})") from None
    need = (*(k for k in RUN_IDENTITY if k not in ("safety", "intervention_penalty")), "timesteps_total", "hyperparams")
    missing = [k for k in need if not isinstance(meta, dict) or k not in meta]
    if missing:
        raise ValueError(f"{jpath}: cannot retrain, the description lacks {', '.join(missing)}")
    return meta


def _optimizers(model: Any) -> list[tuple[str, Any]]:
    """``(name, torch optimizer)`` of every optimizer of an SB3 model (policy, actor, critic, entropy coefficient)."""
    import torch

    found: dict[int, tuple[str, Any]] = {}
    policy = getattr(model, "policy", None)
    owners = [("policy", policy)] + [(n, m) for n, m in policy.named_modules() if n] if policy is not None else []
    for name, owner in owners:
        opt = getattr(owner, "optimizer", None)
        if isinstance(opt, torch.optim.Optimizer):
            found.setdefault(id(opt), (f"{name}.optimizer", opt))
    opt = getattr(model, "ent_coef_optimizer", None)
    if isinstance(opt, torch.optim.Optimizer):
        found.setdefault(id(opt), ("ent_coef_optimizer", opt))
    return list(found.values())


def optimizer_damage(model: Any) -> str | None:
    """What is incomplete in the optimizers' state of ``model`` (a step cut half-way), or None if it is whole.

    Adam (SB3's optimizer) builds the state of each parameter lazily in its first step: ``step``,
    ``exp_avg``, ``exp_avg_sq``. A state with only some of them cannot be stepped again (``KeyError``).
    """
    import torch

    for name, opt in _optimizers(model):
        need = {"step", "exp_avg", "exp_avg_sq"} if isinstance(opt, (torch.optim.Adam, torch.optim.AdamW)) else set()
        states = [opt.state[p] for g in opt.param_groups for p in g["params"] if p in opt.state and opt.state[p]]
        keys = set().union(*states) | need if states else set()
        for i, st in enumerate(states):
            missing = sorted(keys - set(st))
            if missing:
                return f"{name}: the state of parameter {i} lacks {', '.join(missing)}"
    return None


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
    """Rewrite ``eval.csv`` with ``rows`` atomically (:func:`runner.files.write_csv`).

    A kill leaves either the previous file or the new one, so rows are never cut or glued together.
    """
    write_csv(path, rows, EVAL_COLUMNS)
