"""Convert an agent of the pickled format, or one trained elsewhere, to the weights-only format once.

This module is the one place that unpickles: stable-baselines3's ``load`` (cloudpickled ``data``) and the
VecNormalize ``.pkl``. Run it only on files you trust. It reads

* a funnel-arm agent of the old format: ``NAME.zip`` (SB3) + ``NAME.json`` [+ ``NAME.pkl``];
* a plain stable-baselines3 ``.zip`` trained elsewhere [+ a VecNormalize ``.pkl``], given with its algorithm;
* an rl-baselines3-zoo run folder (``FunnelArm-v0.zip``, ``FunnelArm-v0/config.yml``,
  ``FunnelArm-v0/vecnormalize.pkl``): the algorithm and the environment's settings (``env_kwargs``,
  ``normalize``) come from the zoo's ``config.yml``, the folder's name (``ppo/FunnelArm-v0_1``) or ``args.yml``;

and writes ``OUT.zip`` + ``OUT.json`` (:mod:`runner.weights`), which loads like the shipped agents. The actions of
the converted agent are those of the original, bit for bit: checked on 256 random observations once the files
are written, and the files are removed if they differ.
"""

from __future__ import annotations

import hashlib
import json
import pickle
from pathlib import Path
from typing import Any

import numpy as np

from funnel_env.errors import ParamError
from runner.agents import agent_paths, load_agent, versions
from runner.errors import CheckpointError
from runner.files import atomic_write, write_json
from runner.seeds import ALGOS, ENV_ID
from runner.weights import is_legacy_sb3_zip, write_model
from train.config import WRAPPER_PATH, split_hyperparams
from train.wrappers import TRAINING_DEFAULTS

__all__ = ["convert_agent", "read_zoo_run"]


def _sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _load_yaml(path: Path) -> Any:
    """``yaml.safe_load`` that also reads the zoo's ``OrderedDict`` and tuple tags (as a dict and a tuple)."""
    import yaml

    class ZooLoader(yaml.SafeLoader):
        pass

    def ordered(loader: Any, node: Any) -> dict[Any, Any]:
        (pairs,) = loader.construct_sequence(node, deep=True)
        return {k: v for k, v in pairs}

    ZooLoader.add_constructor("tag:yaml.org,2002:python/object/apply:collections.OrderedDict", ordered)
    ZooLoader.add_constructor("tag:yaml.org,2002:python/tuple", lambda ld, n: tuple(ld.construct_sequence(n)))
    try:
        return yaml.load(path.read_text(), Loader=ZooLoader)  # noqa: S506 - a SafeLoader with two data tags
    except (OSError, ValueError, yaml.YAMLError) as exc:
        raise CheckpointError(f"{path}: cannot read the zoo's settings ({exc})") from None


def _zoo_pairs(doc: Any) -> dict[str, Any]:
    """The zoo's ``config.yml`` / ``args.yml`` as a mapping."""
    if isinstance(doc, dict):
        return doc
    raise ValueError(f"not a mapping of settings ({type(doc).__name__})")


def read_zoo_run(folder: str | Path, algo: str | None = None) -> dict[str, Any]:
    """The files and settings of an rl-baselines3-zoo run folder.

    Returns
    -------
    dict
        ``zip``, ``pkl`` (or None), ``algo``, ``env_kwargs``, ``normalize`` (dict or None), ``config`` (the
        hyperparameters as the zoo saved them).

    Raises
    ------
    CheckpointError
        Naming the file that is missing or unreadable.
    """
    folder = Path(folder)
    zpath = folder / f"{ENV_ID}.zip"
    cfg_dir = folder / ENV_ID
    if not zpath.is_file():
        best = folder / "best_model.zip"
        if not best.is_file():
            raise CheckpointError(f"{folder}: not an rl-baselines3-zoo run folder ({zpath.name} not found)")
        zpath = best
    cfg_path = cfg_dir / "config.yml"
    if not cfg_path.is_file():
        raise CheckpointError(f"{folder}: {cfg_path} not found (the zoo writes it beside the model)")
    try:
        config = _zoo_pairs(_load_yaml(cfg_path))
    except ValueError as exc:
        raise CheckpointError(f"{cfg_path}: not a zoo config.yml ({exc})") from None
    args_path = cfg_dir / "args.yml"
    args: dict[str, Any] = {}
    if args_path.is_file():
        try:
            args = _zoo_pairs(_load_yaml(args_path))
        except ValueError:  # CheckpointError too: the arguments only help to tell the algorithm
            args = {}
    if algo is None:
        algo = args.get("algo") or folder.parent.name
    if str(algo).lower() not in ALGOS:
        raise CheckpointError(f"{folder}: cannot tell the algorithm (give it; one of {list(ALGOS)})")
    try:
        hp = split_hyperparams(config)
    except ValueError as exc:
        raise CheckpointError(f"{cfg_path}: {exc}") from None
    wrapped = any(WRAPPER_PATH in (w if isinstance(w, str) else w) for w in config.get("env_wrapper") or [])
    env_kwargs = {**(TRAINING_DEFAULTS if wrapped else {}), **hp["env_kwargs"]}
    extra = config.get("env_kwargs") or args.get("env_kwargs") or {}
    if not isinstance(extra, dict):
        raise CheckpointError(f"{cfg_path}: env_kwargs must be a mapping, got {extra!r}")
    env_kwargs.update(extra)
    normalize = hp["normalize"]
    pkl = cfg_dir / "vecnormalize.pkl"
    return {
        "zip": zpath,
        "pkl": pkl if pkl.is_file() else None,
        "algo": str(algo).lower(),
        "env_kwargs": env_kwargs,
        "normalize": normalize,
        "config": config,
    }


