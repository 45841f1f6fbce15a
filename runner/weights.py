"""stable-baselines3 models as data: written and rebuilt without pickle.

A model file (a saved agent's ``NAME.zip``, a run's ``checkpoint/model.zip``) is a zip archive of

``model.json``
    :data:`FORMAT` and its version, the algorithm, the policy's name (``MlpPolicy``), the model's settings
    (SB3's attributes: hyperparameters, spaces, ``policy_kwargs`` with the network's architecture, counters),
    the layout of its state dicts, the VecNormalize statistics (or null) and, in a checkpoint, the replay
    buffer's counters. Arrays are referenced by name.
``arrays/NAME.npy``
    Every array and tensor: the network weights, the optimizers' moments, the normalisation statistics and
    the replay buffer, in numpy's ``.npy`` format, read with ``allow_pickle=False``.

Loading reads JSON and ``.npy`` arrays only: nothing in the file is unpickled or executed. Classes named in
the file (an activation function, an optimizer, a buffer class, a schedule) must be among :func:`_allowed`.
The model is rebuilt as stable-baselines3's ``load`` does it (the algorithm's constructor without setup,
the attributes, ``_setup_model``, ``set_parameters``), so its actions are those of the model that was
saved, bit for bit. The pickled format of SB3 (a ``data`` entry with cloudpickled objects) is refused with
:class:`~runner.errors.LegacyFormatError`.
"""

from __future__ import annotations

import io
import json
import math
import zipfile
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from runner.errors import CheckpointError, LegacyFormatError

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "is_legacy_sb3_zip",
    "write_model",
    "read_model",
    "normalizer_from_state",
    "vecnormalize_state",
    "vecnormalize_from_state",
]

FORMAT = "funnel-arm-sb3"
"""The ``format`` of ``model.json``."""
FORMAT_VERSION = 1
"""Its version (a reader refuses a newer one)."""

_SKIP = {
    # besides what SB3's save leaves out: derived, machine-bound or rebuilt by _setup_model / the next learn()
    "policy_class",
    "lr_schedule",
    "tensorboard_log",
    "_last_obs",
    "_last_episode_starts",
    "_last_original_obs",
}
_MAX_JSON = 64 * 2**20
_DATE = (1980, 1, 1, 0, 0, 0)


class _FormatError(ValueError):
    """Something in the model that the data format cannot hold (a message naming the attribute)."""


# -- classes that a file may name ------------------------------------------------------------------------------
def _allowed() -> dict[str, Any]:
    """The classes that ``model.json`` may name: torch's activations and optimizers, SB3's buffers, feature
    extractors, schedules and action noises, numpy's scalar types. Nothing else is ever looked up."""
    import torch
    from stable_baselines3.common import buffers, noise, torch_layers, utils

    out: dict[str, Any] = {}
    for mod, base in ((torch.nn.modules.activation, torch.nn.Module), (torch.optim, torch.optim.Optimizer)):
        for v in vars(mod).values():
            if isinstance(v, type) and issubclass(v, base):
                out[f"{v.__module__}.{v.__qualname__}"] = v
    sb3 = [
        buffers.ReplayBuffer,
        buffers.DictReplayBuffer,
        buffers.RolloutBuffer,
        buffers.DictRolloutBuffer,
        torch_layers.FlattenExtractor,
        torch_layers.NatureCNN,
        torch_layers.CombinedExtractor,
        utils.FloatSchedule,
        utils.LinearSchedule,
        utils.ConstantSchedule,
        noise.NormalActionNoise,
        noise.OrnsteinUhlenbeckActionNoise,
    ]
    for v in sb3 + [np.float16, np.float32, np.float64, np.int32, np.int64, np.bool_]:
        out[f"{v.__module__}.{v.__qualname__}"] = v
    return out


_OBJECTS = ("FloatSchedule", "LinearSchedule", "ConstantSchedule", "NormalActionNoise", "OrnsteinUhlenbeckActionNoise")


def _class_name(cls: Any, where: str) -> str:
    name = f"{cls.__module__}.{cls.__qualname__}"
    if _allowed().get(name) is not cls:
        raise _FormatError(f"{where}: the class {name} cannot be kept in the data format")
    return name


