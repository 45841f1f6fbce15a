"""Hyperparameter files (rl-baselines3-zoo format); the seed ranges are :mod:`runner.seeds`.

A file ``train/hyperparams/<algo>.yml`` maps the env id ``FunnelArm-v0`` to zoo's keys: ``n_timesteps``,
``policy``, ``n_envs``, ``normalize`` (bool or a string such as ``"{'norm_obs': True, 'norm_reward': False}"``),
``policy_kwargs`` (a string such as ``"dict(net_arch=[64, 64])"``), ``env_wrapper`` (a list of
``{class path: kwargs}``), ``noise_type``/``noise_std`` (TD3) and the algorithm's own keyword arguments.
As in zoo, ``learning_rate`` and ``clip_range`` may be ``"lin_X"``: a value falling linearly from ``X`` at
the start of training to 0 at its end (:func:`linear_schedule`).
"""

from __future__ import annotations

import ast
import math
from pathlib import Path
from typing import Any

from funnel_env.errors import ParamError
from runner.seeds import ALGOS, ENV_ID

__all__ = [
    "HYPERPARAMS_DIR",
    "MAX_TIMESTEPS",
    "check_timesteps",
    "MAX_INTERVENTION_PENALTY",
    "check_intervention_penalty",
    "WRAPPER_PATH",
    "load_hyperparams",
    "read_hyperparams",
    "split_hyperparams",
    "parse_kwargs_string",
    "linear_schedule",
    "SCHEDULE_KEYS",
]

HYPERPARAMS_DIR = Path(__file__).resolve().parent / "hyperparams"

WRAPPER_PATH = "train.wrappers.FunnelArmTraining"

MAX_TIMESTEPS = 1_000_000_000
"""Most environment steps of one training run (``--timesteps`` and a file's ``n_timesteps``; PPO takes about
eleven days for it at 1000 steps/s)."""


MAX_INTERVENTION_PENALTY = 100.0
"""The largest intervention penalty (twice the environment's default termination penalty)."""


def check_intervention_penalty(value: Any) -> float:
    """``value`` as a float in [0, :data:`MAX_INTERVENTION_PENALTY`]; a ParamError naming ``intervention_penalty``."""
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if not ok or not 0.0 <= value <= MAX_INTERVENTION_PENALTY:
        raise ParamError(
            "intervention_penalty",
            f"{{param}} must be a number in [0, {MAX_INTERVENTION_PENALTY:g}], got {value!r}",
        )
    return float(value)


def check_timesteps(timesteps: Any) -> int:
    """``timesteps`` if it is an integer in ``[1, MAX_TIMESTEPS]``.

    Raises
    ------
    ParamError
        Naming ``timesteps`` otherwise.
    """
    if isinstance(timesteps, bool) or not isinstance(timesteps, int) or not 1 <= timesteps <= MAX_TIMESTEPS:
        raise ParamError("timesteps", f"{{param}} must be an integer in [1, {MAX_TIMESTEPS}], got {timesteps!r}")
    return timesteps


_ZOO_KEYS = ("n_timesteps", "policy", "n_envs", "normalize", "env_wrapper", "noise_type", "noise_std")
SCHEDULE_KEYS = ("learning_rate", "clip_range")
"""Keys that take zoo's ``"lin_X"`` schedules."""


def linear_schedule(text: str, what: str = "learning_rate") -> Any:
    """Zoo's ``"lin_X"``: a schedule from ``X`` (progress remaining 1) linearly down to 0 (progress remaining 0).

    Parameters
    ----------
    text : str
        ``"lin_"`` followed by a finite number > 0, e.g. ``"lin_7.3e-4"``.
    what : str
        The key it belongs to (named in the message).

    Returns
    -------
    stable_baselines3.common.utils.LinearSchedule
        ``LinearSchedule(X, 0, 1)``: the value ``X * progress_remaining``, as zoo's ``linear_schedule``.
    """
    from stable_baselines3.common.utils import LinearSchedule

    try:
        start = float(text[len("lin_") :]) if text.startswith("lin_") else math.nan
    except ValueError:
        start = math.nan
    if not (math.isfinite(start) and start > 0):
        raise ValueError(f"hyperparameters: {what} must be a number > 0 or 'lin_X' with a number X > 0, got {text!r}")
    return LinearSchedule(start, 0.0, 1.0)


def load_hyperparams(algo: str, path: str | Path | None = None) -> dict[str, Any]:
    """The ``FunnelArm-v0`` entry of a zoo-format hyperparameter file.

    Parameters
    ----------
    algo : {"ppo", "sac", "td3"}
    path : str or Path, optional
        The YAML file; default ``train/hyperparams/<algo>.yml``.

    Returns
    -------
    dict
        The raw entry (strings such as ``policy_kwargs`` not yet parsed).
    """
    if algo not in ALGOS:
        raise ValueError(f"algo must be one of {list(ALGOS)}, got {algo!r}")
    return read_hyperparams(Path(path) if path is not None else HYPERPARAMS_DIR / f"{algo}.yml")