def _schedules_as_data(model: Any) -> list[str]:
    """Python functions used as schedules (learning rate, clip range) become their current value; returns the names."""
    from stable_baselines3.common.utils import ConstantSchedule, FloatSchedule, LinearSchedule

    changed = []
    for name in ("learning_rate", "clip_range", "clip_range_vf"):
        v = getattr(model, name, None)
        inner = v.value_schedule if isinstance(v, FloatSchedule) else v
        if callable(inner) and not isinstance(inner, (LinearSchedule, ConstantSchedule)):
            setattr(model, name, float(inner(model._current_progress_remaining)))
            changed.append(name)
    return changed


def convert_agent(
    source: str | Path,
    out: str | Path,
    algo: str | None = None,
    normalizer: str | Path | None = None,
    env_kwargs: dict[str, Any] | None = None,
) -> Path:
    """Convert the agent ``source`` to ``out.zip`` + ``out.json``; returns ``out.zip``.

    Unpickles ``source`` (run it on files you trust only).

    Parameters
    ----------
    source : path
        A funnel-arm agent of the pickled format (``NAME.zip`` beside ``NAME.json``), a stable-baselines3 ``.zip``,
        or an rl-baselines3-zoo run folder.
    out : path
        The new agent's ``.zip`` (or stem); its files must not exist yet.
    algo : {"ppo", "sac", "td3"}, optional
        The algorithm of a plain SB3 ``.zip`` (or of a zoo folder whose name does not tell it).
    normalizer : path, optional
        A VecNormalize ``.pkl`` for a plain SB3 ``.zip`` (default: ``NAME.pkl`` beside it, if any).
    env_kwargs : dict, optional
        The environment's keyword arguments for a plain SB3 ``.zip`` (over the zoo config's for a zoo folder).

    Raises
    ------
    CheckpointError
        Naming the file that cannot be read or converted.
    ValueError
        For an ``out`` whose files exist, or a bad ``algo``.
    """
    source = Path(source)
    zout, _, jout = agent_paths(out)
    for f in (zout, jout):
        if f.exists():
            raise ParamError("out", f"{{param}}: {f} exists (the conversion does not overwrite files)")
    if not source.exists():
        raise CheckpointError(f"{source} not found")
    if algo is not None and str(algo).lower() not in ALGOS:
        raise ParamError("algo", f"{{param}} must be one of {list(ALGOS)}, got {algo!r}")
    meta: dict[str, Any]
    if source.is_dir():
        run = read_zoo_run(source, algo)
        zsrc, pkl, algo = run["zip"], run["pkl"], run["algo"]
        kwargs = {**run["env_kwargs"], **(env_kwargs or {})}
        meta = {
            "algo": algo,
            "env_id": ENV_ID,
            "normalize": run["normalize"],
            "env_kwargs": kwargs,
            "hyperparams": run["config"],
            "trained_by": "rl-baselines3-zoo",
        }
    else:
        zsrc = agent_paths(source)[0]
        jsrc = zsrc.with_suffix(".json")
        if jsrc.is_file():  # a funnel-arm agent of the old format
            try:
                meta = json.loads(jsrc.read_text())
                algo = meta["algo"]
            except (ValueError, KeyError, TypeError) as exc:
                raise CheckpointError(f"{jsrc}: not a funnel-arm agent description ({exc!r})") from None
        else:
            if algo is None:
                raise ParamError(
                    "algo", f"{{param}}: give the algorithm of {zsrc} (one of {list(ALGOS)}): it has no {jsrc.name}"
                )
            meta = {
                "algo": str(algo).lower(),
                "env_id": ENV_ID,
                "normalize": None,
                "env_kwargs": {},
                "trained_by": "stable-baselines3",
            }
        if env_kwargs:
            meta["env_kwargs"] = {**meta.get("env_kwargs", {}), **env_kwargs}
        pkl = Path(normalizer) if normalizer is not None else zsrc.with_suffix(".pkl")
        if normalizer is not None and not pkl.is_file():
            raise CheckpointError(f"{pkl} not found")
        pkl = pkl if pkl.is_file() else None
    algo = str(algo).lower()
    if zsrc.is_file() and not is_legacy_sb3_zip(zsrc) and _is_weights_only(zsrc):
        raise CheckpointError(f"{zsrc}: already in the weights-only format (nothing to convert)")
    model, vn = _load_trusted(zsrc, pkl, algo)
    if vn is not None and meta.get("normalize") is None:
        meta["normalize"] = {"norm_obs": bool(vn.norm_obs), "norm_reward": bool(vn.norm_reward)}
    changed = _schedules_as_data(model)
    sources = [zsrc] + ([pkl] if pkl is not None else [])
    meta["converted"] = {
        "from": [p.name for p in sources],
        "sha256": {p.name: _sha256(p) for p in sources},
        "format": "stable-baselines3 zip with cloudpickled data" + (" + VecNormalize pickle" if pkl else ""),
        "versions": versions(),
        **({"schedules_kept_as_values": changed} if changed else {}),
    }
    meta.pop("converted_note", None)
    zout.parent.mkdir(parents=True, exist_ok=True)
    try:
        atomic_write(zout, lambda p: write_model(model, p, vn))
    except ValueError as exc:
        raise CheckpointError(f"{zsrc}: cannot convert ({exc})") from None
    write_json(jout, meta)
    try:
        _check_same_actions(model, vn, zout)
    except BaseException:
        zout.unlink(missing_ok=True)
        jout.unlink(missing_ok=True)
        raise
    return zout