# -- encoding: Python values -> JSON with arrays by reference ---------------------------------------------------
def _encode(v: Any, where: str, arrays: dict[str, np.ndarray]) -> Any:
    import torch
    from gymnasium import spaces
    from stable_baselines3.common.type_aliases import TrainFreq

    if v is None or isinstance(v, (bool, str)):
        return v
    if isinstance(v, int):
        return v
    if isinstance(v, float):
        return v if math.isfinite(v) else {"__float__": repr(v)}
    if isinstance(v, (np.ndarray, np.generic)) or isinstance(v, torch.Tensor):
        kind = "__tensor__" if isinstance(v, torch.Tensor) else "__array__"
        a = v.detach().cpu().numpy() if isinstance(v, torch.Tensor) else np.asarray(v)
        if a.dtype.hasobject:
            raise _FormatError(f"{where}: an array of Python objects cannot be kept in the data format")
        key = where.replace(" ", "_")
        arrays[key] = a
        return {kind: key, "scalar": True} if isinstance(v, np.generic) else {kind: key}
    if isinstance(v, TrainFreq):
        return {"__train_freq__": [int(v.frequency), v.unit.value]}
    if isinstance(v, tuple):
        return {"__tuple__": [_encode(x, f"{where}/{i}", arrays) for i, x in enumerate(v)]}
    if isinstance(v, list):
        return [_encode(x, f"{where}/{i}", arrays) for i, x in enumerate(v)]
    if isinstance(v, deque):
        return {"__deque__": [_encode(x, f"{where}/{i}", arrays) for i, x in enumerate(v)], "maxlen": v.maxlen}
    if isinstance(v, dict):
        if all(isinstance(k, str) and not k.startswith("__") for k in v):
            return {k: _encode(x, f"{where}/{k}", arrays) for k, x in v.items()}
        return {
            "__items__": [
                [_encode(k, f"{where}/key{i}", arrays), _encode(x, f"{where}/{k}", arrays)]
                for i, (k, x) in enumerate(v.items())
            ]
        }
    if isinstance(v, spaces.Box):
        return {
            "__box__": {
                "low": _encode(v.low, f"{where}/low", arrays),
                "high": _encode(v.high, f"{where}/high", arrays),
                "dtype": str(v.dtype),
            }
        }
    if isinstance(v, spaces.Discrete):
        return {"__discrete__": [int(v.n), int(v.start)]}
    if isinstance(v, type):
        return {"__class__": _class_name(v, where)}
    if type(v).__name__ in _OBJECTS:
        name = _class_name(type(v), where)
        return {"__object__": name, "state": _encode(dict(vars(v)), where, arrays)}
    raise _FormatError(f"{where}: a {type(v).__module__}.{type(v).__qualname__} cannot be kept in the data format")


def _decode(v: Any, arrays: Any, where: str) -> Any:
    if isinstance(v, list):
        return [_decode(x, arrays, where) for x in v]
    if not isinstance(v, dict):
        return v
    if "__float__" in v:
        return float(v["__float__"])
    if "__array__" in v or "__tensor__" in v:
        import torch

        a = arrays(v.get("__array__", v.get("__tensor__")))
        if "__tensor__" in v:
            return torch.from_numpy(a)
        return a[()] if v.get("scalar") else a
    if "__tuple__" in v:
        return tuple(_decode(x, arrays, where) for x in v["__tuple__"])
    if "__deque__" in v:
        return deque(_decode(v["__deque__"], arrays, where), maxlen=v["maxlen"])
    if "__items__" in v:
        return {_decode(k, arrays, where): _decode(x, arrays, where) for k, x in v["__items__"]}
    if "__train_freq__" in v:
        from stable_baselines3.common.type_aliases import TrainFreq, TrainFrequencyUnit

        f, unit = v["__train_freq__"]
        return TrainFreq(int(f), TrainFrequencyUnit(unit))
    if "__box__" in v:
        from gymnasium import spaces

        b = v["__box__"]
        low, high = _decode(b["low"], arrays, where), _decode(b["high"], arrays, where)
        return spaces.Box(low, high, dtype=np.dtype(b["dtype"]))
    if "__discrete__" in v:
        from gymnasium import spaces

        return spaces.Discrete(*v["__discrete__"])
    if "__class__" in v or "__object__" in v:
        name = str(v.get("__class__", v.get("__object__")))
        cls = _allowed().get(name)
        if cls is None:
            raise CheckpointError(f"{where}: names the class {name!r}, which a model file may not name")
        if "__class__" in v:
            return cls
        obj = cls.__new__(cls)
        obj.__dict__.update(_decode(v["state"], arrays, where))
        return obj
    return {k: _decode(x, arrays, where) for k, x in v.items()}


