"""Run any policy on the benchmark: the one policy resolver and the batched episode loop.

A policy is anything with stable-baselines3's ``predict(obs, state=None, episode_start=None,
deterministic=True)``: a scripted policy of :mod:`baselines` (built from the evaluation environment's task),
a saved agent (:class:`~runner.inference.SB3Agent`), a network (:mod:`runner.netpolicy`, e.g. ``mpc-net``), a user
factory ``package.module:factory`` or ``random``.
:func:`resolve_policy` turns a name or a path into a :class:`PolicySpec`; :func:`run_episodes` runs a
batch of seeds in one vector environment (one sub-environment per seed), each episode summarised by
:func:`funnel_env.metrics.summarize`, with the policy's CPU time per control step
(:data:`funnel_env.metrics.TIMING_COLUMNS`).
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from funnel_env.errors import PARAM, ParamError
from funnel_env.metrics import aggregate, cpu_stats, summarize
from runner.agents import (
    AGENTS_DIR,
    LEARNED_ATTACKER,
    LEARNED_ATTACKER_NAME,
    agent_label,
    agent_paths,
    load_agent,
    shipped_agents,
)
from runner.errors import CheckpointError, UserPolicyError
from runner.inference import SB3Agent
from runner.netpolicy import load_net_policy, net_path, shipped_nets
from runner.seeds import MAX_EPISODES

if TYPE_CHECKING:
    from baselines.safety.spec import SafetySpec

# env keyword arguments that change the task an agent is evaluated on: never taken from the agent's
# training configuration (training-only reward shaping and early termination are dropped too)
_EVAL_ENV_KEYS = ("normalize_action", "u_max", "dt")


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


def _safety_spec() -> type[SafetySpec]:
    from baselines.safety.spec import SafetySpec

    return SafetySpec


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
    safety : SafetySpec
        The policy acts through a residual on a scripted policy and/or a safety filter
        (:class:`baselines.safety.SafeVectorEnv`); ``SafetySpec()``: none.
    random : bool
        A uniformly random agent (``--policy random``), seeded per episode.
    scripted : str or None
        The scripted policy's name in :data:`baselines.POLICIES` when it differs from ``name``.
    """

    name: str
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    agent: SB3Agent | None = None
    factory: Callable[[Any], Any] | None = None
    safety: SafetySpec = field(default_factory=lambda: _safety_spec()())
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
    ParamError
        Naming ``factory`` (a user policy), if ``ref`` is malformed, the module cannot be imported, or the name
        is missing or not callable.
    """
    import importlib
    import os

    mod_name, sep, attr = str(ref).partition(":")
    if not sep or not _dotted(mod_name) or not _dotted(attr):
        raise ParamError(
            "factory", f"{{param}} {ref!r}: a user policy is given as package.module:factory (dotted Python names)"
        )
    cwd = os.getcwd()
    added = cwd not in sys.path and "" not in sys.path
    if added:
        sys.path.insert(0, cwd)
    try:
        module = importlib.import_module(mod_name)
    except Exception as exc:  # ImportError, or whatever the module raises at import
        raise ParamError(
            "factory", f"{{param}} {ref!r}: cannot import {mod_name!r} ({type(exc).__name__}: {exc})"
        ) from None
    finally:
        if added:
            sys.path.remove(cwd)
    obj: Any = module
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise ParamError("factory", f"{{param}} {ref!r}: module {mod_name!r} has no attribute {attr!r}")
        obj = getattr(obj, part)
    if not callable(obj):
        raise ParamError(
            "factory", f"{{param}} {ref!r}: {attr!r} is not callable (it must take the TaskSpec, return a policy)"
        )
    return obj


def _dotted(name: str) -> bool:
    return bool(name) and all(p.isidentifier() for p in name.split("."))


def build_user_policy(factory: Callable[[Any], Any], task: Any, name: str) -> Any:
    """``factory(task)``, checked to have a callable ``predict``.

    Raises
    ------
    ParamError
        Naming ``factory`` and ``name``, if the factory raises, or its result has no ``predict`` method.
    """
    try:
        policy = factory(task)
    except Exception as exc:
        raise ParamError("factory", f"{{param}} {name!r}: the factory raised {type(exc).__name__}: {exc}") from None
    if not callable(getattr(policy, "predict", None)):
        raise ParamError(
            "factory",
            f"{{param}} {name!r}: the factory returned {type(policy).__name__}, which has no "
            "predict(observation, state, episode_start, deterministic) method",
        )
    return policy


def policy_reference(name: str) -> tuple[str, str]:
    """``(label, reference)`` of a policy given by name: a scripted policy's name, a shipped agent's name
    (:data:`~runner.agents.AGENTS_DIR`) or a saved agent's path; the reference is what :func:`resolve_policy`
    takes (a name, or an agent's absolute path, so that worker processes find it).

    Raises
    ------
    ParamError
        Naming ``policy`` and what is known, for anything else.
    """
    from baselines import POLICIES

    if name in POLICIES or name in shipped_nets(AGENTS_DIR):
        return name, name
    net = net_path(name)
    if net is not None:
        return net.name, str(net.resolve())
    shipped = AGENTS_DIR / f"{name}.zip"
    if shipped.is_file():
        return name, str(shipped)
    zpath = agent_paths(name)[0]
    if zpath.is_file():
        return agent_label(zpath), str(zpath.resolve())
    known = list(POLICIES) + list(shipped_nets(AGENTS_DIR)) + [p.stem for p in sorted(AGENTS_DIR.glob("*.zip"))]
    raise ParamError(
        "policy", f"{{param}}: unknown policy {name!r} (one of {known} or the path of a saved agent NAME.zip)"
    )


def _is_bare(name: str) -> bool:
    """A name without a folder or a suffix (``sac``), as the shipped agents are named."""
    p = Path(str(name))
    return p.name == str(name) and not p.suffix and str(name) not in ("", ".", "..")


def resolve_policy(name_or_path: str, label: str | None = None) -> PolicySpec:
    """A scripted policy by name (:data:`baselines.POLICIES`), a saved agent by path, or a user policy.

    Parameters
    ----------
    name_or_path : str
        A name of :data:`baselines.POLICIES`, a shipped agent's name (``sac``, :data:`~runner.agents.AGENTS_DIR`),
        a shipped network (``mpc-net``, :func:`runner.netpolicy.shipped_nets`) or a network's path (``NAME.json``
        beside ``NAME.npz``), the path of a saved agent (``NAME.zip`` or its stem), or
        ``package.module:factory`` (a callable taking the env's ``TaskSpec`` and returning an object with
        stable-baselines3's ``predict``; the factory is tried once on the default task here), or
        ``random`` (a uniformly random agent seeded per episode), an attacker of
        :data:`baselines.adversaries.ADVERSARIES` or ``adv-learned`` (the shipped learned attacker). A saved
        agent trained behind a residual or a filter (its JSON's ``safety``) is evaluated behind the same.
    label : str, optional
        The name in tables (default: the policy name, the agent's :func:`agent_label`, or the reference).

    Raises
    ------
    ParamError
        Naming ``policy`` for a name that is none of these, ``factory`` for a user policy that cannot be
        imported or built.
    CheckpointError
        Naming the agent's file that is not valid.
    """
    from baselines import POLICIES

    if name_or_path in POLICIES:
        return PolicySpec(label or name_or_path)
    if name_or_path == "random":
        return PolicySpec(label or "random", random=True)
    from baselines.adversaries import ADVERSARIES

    if name_or_path in ADVERSARIES:  # the attackers of funnel-arm attack
        return PolicySpec(label or name_or_path, factory=ADVERSARIES[name_or_path])
    net = shipped_nets(AGENTS_DIR).get(name_or_path) or net_path(name_or_path)
    if net is not None:  # a network (runner.netpolicy): NAME.json + NAME.npz
        load_net_policy(net, None)  # fails here, naming the file, if it cannot be loaded
        name = name_or_path if name_or_path in shipped_nets(AGENTS_DIR) else net.name
        return PolicySpec(label or name, factory=partial(load_net_policy, str(net)))
    if name_or_path == LEARNED_ATTACKER_NAME:  # the shipped learned attacker, a saved agent
        name_or_path = str(LEARNED_ATTACKER)
    elif _is_bare(name_or_path) and (AGENTS_DIR / f"{name_or_path}.zip").is_file():  # a shipped agent by name
        label = label or str(name_or_path)
        name_or_path = str(AGENTS_DIR / f"{name_or_path}.zip")
    if ":" in str(name_or_path) and not Path(name_or_path).exists():
        import gymnasium as gym

        import funnel_env  # noqa: F401 - registers FunnelArm-v0

        factory = load_factory(name_or_path)
        build_user_policy(factory, gym.make("FunnelArm-v0").unwrapped.task, name_or_path)  # type: ignore[attr-defined]
        return PolicySpec(label or name_or_path, factory=factory)
    zpath = agent_paths(name_or_path)[0]
    if not zpath.exists() and not Path(name_or_path).exists():
        names = sorted(POLICIES) + sorted(shipped_nets(AGENTS_DIR)) + ["random"] + sorted(ADVERSARIES)
        names += [LEARNED_ATTACKER_NAME]
        agents = [p.stem for p in shipped_agents()]
        raise ParamError(
            "policy",
            f"{{param}} must be one of {names}, a shipped agent ({agents}), the path of a saved agent (NAME.zip) or "
            f"package.module:factory, got {name_or_path!r}",
        )
    if zpath.is_dir() or not zpath.exists():
        raise CheckpointError(f"{name_or_path}: not a saved agent (NAME.zip + NAME.json)")
    agent = load_agent(zpath)
    kw = {k: v for k, v in agent.config.get("env_kwargs", {}).items() if k in _EVAL_ENV_KEYS}
    try:
        safety = _safety_spec().from_dict(agent.config.get("safety"))
    except ValueError as exc:
        raise CheckpointError(f"{zpath.with_suffix('.json')}: {exc}") from None
    return PolicySpec(label or agent_label(zpath), kw, agent, safety=safety)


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
    cpu_us : ndarray or None
        The policy's CPU time per control step and environment (µs), one entry per step of every episode:
        the :data:`~funnel_env.metrics.TIMING_COLUMNS` of :meth:`summary`.
    """

    seeds: list[int]
    episodes: list[dict[str, Any]]
    obs: np.ndarray | None
    u: np.ndarray | None
    dt: float
    horizon: float
    shield: dict[str, np.ndarray] | None = None
    cpu_us: np.ndarray | None = None

    def summary(self) -> dict[str, Any]:
        """:func:`funnel_env.metrics.aggregate` over the episodes (timings over every step of them)."""
        return aggregate(self.episodes, self.cpu_us)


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
        One episode per seed (``reset(seed=...)``), at most :data:`~runner.seeds.MAX_EPISODES`.
    horizon : float, optional
        Override of the scenario's horizon (for short test runs).
    dt : float
        Control period (the same for every policy of a comparison).
    record : bool
        Keep the observations and torques for plots.
    deterministic : bool
        Passed to ``predict``.

    Notes
    -----
    Each episode's ``cpu_us_median`` and ``cpu_us_p99`` (:data:`~funnel_env.metrics.TIMING_COLUMNS`) are over
    its control steps: the CPU time (``time.process_time``, every thread of the process) of the policy's
    ``predict`` for the whole batch, plus that of the residual's base policy and the safety filter behind which
    it acts, divided by the batch size (the number of seeds).
    """
    if len(seeds) > MAX_EPISODES:
        raise ValueError(f"seeds: at most {MAX_EPISODES} episodes per evaluation, got {len(seeds)}")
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
        from baselines.safety.wrappers import SafeVectorEnv

        venv = SafeVectorEnv(venv, spec.safety)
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
        if obs_log is not None:
            obs_log[:, 0] = obs
        alive = np.ones(n, dtype=bool)
        length = np.zeros(n, dtype=int)
        start = np.ones(n, dtype=bool)
        cpu_ns = np.zeros(n_steps)  # the policy's CPU time of each step, for the whole batch
        for k in range(n_steps):
            dead = ~alive & ~np.isfinite(obs).all(axis=1)
            if dead.any():  # an episode that ended in a non-finite state: its action is not used, its obs is
                obs = np.where(dead[:, None], 0.0, obs)  # no input for a policy that checks its observations
            c0 = time.process_time_ns()
            result = _predict(spec, policy, obs, start, deterministic)
            cpu_ns[k] = time.process_time_ns() - c0
            action = _actions(spec, result, n, k)
            start[:] = False
            obs, _, term, trunc, info = venv.step(action)
            cpu_ns[k] += getattr(venv, "shield_cpu_ns", 0)  # the residual's base policy and the filter
            idx = np.flatnonzero(alive)
            for key in rec:
                rec[key][idx, k] = np.asarray(info[key], dtype=float)[idx]
            if obs_log is not None:
                obs_log[idx, k + 1] = obs[idx]
            length[idx] += 1
            alive &= ~(np.asarray(term) | np.asarray(trunc))
            if not alive.any():
                break
    finally:
        venv.close()
    episodes = []
    cpu_us = cpu_ns / (1000.0 * n)  # per environment
    for i in range(n):
        m = length[i]
        t, error, ratio, beta, u = (rec[key][i, :m] for key in ("t", "error", "funnel_ratio", "beta_margin", "u"))
        ep = summarize(t, error, ratio, beta, u, task.dt, task.horizon)
        ep.update(cpu_stats(cpu_us[:m]))  # an episode runs from the first step on
        if shielded:  # the steps on which the shield changed the agent's torque, and by how much
            ep["intervention_fraction"] = float(np.mean(rec["intervened"][i, :m])) if m else 0.0
            ep["mean_correction"] = float(np.mean(np.abs(rec["u"][i, :m] - rec["u_agent"][i, :m]))) if m else 0.0
        episodes.append(ep)
    extra = {k: rec[k] for k in ("u_agent", "intervened")} if record and shielded else None
    steps = np.concatenate([cpu_us[: length[i]] for i in range(n)])
    return EpisodeBatch(seeds, episodes, obs_log, rec["u"] if record else None, task.dt, task.horizon, extra, steps)


def _who(spec: PolicySpec) -> str:
    """How messages name a policy: ``{param} 'NAME'`` for a user policy (a :class:`ParamError` of ``factory``), else
    ``policy NAME``."""
    return f"{PARAM} {spec.name!r}" if spec.factory is not None else f"policy {spec.name}"


def _refused(spec: PolicySpec, message: str) -> ValueError:
    """The error of a policy's bad ``predict`` result: a :class:`ParamError` of ``factory`` for a user policy."""
    return ParamError("factory", message) if spec.factory is not None else ValueError(message)


def _predict(spec: PolicySpec, policy: Any, obs: np.ndarray, start: np.ndarray, deterministic: bool) -> Any:
    """``policy.predict``; a user policy's exception becomes a :class:`UserPolicyError` naming it (the cause kept)."""
    if spec.factory is None:
        return policy.predict(obs, episode_start=start, deterministic=deterministic)
    try:
        return policy.predict(obs, episode_start=start, deterministic=deterministic)
    except Exception as exc:
        raise UserPolicyError("factory", f"{_who(spec)}: predict raised {type(exc).__name__}: {exc}") from exc


def _actions(spec: PolicySpec, result: Any, n: int, step: int = 0) -> np.ndarray:
    """The ``(n, 1)`` float actions of a ``predict`` result ``(actions, state)``, or a ValueError naming the policy."""
    who = _who(spec)
    if not (isinstance(result, tuple) and len(result) == 2):
        raise _refused(spec, f"{who}: predict must return (actions, state), got {type(result).__name__}")
    if np.iscomplexobj(result[0]):
        raise _refused(spec, f"{who}: predict returned complex actions at step {step}; actions are real torques")
    try:
        a = np.asarray(result[0], dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise _refused(spec, f"{who}: predict returned actions that are not numbers ({exc})") from None
    if a.size != n:
        raise _refused(spec, f"{who}: predict returned actions of shape {a.shape} for {n} observations")
    if not np.isfinite(a).all():
        bad = np.flatnonzero(~np.isfinite(a.reshape(-1))).tolist()
        raise _refused(spec, f"{who}: predict returned non-finite actions at step {step} (episodes {bad[:5]})")
    return a.reshape(n, 1)
