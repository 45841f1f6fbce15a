"""Evaluate a scripted policy (by name) or a saved agent (by path) on a scenario, over held-out seeds.

One loop serves both kinds: a policy is anything with stable-baselines3's
``predict(obs, state=None, episode_start=None, deterministic=True)``; the scripted policies of
:mod:`baselines` are built from the evaluation environment's task, a saved agent is wrapped in
:class:`SB3Agent` (which applies its VecNormalize observation statistics). Every episode of a batch runs
in one vector environment (one sub-environment per seed) and is summarised by
:func:`funnel_env.metrics.summarize`; :func:`funnel_env.metrics.aggregate` gives mean and spread.

Saved agents are three files with one stem: ``NAME.zip`` (the SB3 model), ``NAME.pkl`` (VecNormalize
statistics, optional) and ``NAME.json`` (algorithm, environment keyword arguments, seed, versions).
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import json
import math
import sys
import zipfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from funnel_env.clitools import StagedDir, finite_float, int_at_least
from funnel_env.env import OBS_NAMES
from funnel_env.metrics import aggregate, summarize
from train.algos import algo_class
from train.config import COMPARE_SEED_BASE, TRAIN_SEED_LIMIT, check_safety, shield_kwargs
from train.errors import CheckpointError

__all__ = [
    "TABLE_COLUMNS",
    "CheckpointError",
    "PolicySpec",
    "SB3Agent",
    "EpisodeBatch",
    "load_agent",
    "agent_label",
    "resolve_policy",
    "run_episodes",
    "table_row",
    "format_table",
    "add_arguments",
    "run",
]

TABLE_COLUMNS = (
    "policy",
    "scenario",
    "episodes",
    "rms_error",
    "max_abs_error",
    "final_abs_error",
    "violation_fraction",
    "first_violation_time",
    "success_rate",
    "max_abs_u",
    "effort",
    "min_beta_margin",
    "t_end",
    "rms_over_oracle",
    "intervention_fraction",
    "mean_correction",
)
"""The columns of every results table (``benchmark.csv``, ``evaluate``'s CSV).

The first twelve are the benchmark's metrics; ``t_end`` (mean time at which the episodes ended) follows,
so that a failed run's small errors, measured only until it terminated, are not mistaken for good
tracking; ``rms_over_oracle`` is the mean RMS error over the oracle's on the same seeds
(:mod:`train.oracle`); ``intervention_fraction`` (steps on which a residual's bound or a safety filter changed the
agent's torque) and ``mean_correction`` (mean ``|u_applied - u_agent|``, N m) are empty for policies
that act without one."""

# env keyword arguments that change the task an agent is evaluated on: never taken from the agent's
# training configuration (training-only reward shaping and early termination are dropped too)
_EVAL_ENV_KEYS = ("normalize_action", "u_max", "dt")


# -- saved agents ------------------------------------------------------------------------------------
class SB3Agent:
    """A saved stable-baselines3 model with its observation normalisation, behind ``predict``.

    Parameters
    ----------
    model : stable_baselines3.common.base_class.BaseAlgorithm
    obs_rms : RunningMeanStd or None
        VecNormalize's observation statistics (None: observations are passed unchanged).
    clip_obs, epsilon : float
        VecNormalize's clipping and epsilon.
    config : dict
        The agent's JSON metadata.
    """

    def __init__(
        self, model: Any, obs_rms: Any = None, clip_obs: float = 10.0, epsilon: float = 1e-8, config: dict | None = None
    ) -> None:
        self.model = model
        self.obs_rms = obs_rms
        self.clip_obs = clip_obs
        self.epsilon = epsilon
        self.config = dict(config or {})

    def normalize_obs(self, obs: np.ndarray) -> np.ndarray:
        """Observations as the network saw them in training (VecNormalize's formula)."""
        if self.obs_rms is None:
            return obs
        z = (obs - self.obs_rms.mean) / np.sqrt(self.obs_rms.var + self.epsilon)
        return np.clip(z, -self.clip_obs, self.clip_obs).astype(np.float32)

    def reset(self, n_envs: int = 1) -> None:
        """Nothing to forget (the networks are feed-forward); kept for the common policy interface."""

    def predict(
        self, observation: Any, state: Any = None, episode_start: Any = None, deterministic: bool = True
    ) -> tuple[np.ndarray, Any]:
        """stable-baselines3's ``predict`` on normalised observations."""
        obs = self.normalize_obs(np.asarray(observation, dtype=np.float64))
        return self.model.predict(obs, state=state, episode_start=episode_start, deterministic=deterministic)


def agent_paths(path: str | Path) -> tuple[Path, Path, Path]:
    """The ``.zip``, ``.pkl`` and ``.json`` files of a saved agent given any of them or its stem."""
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


def load_model(cls: Any, path: Path, **kwargs: Any) -> Any:
    """``cls.load(path, device="cpu", **kwargs)``, with a :class:`CheckpointError` naming ``path`` on failure."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path} not found")
    if not zipfile.is_zipfile(path):
        raise CheckpointError(f"{path}: not a stable-baselines3 model (not a zip archive)")
    try:
        return cls.load(path, device="cpu", **kwargs)
    except Exception as exc:  # SB3 raises many kinds on a damaged archive or a mismatched env
        raise CheckpointError(f"{path}: cannot load the {cls.__name__} model ({type(exc).__name__}: {exc})") from None


def load_agent(path: str | Path, env: Any = None) -> SB3Agent:
    """Load a saved agent (``NAME.zip`` with ``NAME.json`` and optionally ``NAME.pkl``).

    Parameters
    ----------
    path : str or Path
        The ``.zip`` (or the stem).
    env : gym.Env, optional
        If given, the model's observation and action spaces are checked against it.

    Raises
    ------
    CheckpointError
        Naming the file that is missing, corrupt or does not fit.
    """
    import pickle

    import torch

    torch.set_num_threads(1)
    zpath, ppath, jpath = agent_paths(path)
    for f in (zpath, jpath):
        if not f.is_file():
            raise CheckpointError(
                f"saved agent incomplete: {f} not found (an agent is NAME.zip + NAME.json [+ NAME.pkl])"
            )
    config, cls = read_description(jpath, "agent description")
    model = load_model(cls, zpath)
    obs_rms, clip_obs, eps = None, 10.0, 1e-8
    if ppath.is_file():
        try:
            with open(ppath, "rb") as fh:
                vn = pickle.load(fh)
            obs_rms, clip_obs, eps = (vn.obs_rms if vn.norm_obs else None), vn.clip_obs, vn.epsilon
        except Exception as exc:
            raise CheckpointError(f"{ppath}: not VecNormalize statistics ({type(exc).__name__}: {exc})") from None
    elif config.get("normalize") is not None:
        raise CheckpointError(f"saved agent incomplete: {ppath} not found (the agent was trained with VecNormalize)")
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
            f"{ppath}: statistics for {np.shape(obs_rms.mean)} observations, FunnelArm-v0 has {n_obs}"
        )
    if env is not None:
        for name in ("observation_space", "action_space"):
            want, got = getattr(env, name), getattr(model, name)
            if want.shape != got.shape or not np.allclose(want.low, got.low) or not np.allclose(want.high, got.high):
                raise CheckpointError(f"{zpath}: {name} {got} does not match the environment's {want}")
    return SB3Agent(model, obs_rms, clip_obs, eps, config)


# -- policies by name or path ------------------------------------------------------------------------
class RandomAgent:
    """A uniformly random agent on an action space, one generator per episode seed (``--policy random``).

    Sub-environment ``i`` draws from ``numpy.random.default_rng(seeds[i])``, so an evaluation is repeatable
    and episode ``i`` gets the same actions whatever else runs.
    """

    def __init__(self, action_space: Any, seeds: list[int]) -> None:
        self.low = np.asarray(action_space.low, dtype=float).reshape(-1)
        self.high = np.asarray(action_space.high, dtype=float).reshape(-1)
        self.rngs = [np.random.default_rng(int(s)) for s in seeds]

    def reset(self, n_envs: int = 1) -> None:
        """Nothing to reset (the generators continue)."""

    def predict(
        self, obs: Any, state: Any = None, episode_start: Any = None, deterministic: bool = True
    ) -> tuple[np.ndarray, None]:
        """One uniform draw per sub-environment (``deterministic`` is ignored: the draws are seeded)."""
        n = np.shape(obs)[0] if np.ndim(obs) == 2 else 1
        a = np.array([r.uniform(self.low, self.high) for r in self.rngs[:n]])
        return a.reshape(n, -1), None


@dataclass
class PolicySpec:
    """How to build a policy for an evaluation environment.

    Attributes
    ----------
    name : str
        Label in tables and plots.
    env_kwargs : dict
        Keyword arguments of the evaluation environment that the policy needs (``normalize_action``).
    agent : SB3Agent or None
        The loaded agent (None for a scripted policy).
    factory : callable or None
        A user policy factory (``--policy package.module:factory``): ``factory(task)`` returns an object
        with stable-baselines3's ``predict``.
    safety : dict
        ``{"residual", "residual_bound", "filter"}`` (empty for none): the policy acts through a residual
        on a scripted policy and/or a safety filter (:class:`baselines.safe_env.SafeVectorEnv`).
    random : bool
        A uniformly random agent (``--policy random``), seeded per episode.
    scripted : str or None
        The scripted policy's name in :data:`baselines.POLICIES` when it differs from ``name``.
    """

    name: str
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    agent: SB3Agent | None = None
    factory: Callable[[Any], Any] | None = None
    safety: dict[str, Any] = field(default_factory=dict)
    random: bool = False
    scripted: str | None = None

    def build(self, task: Any, action_space: Any = None, seeds: list[int] | None = None) -> Any:
        """The policy object for the environment's task (and, for ``random``, its action space and seeds)."""
        if self.random:
            return RandomAgent(action_space, seeds or [0])
        if self.agent is not None:
            return self.agent
        if self.factory is not None:
            return build_user_policy(self.factory, task, self.name)
        from baselines import make_policy

        return make_policy(self.scripted or self.name, task)


def load_factory(ref: str) -> Callable[[Any], Any]:
    """The callable named by ``package.module:factory`` (imported with the working directory on ``sys.path``).

    Parameters
    ----------
    ref : str
        ``package.module:name`` (``name`` may be dotted, e.g. ``module:Class.make``).

    Raises
    ------
    ValueError
        If ``ref`` is malformed, the module cannot be imported, or the name is missing or not callable.
    """
    import importlib
    import os

    mod_name, sep, attr = str(ref).partition(":")
    if not sep or not _dotted(mod_name) or not _dotted(attr):
        raise ValueError(f"--policy {ref!r}: a user policy is given as package.module:factory (dotted Python names)")
    cwd = os.getcwd()
    added = cwd not in sys.path and "" not in sys.path
    if added:
        sys.path.insert(0, cwd)
    try:
        module = importlib.import_module(mod_name)
    except Exception as exc:  # ImportError, or whatever the module raises at import
        raise ValueError(f"--policy {ref!r}: cannot import {mod_name!r} ({type(exc).__name__}: {exc})") from None
    finally:
        if added:
            sys.path.remove(cwd)
    obj: Any = module
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise ValueError(f"--policy {ref!r}: module {mod_name!r} has no attribute {attr!r}")
        obj = getattr(obj, part)
    if not callable(obj):
        raise ValueError(f"--policy {ref!r}: {attr!r} is not callable (it must take the TaskSpec, return a policy)")
    return obj


def _dotted(name: str) -> bool:
    return bool(name) and all(p.isidentifier() for p in name.split("."))


def build_user_policy(factory: Callable[[Any], Any], task: Any, name: str) -> Any:
    """``factory(task)``, checked to have a callable ``predict``.

    Raises
    ------
    ValueError
        If the factory raises, or its result has no ``predict`` method (naming ``name``).
    """
    try:
        policy = factory(task)
    except Exception as exc:
        raise ValueError(f"--policy {name!r}: the factory raised {type(exc).__name__}: {exc}") from None
    if not callable(getattr(policy, "predict", None)):
        raise ValueError(
            f"--policy {name!r}: the factory returned {type(policy).__name__}, which has no "
            "predict(observation, state, episode_start, deterministic) method"
        )
    return policy


def agent_label(path: str | Path) -> str:
    """Name of a saved agent in tables: its stem, or its directory's name for a run's final ``DIR/model.zip``."""
    zpath = agent_paths(path)[0]
    return zpath.parent.name if zpath.stem == "model" and zpath.parent.name else zpath.stem


def resolve_policy(name_or_path: str, label: str | None = None, flag: str = "--policy") -> PolicySpec:
    """A scripted policy by name (:data:`baselines.POLICIES`), a saved agent by path, or a user policy.

    Parameters
    ----------
    name_or_path : str
        A name of :data:`baselines.POLICIES`, the path of a saved agent (``NAME.zip`` or its stem), or
        ``package.module:factory`` (a callable taking the env's ``TaskSpec`` and returning an object with
        stable-baselines3's ``predict``; the factory is tried once on the default task here), or
        ``random`` (a uniformly random agent seeded per episode). A saved agent trained behind a
        residual or a filter (its JSON's ``safety``) is evaluated behind the same.
    label : str, optional
        The name in tables (default: the policy name, the agent's :func:`agent_label`, or the reference).
    flag : str
        The option that named it (for messages).

    Raises
    ------
    ValueError
        Naming the policy, file or module that is not valid (:class:`CheckpointError` for agent files).
    """
    from baselines import POLICIES

    if name_or_path in POLICIES:
        return PolicySpec(label or name_or_path)
    if name_or_path == "random":
        return PolicySpec(label or "random", random=True)
    from baselines.adversaries import ADVERSARIES

    if name_or_path in ADVERSARIES:  # the attackers of funnel-arm attack
        return PolicySpec(label or name_or_path, factory=ADVERSARIES[name_or_path])
    if ":" in str(name_or_path) and not Path(name_or_path).exists():
        import gymnasium as gym

        import funnel_env  # noqa: F401 - registers FunnelArm-v0

        factory = load_factory(name_or_path)
        build_user_policy(factory, gym.make("FunnelArm-v0").unwrapped.task, name_or_path)
        return PolicySpec(label or name_or_path, factory=factory)
    zpath = agent_paths(name_or_path)[0]
    if not zpath.exists() and not Path(name_or_path).exists():
        raise ValueError(
            f"{flag} must be one of {sorted(POLICIES)}, the path of a saved agent (NAME.zip) or "
            f"package.module:factory, got {name_or_path!r}"
        )
    if zpath.is_dir() or not zpath.exists():
        raise CheckpointError(f"{name_or_path}: not a saved agent (NAME.zip + NAME.json [+ NAME.pkl])")
    agent = load_agent(zpath)
    kw = {k: v for k, v in agent.config.get("env_kwargs", {}).items() if k in _EVAL_ENV_KEYS}
    return PolicySpec(label or agent_label(zpath), kw, agent, safety=dict(agent.config.get("safety") or {}))


# -- the evaluation loop -----------------------------------------------------------------------------
@dataclass
class EpisodeBatch:
    """Result of :func:`run_episodes`.

    Attributes
    ----------
    seeds : list of int
    episodes : list of dict
        Per-episode metrics (:func:`funnel_env.metrics.summarize`).
    obs : ndarray, shape (n_episodes, n_steps + 1, 17) or None
        Observations from the reset on (recorded with ``record=True``; rows after an episode ended are NaN).
    u : ndarray, shape (n_episodes, n_steps) or None
        Applied torque over each step.
    dt, horizon : float
    shield : dict of ndarray or None
        Behind a residual or filter, with ``record=True``: ``u_agent`` (the torque the agent asked for) and
        ``intervened`` (1 where the shield changed it) over each step, shape (n_episodes, n_steps).
    """

    seeds: list[int]
    episodes: list[dict[str, Any]]
    obs: np.ndarray | None
    u: np.ndarray | None
    dt: float
    horizon: float
    shield: dict[str, np.ndarray] | None = None

    def summary(self) -> dict[str, Any]:
        """:func:`funnel_env.metrics.aggregate` over the episodes."""
        return aggregate(self.episodes)


def make_eval_env(scenario: str, n: int, **env_kwargs: Any) -> Any:
    """``n`` FunnelArm-v0 environments stepped together (a Gymnasium vector env).

    Uses the package's native batched vector env when it can be built, else ``SyncVectorEnv``.
    """
    import gymnasium as gym

    import funnel_env  # noqa: F401 - registers FunnelArm-v0

    kw = {"scenario": scenario, **env_kwargs}
    try:
        from funnel_env.vector import FunnelArmVectorEnv

        return FunnelArmVectorEnv(num_envs=n, **kw)
    except (ImportError, TypeError):
        return gym.vector.SyncVectorEnv([lambda: gym.make("FunnelArm-v0", **kw) for _ in range(n)])


def _task_of(venv: Any) -> Any:
    task = getattr(venv, "task", None) or getattr(getattr(venv, "unwrapped", None), "task", None)
    if task is None:
        task = venv.envs[0].unwrapped.task
    return task


def run_episodes(
    spec: PolicySpec,
    scenario: str,
    seeds: list[int],
    horizon: float | None = None,
    dt: float = 0.01,
    record: bool = False,
    deterministic: bool = True,
) -> EpisodeBatch:
    """Run one episode per seed (all at once in a vector env) and summarise each.

    Parameters
    ----------
    spec : PolicySpec
        From :func:`resolve_policy` (or built directly).
    scenario : str
        A scenario name (:data:`funnel_env.scenarios.SCENARIOS`).
    seeds : list of int
        One episode per seed (``reset(seed=...)``).
    horizon : float, optional
        Override of the scenario's horizon (for short test runs).
    dt : float
        Control period (the same for every policy of a comparison).
    record : bool
        Keep the observations and torques for plots.
    deterministic : bool
        Passed to ``predict``.
    """
    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ValueError("seeds must contain at least one seed")
    n = len(seeds)
    env_kwargs = {"dt": dt, **spec.env_kwargs}
    if horizon is not None:
        env_kwargs["horizon"] = horizon
    venv = make_eval_env(scenario, n, **env_kwargs)
    shielded = bool(spec.safety)
    if shielded:
        from baselines.safe_env import SafeVectorEnv

        venv = SafeVectorEnv(venv, **shield_kwargs(spec.safety))
    try:
        task = _task_of(venv)
        policy = spec.build(task, getattr(venv, "single_action_space", None), seeds)
        if hasattr(policy, "reset"):
            policy.reset(n)
        obs, _ = venv.reset(seed=seeds)
        n_steps = round(task.horizon / task.dt)
        keys = ("t", "error", "funnel_ratio", "beta_margin", "u") + (("intervened", "u_agent") if shielded else ())
        rec = {k: np.full((n, n_steps), np.nan) for k in keys}
        obs_log = np.full((n, n_steps + 1, obs.shape[1]), np.nan) if record else None
        if record:
            obs_log[:, 0] = obs
        alive = np.ones(n, dtype=bool)
        length = np.zeros(n, dtype=int)
        start = np.ones(n, dtype=bool)
        for k in range(n_steps):
            action = _actions(spec, _predict(spec, policy, obs, start, deterministic), n, k)
            start[:] = False
            obs, _, term, trunc, info = venv.step(action)
            idx = np.flatnonzero(alive)
            for key in rec:
                rec[key][idx, k] = np.asarray(info[key], dtype=float)[idx]
            if record:
                obs_log[idx, k + 1] = obs[idx]
            length[idx] += 1
            alive &= ~(np.asarray(term) | np.asarray(trunc))
            if not alive.any():
                break
    finally:
        venv.close()
    episodes = []
    for i in range(n):
        m = length[i]
        ep = summarize(
            *(rec[key][i, :m] for key in ("t", "error", "funnel_ratio", "beta_margin", "u")), task.dt, task.horizon
        )
        if shielded:  # the steps on which the shield changed the agent's torque, and by how much
            ep["intervention_fraction"] = float(np.mean(rec["intervened"][i, :m])) if m else 0.0
            ep["mean_correction"] = float(np.mean(np.abs(rec["u"][i, :m] - rec["u_agent"][i, :m]))) if m else 0.0
        episodes.append(ep)
    extra = {k: rec[k] for k in ("u_agent", "intervened")} if record and shielded else None
    return EpisodeBatch(seeds, episodes, obs_log, rec["u"] if record else None, task.dt, task.horizon, extra)


def _who(spec: PolicySpec) -> str:
    """How messages name a policy: ``--policy NAME`` for a user policy, else ``policy NAME``."""
    return f"--policy {spec.name!r}" if spec.factory is not None else f"policy {spec.name}"


def _predict(spec: PolicySpec, policy: Any, obs: np.ndarray, start: np.ndarray, deterministic: bool) -> Any:
    """``policy.predict``; a user policy's exception becomes one line naming ``--policy`` (``--debug``: traceback)."""
    if spec.factory is None:
        return policy.predict(obs, episode_start=start, deterministic=deterministic)
    try:
        return policy.predict(obs, episode_start=start, deterministic=deterministic)
    except Exception as exc:
        raise ValueError(
            f"--policy {spec.name!r}: predict raised {type(exc).__name__}: {exc} (funnel-arm --debug ... shows the "
            "traceback)"
        ) from exc


def _actions(spec: PolicySpec, result: Any, n: int, step: int = 0) -> np.ndarray:
    """The ``(n, 1)`` float actions of a ``predict`` result ``(actions, state)``, or a ValueError naming the policy."""
    who = _who(spec)
    if not (isinstance(result, tuple) and len(result) == 2):
        raise ValueError(f"{who}: predict must return (actions, state), got {type(result).__name__}")
    if np.iscomplexobj(result[0]):
        raise ValueError(f"{who}: predict returned complex actions at step {step}; actions are real torques")
    try:
        a = np.asarray(result[0], dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{who}: predict returned actions that are not numbers ({exc})") from None
    if a.size != n:
        raise ValueError(f"{who}: predict returned actions of shape {a.shape} for {n} observations")
    if not np.isfinite(a).all():
        bad = np.flatnonzero(~np.isfinite(a.reshape(-1))).tolist()
        raise ValueError(f"{who}: predict returned non-finite actions at step {step} (episodes {bad[:5]})")
    return a.reshape(n, 1)


# -- tables ------------------------------------------------------------------------------------------
def table_row(policy: str, scenario: str, summary: dict[str, Any]) -> dict[str, Any]:
    """One row of :data:`TABLE_COLUMNS` from an :func:`~funnel_env.metrics.aggregate` summary."""
    row = {"policy": policy, "scenario": scenario}
    for c in TABLE_COLUMNS[2:]:
        row[c] = summary.get(c)
    return row


def _fmt(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        return f"{v:.4g}"
    return str(v)


def format_table(rows: list[dict[str, Any]], markdown: bool = False) -> str:
    """The rows as an aligned text table or a Markdown table."""
    cells = [[_fmt(r[c]) for c in TABLE_COLUMNS] for r in rows]
    if markdown:
        lines = ["| " + " | ".join(TABLE_COLUMNS) + " |", "|" + "|".join("---" for _ in TABLE_COLUMNS) + "|"]
        lines += ["| " + " | ".join(c) + " |" for c in cells]
        return "\n".join(lines)
    widths = [max(len(h), *(len(c[i]) for c in cells)) for i, h in enumerate(TABLE_COLUMNS)]
    lines = ["  ".join(h.ljust(w) for h, w in zip(TABLE_COLUMNS, widths, strict=True))]
    lines += ["  ".join(x.ljust(w) for x, w in zip(c, widths, strict=True)) for c in cells]
    return "\n".join(lines)


def write_csv(path: Path, rows: list[dict[str, Any]], columns: tuple[str, ...] = TABLE_COLUMNS) -> None:
    """Write rows with exactly ``columns`` (None as an empty cell)."""
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(columns), extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if r.get(k) is None else r[k]) for k in columns})


# -- CLI ---------------------------------------------------------------------------------------------
EVALUATE_OUTPUTS = ("evaluation.csv", "episodes.csv", "evaluation.json", "oracle")
"""The files ``funnel-arm evaluate --out DIR`` writes."""


def check_scenario(scenario: str, flag: str = "--scenario") -> None:
    """ValueError naming ``flag`` unless ``scenario`` is a scenario name."""
    from funnel_env.scenarios import get_scenario

    try:
        get_scenario(scenario)
    except ValueError as exc:
        raise ValueError(f"{flag}: {exc}") from None


def check_eval_task(scenario: str, dt: float, horizon: float | None, env_kwargs: dict[str, Any] | None = None) -> None:
    """Build the evaluation environment once, so that a bad ``--dt``/``--horizon`` fails before any work.

    Raises
    ------
    ValueError
        Naming ``--dt`` and ``--horizon`` and what the environment requires.
    """
    import gymnasium as gym

    import funnel_env  # noqa: F401 - registers FunnelArm-v0

    kw = {"scenario": scenario, "dt": dt, **(env_kwargs or {})}
    if horizon is not None:
        kw["horizon"] = horizon
    try:
        gym.make("FunnelArm-v0", **kw).close()
    except (TypeError, ValueError) as exc:
        given = f"--dt {dt:g}" + (f", --horizon {horizon:g}" if horizon is not None else " (scenario's horizon)")
        raise ValueError(f"{given}: {exc}") from None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``funnel-arm evaluate``."""
    parser.add_argument(
        "--policy",
        required=True,
        help="a scripted policy name (funnel-lin, ...), a saved agent .zip, package.module:factory "
        "(a callable taking the env's TaskSpec and returning an object with SB3's predict), or random",
    )
    parser.add_argument("--scenario", default="paper", help="paper, long, random or mismatch (default paper)")
    parser.add_argument(
        "--episodes", type=int_at_least(1), default=1, help="number of episodes (seeds SEED, SEED+1, ...)"
    )
    parser.add_argument(
        "--seed",
        type=int_at_least(0),
        default=COMPARE_SEED_BASE,
        help=f"first seed (default {COMPARE_SEED_BASE}, held out)",
    )
    parser.add_argument("--dt", type=finite_float(0.0), default=0.01, help="control period in s (default 0.01)")
    parser.add_argument(
        "--horizon", type=finite_float(0.0), default=None, help="override the scenario's horizon (s, a multiple of dt)"
    )
    parser.add_argument("--out", default=None, help="directory for evaluation.csv, evaluation.json and episodes.csv")
    parser.add_argument("--no-oracle", action="store_true", help="skip the oracle row and rms_over_oracle")
    parser.add_argument(
        "--solve-oracle", action="store_true", help="solve the oracle for seeds the shipped results lack (CasADi)"
    )
    add_shield_arguments(parser)


def add_shield_arguments(parser: argparse.ArgumentParser) -> None:
    """``--filter``, ``--residual`` and ``--residual-bound``: put the policies behind a shield."""
    parser.add_argument(
        "--filter", default=None, choices=tuple(_filter_names()), help="evaluate behind this safety filter"
    )
    parser.add_argument(
        "--residual", default=None, metavar="POLICY", help="the policy's actions are residuals on this scripted policy"
    )
    parser.add_argument(
        "--residual-bound", type=finite_float(0.0), default=None, metavar="R", help="residual bound, N m (default 2)"
    )


def safety_from_args(args: argparse.Namespace) -> dict[str, Any]:
    """The shield of ``--filter`` / ``--residual`` / ``--residual-bound`` (``{}`` for none), checked."""
    try:
        return check_safety(args.residual, args.residual_bound, args.filter)
    except ValueError as exc:
        raise ValueError(f"--{str(exc).split(' ', 1)[0].replace('_', '-')}: {exc}") from None


def shielded(spec: PolicySpec, safety: dict[str, Any]) -> PolicySpec:
    """``spec`` behind the shield ``safety`` (unchanged for ``{}``), labelled ``NAME+res(BASE)+FILTER``.

    A saved agent that already acts through a shield (its JSON's ``safety``) cannot get another one.
    """
    if not safety:
        return spec
    if spec.safety:
        raise ValueError(f"--filter/--residual: {spec.name} already acts through {spec.safety}")
    tag = "+".join(x for x in (safety.get("residual") and f"res({safety['residual']})", safety.get("filter")) if x)
    scripted = spec.scripted or (spec.name if spec.agent is None and spec.factory is None and not spec.random else None)
    return PolicySpec(
        f"{spec.name}+{tag}", spec.env_kwargs, spec.agent, spec.factory, dict(safety), spec.random, scripted
    )


def _json_safe(value: Any) -> Any:
    """``value`` with every non-finite float as None (JSON ``null``): standard JSON has no NaN or Infinity."""
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    return value


def _oracle_row(row: dict[str, Any], batch: EpisodeBatch, args: argparse.Namespace, out: Path | None) -> list[dict]:
    """The oracle's row on the same seeds (:mod:`train.oracle`), and ``row``'s ``rms_over_oracle`` set."""
    import tempfile

    from train.oracle import oracle_episodes, oracle_summary_episodes, rms_over_oracle

    with tempfile.TemporaryDirectory() as tmp:
        cache = out / "oracle" if out is not None else Path(tmp)
        orc = oracle_episodes(args.scenario, batch.seeds, args.dt, args.horizon, cache, args.solve_oracle)
    rms = {s: e["rms_error"] for s, e in zip(batch.seeds, batch.episodes, strict=True)}
    row["rms_over_oracle"] = rms_over_oracle(rms, orc)
    if not orc:
        return []
    return [{**table_row("oracle", args.scenario, aggregate(oracle_summary_episodes(orc))), "rms_over_oracle": 1.0}]


def run(args: argparse.Namespace) -> int:
    """``funnel-arm evaluate``: print a table, write CSV/JSON (into ``--out``, replaced only when complete)."""
    check_scenario(args.scenario)
    spec = shielded(resolve_policy(args.policy), safety_from_args(args))
    check_eval_task(args.scenario, args.dt, args.horizon, spec.env_kwargs)
    stage = StagedDir(args.out, outputs=EVALUATE_OUTPUTS, command="funnel-arm evaluate") if args.out else None
    with stage or contextlib.nullcontext():
        seeds = list(range(args.seed, args.seed + args.episodes))
        if args.seed < TRAIN_SEED_LIMIT and spec.agent is not None:
            print(f"note: seeds below {TRAIN_SEED_LIMIT} are in the training range", file=sys.stderr)
        batch = run_episodes(spec, args.scenario, seeds, horizon=args.horizon, dt=args.dt)
        summary = batch.summary()
        row = table_row(spec.name, args.scenario, summary)
        rows = [row] + ([] if args.no_oracle else _oracle_row(row, batch, args, stage.path if stage else None))
        print(format_table(rows))
        if stage is not None:
            tmp = stage.path
            write_csv(tmp / "evaluation.csv", rows)
            per_ep = [{"seed": s, **ep} for s, ep in zip(batch.seeds, batch.episodes, strict=True)]
            write_csv(tmp / "episodes.csv", per_ep, tuple(per_ep[0]))
            doc = {"policy": args.policy, "scenario": args.scenario, "dt": args.dt, "seeds": seeds, "summary": summary}
            (tmp / "evaluation.json").write_text(json.dumps(_json_safe(doc), indent=2, allow_nan=False))
    if stage is not None:
        out = stage.out
        print(f"wrote {out / 'evaluation.csv'}, {out / 'episodes.csv'}, {out / 'evaluation.json'}")
    return 0


def _filter_names() -> list[str]:
    """The safety filters' names (:data:`baselines.safety.FILTERS`)."""
    from baselines.safety import FILTERS

    return list(FILTERS)