# -- VecNormalize ------------------------------------------------------------------------------------------------
_VN_SETTINGS = ("training", "norm_obs", "norm_reward", "clip_obs", "clip_reward", "gamma", "epsilon", "norm_obs_keys")


def vecnormalize_state(vn: Any) -> dict[str, Any]:
    """What a VecNormalize needs to normalise (and to go on training): its settings and running statistics."""
    rms = {
        k: {"mean": getattr(vn, k).mean, "var": getattr(vn, k).var, "count": float(getattr(vn, k).count)}
        for k in ("obs_rms", "ret_rms")
        if hasattr(vn, k)
    }
    return {**{k: getattr(vn, k) for k in _VN_SETTINGS}, **rms}


def _running_mean_std(d: dict[str, Any]) -> Any:
    from stable_baselines3.common.running_mean_std import RunningMeanStd

    r = RunningMeanStd(shape=np.shape(d["mean"]))
    r.mean, r.var, r.count = np.asarray(d["mean"], np.float64), np.asarray(d["var"], np.float64), float(d["count"])
    return r


def normalizer_from_state(state: dict[str, Any]) -> Any:
    """A VecNormalize without an environment, as SB3's unpickled ``.pkl`` was: its ``normalize_obs`` works."""
    from stable_baselines3.common.vec_env import VecNormalize

    vn = VecNormalize.__new__(VecNormalize)
    vn.__setstate__(
        {
            **{k: state[k] for k in _VN_SETTINGS},
            **{k: _running_mean_std(state[k]) for k in ("obs_rms", "ret_rms") if k in state},
        }
    )
    return vn


def vecnormalize_from_state(state: dict[str, Any], venv: Any) -> Any:
    """A VecNormalize on ``venv`` with the saved settings and statistics (as ``VecNormalize.load`` gives it)."""
    from stable_baselines3.common.vec_env import VecNormalize

    vn = VecNormalize(venv, **{k: state[k] for k in _VN_SETTINGS})
    for k in ("obs_rms", "ret_rms"):
        if k in state:
            setattr(vn, k, _running_mean_std(state[k]))
    return vn


# -- the replay buffer ------------------------------------------------------------------------------------------
_RB_ARRAYS = ("observations", "next_observations", "actions", "rewards", "dones", "timeouts")


def _replay_buffer_state(rb: Any) -> dict[str, Any]:
    """The filled rows of a ReplayBuffer's arrays (rows past ``pos`` of a buffer that is not full are zeros)."""
    from stable_baselines3.common.buffers import ReplayBuffer

    if type(rb) is not ReplayBuffer:
        raise _FormatError(f"replay buffer: a {type(rb).__name__} is not kept in the data format (ReplayBuffer only)")
    used = rb.buffer_size if rb.full else rb.pos
    arrays = {k: getattr(rb, k)[:used] for k in _RB_ARRAYS if isinstance(getattr(rb, k, None), np.ndarray)}
    return {
        "pos": int(rb.pos),
        "full": bool(rb.full),
        "buffer_size": int(rb.buffer_size),
        "n_envs": int(rb.n_envs),
        "arrays": arrays,
    }


def _load_replay_buffer(rb: Any, state: dict[str, Any], where: str) -> None:
    if (state["buffer_size"], state["n_envs"]) != (rb.buffer_size, rb.n_envs):
        raise CheckpointError(
            f"{where}: replay buffer of {state['buffer_size']} x {state['n_envs']} rows, the model "
            f"has {rb.buffer_size} x {rb.n_envs}"
        )
    for k, a in state["arrays"].items():
        dst = getattr(rb, k, None)
        if not isinstance(dst, np.ndarray) or a.shape[1:] != dst.shape[1:] or len(a) > len(dst) or a.dtype != dst.dtype:
            raise CheckpointError(f"{where}: replay buffer array {k} {a.shape} {a.dtype} does not fit the model's")
        dst[: len(a)] = a
    rb.pos, rb.full = int(state["pos"]), bool(state["full"])


