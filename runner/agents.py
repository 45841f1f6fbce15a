"""Saved agents on disk: their files, loading and saving, and the shipped ones by name.

A saved agent is two files with one stem: ``NAME.zip`` (the SB3 model and its VecNormalize statistics as data,
:mod:`runner.weights`: JSON and ``.npy`` arrays, nothing pickled) and ``NAME.json`` (its description: algorithm,
environment keyword arguments, seed, safety, versions). The shipped agents live in :data:`AGENTS_DIR`
(``train/agents/``), the learned attacker in :data:`ATTACKERS_DIR`.

Files of the pickled format that earlier versions wrote (SB3's own ``NAME.zip`` with ``NAME.pkl``) are refused
with :class:`~runner.errors.LegacyFormatError` before anything in them is read; :mod:`train.convert` converts them
once (and imports agents trained elsewhere).
"""

from __future__ import annotations

import json
import platform
from pathlib import Path
from typing import Any

import numpy as np

from funnel_env.env import OBS_NAMES
from runner.algos import algo_class
from runner.errors import CheckpointError, LegacyFormatError
from runner.files import atomic_write, write_json
from runner.inference import SB3Agent
from runner.weights import is_legacy_sb3_zip, normalizer_from_state, read_model, write_model


def agent_paths(path: str | Path) -> tuple[Path, Path, Path]:
    """The ``.zip``, ``.pkl`` and ``.json`` files of a saved agent given any of them or its stem (``.pkl``: the
    VecNormalize pickle of the old format, never read)."""
    p = Path(path)
    stem = p.with_suffix("") if p.suffix in (".zip", ".pkl", ".json") else p
    return stem.with_suffix(".zip"), stem.with_suffix(".pkl"), stem.with_suffix(".json")


def read_description(path: Path, what: str) -> tuple[dict[str, Any], Any]:
    """Read a JSON file with an ``algo`` key; returns ``(document, SB3 class)`` or raises :class:`CheckpointError`."""
    try:
        doc = json.loads(Path(path).read_text())
        algo = doc["algo"]
    except (json.JSONDecodeError, KeyError, TypeError, UnicodeDecodeError) as exc:
        raise CheckpointError(f"{path}: not a funnel-arm {what} ({exc!r})") from None
    try:
        return doc, algo_class(algo, what=str(path))
    except ValueError as exc:
        raise CheckpointError(str(exc)) from None


LEGACY_AGENT = "a saved agent in the pickled format of stable-baselines3 (NAME.zip with cloudpickled data, NAME.pkl)"
"""How messages name the format that :func:`load_agent` refuses."""


def load_agent(path: str | Path, env: Any = None) -> SB3Agent:
    """Load a saved agent (``NAME.zip`` with ``NAME.json``): weights and statistics as data, nothing unpickled.

    Parameters
    ----------
    path : str or Path
        The ``.zip`` (or the stem).
    env : gym.Env, optional
        If given, the model's observation and action spaces are checked against it.

    Raises
    ------
    LegacyFormatError
        For an agent in the pickled format (SB3's own ``.zip``, a ``.pkl``), before anything in it is read.
    CheckpointError
        Naming the file that is missing, corrupt or does not fit.
    """
    import torch

    torch.set_num_threads(1)
    zpath, _, jpath = agent_paths(path)
    if zpath.is_file() and is_legacy_sb3_zip(zpath):  # ours of earlier versions, or a plain SB3 zip
        raise LegacyFormatError(f"{zpath}: {LEGACY_AGENT}, which could run code when loaded; it is not loaded", zpath)
    for f in (zpath, jpath):
        if not f.is_file():
            raise CheckpointError(f"saved agent incomplete: {f} not found (an agent is NAME.zip + NAME.json)")
    config, cls = read_description(jpath, "agent description")
    model, vn_state, _ = read_model(zpath, cls)
    normalizer = normalizer_from_state(vn_state) if vn_state is not None and vn_state["norm_obs"] else None
    obs_rms = None if normalizer is None else normalizer.obs_rms
    if normalizer is None and (config.get("normalize") or {}).get("norm_obs"):
        raise CheckpointError(f"{zpath}: no observation statistics, but the agent was trained with VecNormalize")
    n_obs = len(OBS_NAMES)
    if model.observation_space.shape != (n_obs,):
        raise CheckpointError(
            f"{zpath}: observation space {model.observation_space} does not match FunnelArm-v0's ({n_obs} entries)"
        )
    if getattr(model.action_space, "shape", None) != (1,):
        raise CheckpointError(
            f"{zpath}: action space {model.action_space} does not match FunnelArm-v0's (one torque, shape (1,))"
        )
    if obs_rms is not None and np.shape(obs_rms.mean) != (n_obs,):
        raise CheckpointError(
            f"{zpath}: statistics for {np.shape(obs_rms.mean)} observations, FunnelArm-v0 has {n_obs}"
        )
    if env is not None:
        for name in ("observation_space", "action_space"):
            want, got = getattr(env, name), getattr(model, name)
            if want.shape != got.shape or not np.allclose(want.low, got.low) or not np.allclose(want.high, got.high):
                raise CheckpointError(f"{zpath}: {name} {got} does not match the environment's {want}")
    return SB3Agent(model, normalizer, config).evaluation_only()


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