def _is_weights_only(path: Path) -> bool:
    import zipfile

    try:
        with zipfile.ZipFile(path) as zf:
            return "model.json" in zf.namelist()
    except (OSError, zipfile.BadZipFile):
        return False


def _load_trusted(zsrc: Path, pkl: Path | None, algo: str) -> tuple[Any, Any]:
    """SB3's ``load`` and ``pickle.load``: the unpickling that the conversion is for."""
    import torch

    from runner.algos import algo_class

    torch.set_num_threads(1)
    cls = algo_class(algo)
    try:
        model = cls.load(zsrc, device="cpu")
    except Exception as exc:  # SB3 raises many kinds on a damaged archive or another algorithm's model
        what = f"{type(exc).__name__}: {exc}"
        raise CheckpointError(f"{zsrc}: cannot load it as a {cls.__name__} model ({what})") from None
    vn = None
    if pkl is not None:
        try:
            with open(pkl, "rb") as fh:
                vn = pickle.load(fh)
            vn.normalize_obs(np.zeros_like(vn.obs_rms.mean))
        except Exception as exc:
            raise CheckpointError(f"{pkl}: not VecNormalize statistics ({type(exc).__name__}: {exc})") from None
    return model, vn


def _check_same_actions(model: Any, vn: Any, zout: Path, n: int = 256) -> None:
    """The converted agent's deterministic actions equal the original's on ``n`` random observations, bit for bit."""
    obs = np.random.default_rng(0).normal(scale=2.0, size=(n, *model.observation_space.shape))
    want = model.predict(obs if vn is None else vn.normalize_obs(obs), deterministic=True)[0]
    agent = load_agent(zout)
    got = agent.model.predict(agent.normalize_obs(obs), deterministic=True)[0]
    if not np.array_equal(want, got):
        raise CheckpointError(f"{zout}: the converted agent's actions differ from the original's (not written)")