# -- files -------------------------------------------------------------------------------------------------------
def is_legacy_sb3_zip(path: str | Path) -> bool:
    """Whether ``path`` is stable-baselines3's own zip (a ``data`` entry, cloudpickled objects inside)."""
    try:
        with zipfile.ZipFile(path) as zf:
            names = set(zf.namelist())
    except (OSError, zipfile.BadZipFile):
        return False
    return "data" in names and "model.json" not in names


def write_model(
    model: Any,
    path: str | Path,
    vecnormalize: Any = None,
    replay_buffer: bool = False,
    meta: dict[str, Any] | None = None,
) -> None:
    """Write ``model`` (and the statistics of ``vecnormalize``, a VecNormalize or its :func:`vecnormalize_state`) to
    the zip archive ``path`` (not atomic: give a temporary path, :func:`runner.files.atomic_write`).

    Parameters
    ----------
    model : stable_baselines3.common.base_class.BaseAlgorithm
    path : path
    vecnormalize : VecNormalize or dict, optional
    replay_buffer : bool
        Keep the replay buffer of an off-policy model too (a checkpoint to resume).
    meta : dict, optional
        Recorded under ``meta`` (e.g. what a conversion changed).

    Raises
    ------
    ValueError
        If the model holds something the data format cannot (a message naming the attribute).
    """
    import stable_baselines3
    import torch

    cls = type(model)
    state_names, variable_names = model._get_torch_save_params()
    skip = set(_SKIP) | set(model._excluded_save_params()) | {n.split(".")[0] for n in state_names + variable_names}
    policy = next((k for k, c in cls.policy_aliases.items() if c is model.policy_class), None)
    if policy is None:
        raise _FormatError(
            f"policy class {model.policy_class.__qualname__} is not one of {cls.__name__}'s "
            f"({', '.join(cls.policy_aliases)})"
        )
    from stable_baselines3.common.save_util import recursive_getattr

    arrays: dict[str, np.ndarray] = {}
    attrs = {k: v for k, v in model.__dict__.items() if k not in skip}
    attrs["policy_kwargs"] = {k: v for k, v in attrs.get("policy_kwargs", {}).items() if k != "device"}
    doc = {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "algo": cls.__name__.lower(),
        "policy": policy,
        "attributes": _encode(attrs, "attributes", arrays),
        "params": _encode({n: recursive_getattr(model, n).state_dict() for n in state_names}, "params", arrays),
        "variables": _encode({n: recursive_getattr(model, n) for n in variable_names}, "variables", arrays),
        "vecnormalize": None,
        "replay_buffer": None,
        "versions": {
            "stable-baselines3": stable_baselines3.__version__,
            "torch": torch.__version__,
            "numpy": np.__version__,
        },
        "meta": meta or {},
    }
    if vecnormalize is not None:
        vn = vecnormalize if isinstance(vecnormalize, dict) else vecnormalize_state(vecnormalize)
        doc["vecnormalize"] = _encode(vn, "vecnormalize", arrays)
    if replay_buffer and getattr(model, "replay_buffer", None) is not None:
        doc["replay_buffer"] = _encode(_replay_buffer_state(model.replay_buffer), "replay_buffer", arrays)
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED, compresslevel=1) as zf:
        zf.writestr(zipfile.ZipInfo("model.json", _DATE), json.dumps(doc, indent=1), zipfile.ZIP_DEFLATED)
        for key, a in arrays.items():
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.ascontiguousarray(a), allow_pickle=False)
            zf.writestr(zipfile.ZipInfo(f"arrays/{key}.npy", _DATE), buf.getvalue(), zipfile.ZIP_DEFLATED)