def read_hyperparams(path: Path) -> dict[str, Any]:
    """The ``FunnelArm-v0`` entry of the zoo-format file ``path`` (:func:`load_hyperparams` without the algorithm).

    Raises
    ------
    ValueError
        Naming the file: missing, unreadable, not YAML, or without a ``FunnelArm-v0`` mapping.
    """
    import yaml

    try:
        with open(path) as fh:
            data = yaml.safe_load(fh)
    except FileNotFoundError:
        raise ValueError(f"hyperparameter file not found: {path}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: cannot read the hyperparameter file ({exc})") from None
    except yaml.YAMLError as exc:
        raise ValueError(f"{path}: not valid YAML ({exc})") from None
    if not isinstance(data, dict) or ENV_ID not in data or not isinstance(data[ENV_ID], dict):
        raise ValueError(f"{path}: needs a mapping with the key {ENV_ID!r} (rl-baselines3-zoo format)")
    return dict(data[ENV_ID])


def parse_kwargs_string(text: str, what: str = "policy_kwargs") -> Any:
    """Parse zoo's Python-literal strings (``"dict(net_arch=[64, 64])"``, ``"{'norm_obs': True}"``) safely.

    Only literals and calls of ``dict(...)`` are accepted (no ``eval``).
    """

    def conv(node: ast.AST) -> Any:
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "dict" and not node.args:
            return {kw.arg: conv(kw.value) for kw in node.keywords}
        if isinstance(node, ast.Dict):
            return {conv(k): conv(v) for k, v in zip(node.keys, node.values, strict=True)}
        if isinstance(node, (ast.List, ast.Tuple)):
            vals = [conv(e) for e in node.elts]
            return vals if isinstance(node, ast.List) else tuple(vals)
        return ast.literal_eval(node)

    try:
        return conv(ast.parse(text, mode="eval").body)
    except (SyntaxError, ValueError, TypeError) as exc:
        raise ValueError(f"{what}: cannot parse {text!r} (only literals and dict(...) are allowed): {exc}") from None


def split_hyperparams(hp: dict[str, Any]) -> dict[str, Any]:
    """Split a zoo entry into what the trainer needs.

    Returns
    -------
    dict
        ``n_timesteps`` (int), ``n_envs`` (int), ``normalize`` (dict of VecNormalize kwargs or None),
        ``env_kwargs`` (from the ``train.wrappers.FunnelArmTraining`` entry of ``env_wrapper``),
        ``noise_std`` (float or None, TD3's Gaussian action noise) and ``algo_kwargs`` (everything else,
        with ``policy``, a parsed ``policy_kwargs`` and ``"lin_X"`` values as :func:`linear_schedule`).
    """
    try:
        return _split(dict(hp))
    except ValueError:
        raise
    except (TypeError, AttributeError, StopIteration, OverflowError) as exc:
        raise ValueError(f"hyperparameters: malformed entry ({type(exc).__name__}: {exc})") from None


def _split(hp: dict[str, Any]) -> dict[str, Any]:
    if "policy" not in hp:
        raise ValueError("hyperparameters: 'policy' is required (e.g. 'MlpPolicy')")
    try:
        n_timesteps = int(float(hp.get("n_timesteps", 100_000)))
        n_envs = int(hp.get("n_envs", 1))
    except (TypeError, ValueError):
        raise ValueError(
            f"hyperparameters: n_timesteps and n_envs must be integers, got {hp.get('n_timesteps')!r}, "
            f"{hp.get('n_envs')!r}"
        ) from None
    if not 1 <= n_timesteps <= MAX_TIMESTEPS:
        raise ValueError(f"hyperparameters: n_timesteps must be in [1, {MAX_TIMESTEPS}], got {n_timesteps}")
    if n_envs < 1:
        raise ValueError(f"n_envs must be >= 1, got {n_envs}")
    norm = hp.get("normalize", False)
    if isinstance(norm, str):
        norm = parse_kwargs_string(norm, "normalize")
    normalize = dict(norm) if isinstance(norm, dict) else ({} if norm else None)
    env_kwargs: dict[str, Any] = {}
    wrappers = hp.get("env_wrapper") or []
    if isinstance(wrappers, (str, dict)):
        wrappers = [wrappers]
    for w in wrappers:
        name, kw = (w, {}) if isinstance(w, str) else next(iter(w.items()))
        if name != WRAPPER_PATH:
            raise ValueError(f"env_wrapper: only {WRAPPER_PATH!r} is supported by funnel-arm train, got {name!r}")
        env_kwargs.update(kw or {})
    noise_std = None
    if hp.get("noise_type") is not None:
        if hp["noise_type"] != "normal":
            raise ValueError(f"noise_type must be 'normal', got {hp['noise_type']!r}")
        noise_std = float(hp.get("noise_std", 0.1))
        if not (math.isfinite(noise_std) and noise_std >= 0):
            raise ValueError(f"hyperparameters: noise_std must be a finite number >= 0, got {noise_std!r}")
    algo_kwargs = {k: v for k, v in hp.items() if k not in _ZOO_KEYS}
    algo_kwargs["policy"] = hp["policy"]
    if isinstance(algo_kwargs.get("policy_kwargs"), str):
        algo_kwargs["policy_kwargs"] = parse_kwargs_string(algo_kwargs["policy_kwargs"])
    for key in SCHEDULE_KEYS:
        if isinstance(algo_kwargs.get(key), str):
            algo_kwargs[key] = linear_schedule(algo_kwargs[key], key)
    if isinstance(algo_kwargs.get("train_freq"), list):
        algo_kwargs["train_freq"] = tuple(algo_kwargs["train_freq"])
    return {
        "n_timesteps": n_timesteps,
        "n_envs": n_envs,
        "normalize": normalize,
        "env_kwargs": env_kwargs,
        "noise_std": noise_std,
        "algo_kwargs": algo_kwargs,
    }