def normalizer_of(venv: Any) -> Any:
    from stable_baselines3.common.vec_env import VecNormalize

    return venv if isinstance(venv, VecNormalize) else None


def save_agent(model: Any, venv: Any, stem: Path, meta: dict[str, Any]) -> None:
    """Save ``stem.zip`` (model and VecNormalize statistics, if any, :func:`runner.weights.write_model`) and
    ``stem.json`` (meta), each atomically."""
    stem = Path(stem)
    atomic_write(stem.with_suffix(".zip"), lambda p: write_model(model, p, normalizer_of(venv)))
    write_json(stem.with_suffix(".json"), meta)


AGENTS_DIR = Path(__file__).resolve().parents[1] / "train" / "agents"
"""Where the shipped agents live (``NAME.zip`` + ``NAME.json``; package data)."""


ATTACKERS_DIR = Path(__file__).resolve().parents[1] / "train" / "attackers"
"""Where the shipped learned attacker lives (``adv-learned.zip`` + ``.json``; package data)."""


LEARNED_ATTACKER_NAME = "adv-learned"
"""The learned attacker's name (``--policy adv-learned``, ``funnel-arm attack --adversaries``)."""


LEARNED_ATTACKER = ATTACKERS_DIR / f"{LEARNED_ATTACKER_NAME}.zip"
"""The shipped learned attacker (PPO; its JSON holds the command that trained it)."""


def shipped_agents(directory: str | Path = AGENTS_DIR) -> list[Path]:
    """The ``.zip`` files of the agents in ``directory`` (sorted)."""
    return sorted(Path(directory).glob("*.zip"))


def agent_labels(paths: list[str | Path]) -> list[str]:
    """Distinct table labels for saved agents: :func:`agent_label`, with as many parent folders
    as it takes to tell apart agents whose files have the same name (``a/sac``, ``b/sac``)."""
    zips = [Path(p).with_suffix(".zip") if Path(p).suffix in (".pkl", ".json") else Path(p) for p in paths]
    labels = [agent_label(z) for z in zips]
    for depth in range(1, 64):
        dup = {lab for lab in labels if labels.count(lab) > 1}
        if not dup:
            return labels
        for i, z in enumerate(zips):
            if labels[i] in dup:
                base = z.parent if z.stem == "model" and z.parent.name else z.with_suffix("")
                parts = base.absolute().parts
                labels[i] = "/".join(parts[-(depth + 1) :])
    return [f"{lab}#{i}" for i, lab in enumerate(labels)]  # pragma: no cover - the same file given twice


def agent_label(path: str | Path) -> str:
    """Name of a saved agent in tables: its stem, or its directory's name for a run's final ``DIR/model.zip``."""
    zpath = agent_paths(path)[0]
    return zpath.parent.name if zpath.stem == "model" and zpath.parent.name else zpath.stem