def read_model(
    path: str | Path,
    algo_cls: Any,
    make_env: Callable[[Any], Any] | None = None,
    tensorboard_log: str | None = None,
    replay_buffer: bool = False,
) -> tuple[Any, dict[str, Any] | None, dict[str, Any]]:
    """Rebuild the model of the zip archive ``path`` (:func:`write_model`) on the CPU.

    Parameters
    ----------
    path : path
    algo_cls : type
        The stable-baselines3 class the file must hold (``SAC``, ...).
    make_env : callable, optional
        ``make_env(vecnormalize_state)`` returns the environment to train on (wrapped in the file's VecNormalize
        if it has one, :func:`vecnormalize_from_state`); its spaces are checked against the model's, as SB3's
        ``load`` does. None: a model for prediction only.
    tensorboard_log : str, optional
    replay_buffer : bool
        Load the file's replay buffer into the model (an off-policy checkpoint; it must have one).

    Returns
    -------
    tuple
        ``(model, VecNormalize state or None, model.json's meta)``.

    Raises
    ------
    LegacyFormatError
        For stable-baselines3's own (pickled) zip.
    CheckpointError
        For anything else that is not a model file of this format, or a model that does not fit.
    """
    path = Path(path)
    if is_legacy_sb3_zip(path):
        what = "cloudpickled data, which could run code when loaded"
        raise LegacyFormatError(f"{path}: a stable-baselines3 zip in the pickled format ({what}); not loaded", path)
    try:
        zf = zipfile.ZipFile(path)
    except (OSError, zipfile.BadZipFile) as exc:
        raise CheckpointError(f"{path}: not a model file (not a zip archive: {exc})") from None
    with zf:
        try:
            info = zf.getinfo("model.json")
            if info.file_size > _MAX_JSON:
                raise CheckpointError(f"{path}: model.json is larger than {_MAX_JSON} bytes")
            doc = json.loads(zf.read(info))
        except KeyError:
            raise CheckpointError(f"{path}: not a model file of funnel-arm (no model.json)") from None
        except (ValueError, zipfile.BadZipFile, OSError) as exc:
            raise CheckpointError(f"{path}: model.json cannot be read ({exc})") from None
        if not isinstance(doc, dict) or doc.get("format") != FORMAT:
            raise CheckpointError(f"{path}: model.json is not of the format {FORMAT}")
        if not isinstance(doc.get("version"), int) or doc["version"] > FORMAT_VERSION:
            raise CheckpointError(
                f"{path}: format version {doc.get('version')!r}; this funnel-arm reads "
                f"{FORMAT_VERSION} (a newer funnel-arm wrote it)"
            )
        if doc.get("algo") != algo_cls.__name__.lower():
            raise CheckpointError(
                f"{path}: holds a {doc.get('algo')!r} model, the description says {algo_cls.__name__.lower()!r}"
            )

        def array(key: str) -> np.ndarray:
            with zf.open(f"arrays/{key}.npy") as fh:
                return np.lib.format.read_array(fh, allow_pickle=False)

        try:
            vn = _decode(doc["vecnormalize"], array, str(path))
            env = None if make_env is None else make_env(vn)
            model = _rebuild(doc, array, algo_cls, env, tensorboard_log, str(path))
            if replay_buffer:
                if doc.get("replay_buffer") is None:
                    raise CheckpointError(f"{path}: no replay buffer ({algo_cls.__name__} needs it to resume)")
                _load_replay_buffer(model.replay_buffer, _decode(doc["replay_buffer"], array, str(path)), str(path))
        except CheckpointError:
            raise
        except Exception as exc:  # a damaged or mismatched file: many kinds from numpy, torch and SB3
            raise CheckpointError(
                f"{path}: cannot rebuild the {algo_cls.__name__} model ({type(exc).__name__}: {exc})"
            ) from None
    return model, vn, doc.get("meta") or {}


def _rebuild(doc: dict[str, Any], array: Any, cls: Any, env: Any, tensorboard_log: str | None, where: str) -> Any:
    """As ``BaseAlgorithm.load``: constructor without setup, attributes, ``_setup_model``, the state dicts."""
    from stable_baselines3.common.save_util import recursive_setattr
    from stable_baselines3.common.utils import check_for_correct_spaces

    attrs = _decode(doc["attributes"], array, where)
    if env is not None:
        env = cls._wrap_env(env, attrs.get("verbose", 0))
        check_for_correct_spaces(env, attrs["observation_space"], attrs["action_space"])
        attrs["n_envs"] = env.num_envs
    model = cls(policy=doc["policy"], env=env, device="cpu", _init_setup_model=False)
    model.__dict__.update(attrs)
    model.tensorboard_log = tensorboard_log
    model._setup_model()
    model.set_parameters(_decode(doc["params"], array, where), exact_match=True, device="cpu")
    for name, value in _decode(doc["variables"], array, where).items():
        if value is not None:
            recursive_setattr(model, f"{name}.data", value.data)
    if model.use_sde:
        model.policy.reset_noise()
    return model
