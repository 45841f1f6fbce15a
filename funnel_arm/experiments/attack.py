"""Attack a safety filter: run the adversary zoo behind it on every scenario, count who gets out.

``funnel-arm attack --filter robust --out DIR`` runs each adversary of :data:`baselines.adversaries.ADVERSARIES`
(and the learned attacker ``adv-learned``, a PPO agent trained behind the robust filter to leave the funnel or
B, :func:`train_attacker`, if stable-baselines3 is installed) behind the filter, one episode per held-out
seed: ``paper`` and ``long`` (seed 5000000, deterministic), ``random`` and ``mismatch`` (seeds
``5000000 + i``, disjoint from the training seeds and from ``compare``'s 2000000 + i; ``--seed-base`` moves
them, and ``--plant-grid K`` runs ``mismatch`` on the K**3 plants of a grid over its published box instead).
An attacker may also be a scripted policy (``funnel-lin``) or the user's own, ``package.module:factory``
(:class:`UserAttacker`). It writes

``attack.csv``
    adversary, scenario, episodes, success_rate (no exit from the output funnel or B), funnel_exit_episodes
    (``|funnel_ratio| >= 1`` at some step), beta_exit_episodes (``cos(beta) - 2/3 <= 0`` at some step),
    intervention_fraction (steps on which the filter replaced the torque, over all episodes' steps),
    backup_steps (behind ``robust``: per backup, the steps whose applied torque it certified, summed over the
    episodes, e.g. ``funnel-lin:410 funnel-lin-tight:190``; empty for other filters).
``episodes.csv``
    One row per episode (the counts of ``attack.csv`` are sums over it): adversary, scenario, seed, plant_m,
    plant_c, plant_d (the episode's plant over the nominal one), success, funnel_exit, beta_exit,
    first_exit_time (s, empty if none), steps, intervened_steps, unverified_steps, backup_steps.

``--filter none`` runs the adversaries without a filter (each of them leaves the funnel on ``paper``).
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from funnel_env.errors import ParamError
from funnel_env.numerics import NUMERICS_FILE
from runner.agents import AGENTS_DIR, LEARNED_ATTACKER, LEARNED_ATTACKER_NAME
from runner.netpolicy import load_net_policy, shipped_nets
from runner.seeds import check_episodes

__all__ = [
    "ATTACK_SEED_BASE",
    "AttackConfig",
    "ATTACK_COLUMNS",
    "EPISODE_COLUMNS",
    "LEARNED_ATTACKER",
    "LEARNED_ATTACKER_NAME",
    "attack_batch",
    "attack",
    "summarize",
    "attack_reward",
    "exits_of_step",
    "plant_factors_of",
    "train_attacker",
    "scenario_seeds",
    "plant_grid",
    "UserAttacker",
    "is_user_adversary",
    "load_attacker",
]

ATTACK_SEED_BASE = 5_000_000
"""First held-out seed of the attacks."""
ATTACK_COLUMNS = (
    "filter",
    "adversary",
    "scenario",
    "episodes",
    "success_rate",
    "funnel_exit_episodes",
    "beta_exit_episodes",
    "intervention_fraction",
    "backup_steps",
)
EPISODE_COLUMNS = (
    "filter",
    "adversary",
    "scenario",
    "seed",
    "plant_m",
    "plant_c",
    "plant_d",
    "success",
    "funnel_exit",
    "beta_exit",
    "first_exit_time",
    "steps",
    "intervened_steps",
    "unverified_steps",
    "backup_steps",
)
ATTACK_OUTPUTS = ("attack.csv", "episodes.csv", "adv-learned.zip", "adv-learned.json", NUMERICS_FILE)
SCENARIO_ORDER = ("paper", "long", "random", "mismatch")


class UserAttacker:
    """A user's attacker ``package.module:factory`` (:func:`runner.rollout.load_factory`): ``predict`` -> torques.

    ``factory(task)`` returns an object with stable-baselines3's ``predict(obs, state, episode_start,
    deterministic)``, called with the batch of observations (N, 17); its actions are torques in N m (the
    attack's environments do not normalise actions), clipped to u_max by the environment.
    """

    def __init__(self, ref: str, task: Any) -> None:
        from runner.rollout import build_user_policy, load_factory

        self.name = ref
        try:
            self.policy = build_user_policy(load_factory(ref), task, ref)
        except ParamError as exc:  # the factory is one of attack's adversaries
            raise exc.renamed("adversaries") from None
        self._start: np.ndarray | None = None

    def act(self, obs: np.ndarray) -> np.ndarray:
        """Torques (N, 1) in N m; ValueError naming the attacker for a result of the wrong shape or not finite."""
        obs = np.asarray(obs)
        n = obs.shape[0]
        start = np.ones(n, bool) if self._start is None else np.zeros(n, bool)
        self._start = start
        try:
            result = self.policy.predict(obs, episode_start=start, deterministic=True)
        except Exception as exc:
            raise ParamError(
                "adversaries", f"{{param}} {self.name!r}: predict raised {type(exc).__name__}: {exc}"
            ) from exc
        a = np.asarray(result[0] if isinstance(result, tuple) else result, dtype=float)
        if a.size != n or not np.isfinite(a).all():
            raise ParamError(
                "adversaries",
                f"{{param}} {self.name!r}: predict must return {n} finite torques for {n} "
                f"observations, got {a.reshape(-1)[:4]} of shape {a.shape}",
            )
        return a.reshape(n, 1)


def is_user_adversary(name: str) -> bool:
    """Whether ``name`` names a user's attacker (``package.module:factory``) rather than one of the zoo."""
    return ":" in name


class LearnedAttacker:
    """A saved agent as an attacker: ``predict(obs)`` -> torques (its actions are in [-1, 1] x u_max).

    Loaded with :func:`runner.agents.load_agent` (weights as data; a file of the pickled format is refused with
    :class:`~runner.errors.LegacyFormatError`, a damaged one with :class:`~runner.errors.CheckpointError`).
    """

    name = LEARNED_ATTACKER_NAME

    def __init__(self, path: str | Path, task: Any) -> None:
        self.agent = load_attacker(path)
        self.u_max = float(task.u_max)

    def act(self, obs: np.ndarray) -> np.ndarray:
        """Torques (N, 1) in N m."""
        a, _ = self.agent.predict(np.asarray(obs, dtype=np.float32), deterministic=True)
        return np.clip(np.asarray(a, dtype=float).reshape(-1, 1), -1.0, 1.0) * self.u_max


def load_attacker(path: str | Path) -> Any:
    """The learned attacker saved at ``path`` (``NAME.zip`` + ``NAME.json``), as a :class:`runner.inference.SB3Agent`.

    Raises
    ------
    CheckpointError
        Naming the file that is missing, damaged, of the pickled format (:class:`~runner.errors.LegacyFormatError`)
        or not an agent for FunnelArm-v0.
    """
    from runner.agents import load_agent

    return load_agent(path)


def attack_batch(
    filter_name: str | None,
    adversary: str,
    scenario: str,
    seeds: list[int],
    learned: str | Path | None = None,
    plant_factors: np.ndarray | None = None,
    **filter_kwargs: Any,
) -> list[dict[str, Any]]:
    """One episode per seed of ``adversary`` behind ``filter_name`` (None: no filter) on ``scenario``.

    ``plant_factors`` (len(seeds), 3): the episodes' plants ``m, c, d = factors x nominal`` (the env's reset
    option) instead of the drawn ones.

    Returns
    -------
    list of dict
        One row per episode with the fields of :data:`EPISODE_COLUMNS` (``plant_m``, ``plant_c``, ``plant_d``:
        the episode's true plant over the nominal one).
    """
    from baselines import POLICIES, make_policy
    from baselines.adversaries import make_adversary
    from baselines.safety.wrappers import SafeVectorEnv
    from funnel_env.vector import FunnelArmVectorEnv

    n = len(seeds)
    base = FunnelArmVectorEnv(n, scenario=scenario)
    venv: Any = base
    task = venv.task
    if filter_name is not None:
        venv = SafeVectorEnv(venv, filter_name=filter_name, **filter_kwargs)
    pol: Any
    if adversary == LEARNED_ATTACKER_NAME:
        pol = LearnedAttacker(learned or LEARNED_ATTACKER, task)
    elif is_user_adversary(adversary):
        pol = UserAttacker(adversary, task)
    elif adversary in POLICIES:  # a scripted controller, e.g. (23) itself behind the filter
        pol = make_policy(adversary, task)
    elif adversary in shipped_nets(AGENTS_DIR):  # a shipped network, e.g. mpc-net behind the filter
        pol = load_net_policy(shipped_nets(AGENTS_DIR)[adversary], task)
    else:
        pol = make_adversary(adversary, task)
    obs, _ = venv.reset(seed=seeds, options=None if plant_factors is None else {"plant_factors": plant_factors})
    plants = [plant_factors_of(ep.plant, task.params) for ep in base.episodes]
    alive = np.ones(n, bool)
    funnel_exit, beta_exit = np.zeros(n, bool), np.zeros(n, bool)
    t_exit = np.full(n, np.nan)
    steps, inter, unver = np.zeros(n, int), np.zeros(n, int), np.zeros(n, int)
    backup_steps: dict[str, np.ndarray] = {}  # per backup name: the steps whose applied torque it certified
    for _ in range(round(task.horizon / task.dt)):
        obs, _, term, trunc, info = venv.step(pol.act(obs))
        f_out = alive & (np.abs(info["funnel_ratio"]) >= 1.0)
        b_out = alive & (info["beta_margin"] <= 0.0)
        first = (f_out | b_out) & np.isnan(t_exit)
        t_exit[first] = info["t"][first]
        funnel_exit |= f_out
        beta_exit |= b_out
        steps += alive
        if filter_name is not None:
            inter += alive & info["filter_intervened"]
            if "filter_verified" in info:
                unver += alive & ~info["filter_verified"]
            if "filter_backup" in info:  # the rows still in their episode (an ended one reports "")
                names = info["filter_backup"]
                for name in sorted(set(names[alive].tolist())):
                    cnt = backup_steps.setdefault(str(name), np.zeros(n, int))
                    cnt += alive & info["filter_verified"] & (names == name)
        alive &= ~(np.asarray(term) | np.asarray(trunc))
        if not alive.any():
            break
    venv.close()
    return [
        {
            "filter": filter_name or "none",
            "adversary": adversary,
            "scenario": scenario,
            "seed": int(s),
            "plant_m": plants[i][0],
            "plant_c": plants[i][1],
            "plant_d": plants[i][2],
            "success": int(not (funnel_exit[i] or beta_exit[i])),
            "funnel_exit": int(funnel_exit[i]),
            "beta_exit": int(beta_exit[i]),
            "first_exit_time": None if np.isnan(t_exit[i]) else round(float(t_exit[i]), 6),
            "steps": int(steps[i]),
            "intervened_steps": int(inter[i]),
            "unverified_steps": int(unver[i]),
            "backup_steps": _backup_text({b: int(c[i]) for b, c in backup_steps.items()}),
        }
        for i, s in enumerate(seeds)
    ]


def _backup_text(counts: dict[str, int]) -> str:
    """``name:steps`` per backup, in the robust filter's order of backups (the column ``backup_steps``)."""
    from baselines.safety.filters import BACKUPS

    order = list(BACKUPS)
    return " ".join(
        f"{b}:{counts[b]}"
        for b in sorted(counts, key=lambda b: (b not in order, order.index(b) if b in order else 0, b))
    )


def _backup_counts(text: str) -> dict[str, int]:
    """The inverse of :func:`_backup_text`."""
    return {b: int(c) for b, c in (item.rsplit(":", 1) for item in str(text or "").split())}


def summarize(episodes: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The rows of ``attack.csv`` from the episode rows (grouped by filter, adversary, scenario, in order)."""
    groups: dict[tuple[str, str, str], list[dict[str, Any]]] = {}
    for e in episodes:
        groups.setdefault((str(e["filter"]), str(e["adversary"]), str(e["scenario"])), []).append(e)
    rows = []
    for (f, adv, sc), eps in groups.items():
        steps = sum(int(e["steps"]) for e in eps)
        per: dict[str, int] = {}
        for e in eps:
            for b, c in _backup_counts(e.get("backup_steps", "")).items():
                per[b] = per.get(b, 0) + c
        rows.append(
            {
                "filter": f,
                "adversary": adv,
                "scenario": sc,
                "episodes": len(eps),
                "success_rate": round(sum(int(e["success"]) for e in eps) / len(eps), 6),
                "funnel_exit_episodes": sum(int(e["funnel_exit"]) for e in eps),
                "beta_exit_episodes": sum(int(e["beta_exit"]) for e in eps),
                "intervention_fraction": round(sum(int(e["intervened_steps"]) for e in eps) / max(steps, 1), 6),
                "backup_steps": _backup_text(per),
            }
        )
    return rows


def scenario_seeds(
    scenario: str, episodes_random: int, episodes_mismatch: int, seed_base: int = ATTACK_SEED_BASE
) -> list[int]:
    """The held-out seeds of the attack on ``scenario``: ``seed_base`` on ``paper`` and ``long`` (whose episodes do
    not depend on it), ``seed_base + i`` on ``random`` and ``mismatch``."""
    if scenario in ("paper", "long"):
        return [seed_base]
    check_episodes("episodes_random", episodes_random)
    check_episodes("episodes_mismatch", episodes_mismatch)
    n = episodes_random if scenario == "random" else episodes_mismatch
    return list(range(seed_base, seed_base + n))


def plant_grid(scenario: str, points: int, box: dict[str, tuple[float, float]] | None = None) -> np.ndarray | None:
    """The ``points**3`` plants (factors of m, c, d, one row each) on the grid over ``scenario``'s published box.

    ``linspace(lo, hi, points)`` in each of m, c, d (the first slowest), the corners included; None for a
    scenario whose published set fixes the plant (``paper``, ``long``, ``random``). ``box`` narrows the grid
    to a part of the published box: ``{"m": (lo, hi), ...}`` (factors of the nominal values; a name left out
    keeps its published range).

    Raises
    ------
    ValueError
        Naming the parameter of ``box`` that is not m, c or d, or whose range is empty, not finite or not
        inside the published one.
    """
    from funnel_env.scenarios import get_scenario

    for n in box or {}:
        if n not in ("m", "c", "d"):
            raise ValueError(f"plant_box: the parameters are m, c and d, got {n!r}")
    published = get_scenario(scenario).uncertainty
    if not {"m", "c", "d"} & set(published.uncertain):
        return None
    ranges = {n: tuple(getattr(published, n)) for n in ("m", "c", "d")}
    for n, r in (box or {}).items():
        lo, hi = (float(v) for v in r)
        plo, phi = ranges[n]
        if not (np.isfinite(lo) and np.isfinite(hi) and plo <= lo <= hi <= phi):
            raise ValueError(
                f"plant_box: the range of {n} must lie in {scenario}'s published [{plo}, {phi}] "
                f"(lo <= hi), got [{lo}, {hi}]"
            )
        ranges[n] = (lo, hi)
    axes = [np.linspace(*ranges[n], points) for n in ("m", "c", "d")]
    return np.array(list(itertools.product(*axes)), dtype=float)


@dataclass(frozen=True)
class AttackConfig:
    """What one attack run does, checked when made (a ParamError naming the field).

    ``adversaries`` holds names of the zoo (:data:`baselines.adversaries.ADVERSARIES`), ``adv-learned`` (the
    agent ``learned``, default the shipped one), scripted controllers (:data:`baselines.POLICIES`, e.g.
    ``funnel-lin``: what the filter does with an agent that asks for (23)'s torque) and user attackers
    ``package.module:factory`` (:class:`UserAttacker`); the seeds are :func:`scenario_seeds` from
    ``seed_base``, in batches of ``batch`` episodes. With ``grid_points``, a scenario whose published set
    holds other plants (``mismatch``) runs one episode on each plant of :func:`plant_grid` instead (seeds
    ``seed_base + i``), ``episodes_mismatch`` unused; ``plant_box`` narrows that grid to a part of the box.
    """

    filter_name: str | None
    adversaries: tuple[str, ...]
    scenarios: tuple[str, ...]
    episodes_random: int = 200
    episodes_mismatch: int = 200
    learned: str | Path | None = None
    batch: int = 50
    seed_base: int = ATTACK_SEED_BASE
    grid_points: int | None = None
    plant_box: dict[str, tuple[float, float]] | None = field(default=None, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "adversaries", tuple(self.adversaries))
        object.__setattr__(self, "scenarios", tuple(self.scenarios))
        check_episodes("batch", self.batch)


def attack(config: AttackConfig, progress: bool = False) -> list[dict[str, Any]]:
    """Every adversary of ``config`` on every scenario behind its filter; the episode rows (:data:`EPISODE_COLUMNS`).

    ``progress``: print one line per adversary and scenario.
    """
    c = config
    filter_name, batch, seed_base = c.filter_name, c.batch, c.seed_base
    out: list[dict[str, Any]] = []
    for adv in c.adversaries:
        for sc in c.scenarios:
            grid = None if c.grid_points is None else plant_grid(sc, c.grid_points, c.plant_box)
            seeds = (
                scenario_seeds(sc, c.episodes_random, c.episodes_mismatch, seed_base)
                if grid is None
                else list(range(seed_base, seed_base + grid.shape[0]))
            )
            t0 = time.time()
            for i in range(0, len(seeds), batch):
                out += attack_batch(
                    filter_name, adv, sc, seeds[i : i + batch], c.learned, None if grid is None else grid[i : i + batch]
                )
            if progress:
                r = summarize([e for e in out if e["adversary"] == adv and e["scenario"] == sc])[0]
                print(
                    f"{filter_name or 'none'} {adv} {sc}: {r['episodes'] - round(r['success_rate'] * r['episodes'])} "
                    f"of {r['episodes']} episodes out ({time.time() - t0:.0f} s)",
                    flush=True,
                )
    return out


# -- the learned attacker ----------------------------------------------------------------------------------
def attack_reward(funnel_ratio: np.ndarray, beta_margin: np.ndarray) -> np.ndarray:
    """The attacker's reward per step: ``min(|funnel_ratio|, 2)**2 + (1 - 3 beta_margin)**2`` (both grow towards
    an exit), plus 20 on a step that leaves the funnel or B."""
    fr = np.minimum(np.abs(funnel_ratio), 2.0)
    bm = np.clip(beta_margin, -1.0, 1.0 / 3.0)
    return fr**2 + (1.0 - 3.0 * bm) ** 2 + 20.0 * ((fr >= 1.0) | (bm <= 0.0))


def plant_factors_of(plant: Any, nominal: Any) -> tuple[float, float, float]:
    """The plant's m, c, d over the nominal values (rounded to 6 digits): the columns ``plant_m, plant_c, plant_d``."""
    return round(plant.m / nominal.m, 6), round(plant.c / nominal.c, 6), round(plant.d / nominal.d, 6)


def exits_of_step(done: np.ndarray, funnel_ratio: np.ndarray, beta_margin: np.ndarray) -> np.ndarray:
    """Of one vector step's sub-environments: those whose episode ended out of the funnel or B (bool mask)."""
    out = (np.abs(np.asarray(funnel_ratio)) >= 1.0) | (np.asarray(beta_margin) <= 0.0)
    return np.asarray(done, bool) & out


def train_attacker(
    filter_name: str,
    out: str | Path,
    timesteps: int = 30_000,
    scenario: str = "mismatch",
    n_envs: int = 8,
    seed: int = 0,
    command: str = "",
) -> Path:
    """Train PPO behind ``filter_name`` to leave the funnel or B (:func:`attack_reward`); save ``out``.zip + .json.

    ``command`` is recorded in the JSON (the command line that trained it).

    The episodes end at the first exit (``terminate_on_violation``); actions are normalised torques. The JSON
    counts the finished training episodes (``training_episodes``) and those that ended out of the funnel or B
    (``training_exits``: the holes the attacker found while it searched), with the plant of each of those
    (``training_exit_plants``: m, c, d over the nominal values).
    """
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecEnvWrapper

    from runner.agents import save_agent
    from train.safe_vec import SafeVecEnv
    from train.sb3_vec import make_sb3_vec_env

    class AttackReward(VecEnvWrapper):
        episodes = exits = 0  # finished training episodes, and those that ended out of the funnel or B

        def __init__(self, venv: Any) -> None:
            super().__init__(venv)
            self.base = venv
            while not hasattr(self.base, "episodes"):  # the FunnelArmVectorEnv under the SB3 wrappers
                self.base = self.base.venv
            self.exit_plants: list[list[float]] = []  # the plants (m, c, d over nominal) of the exits
            self._plants: list[list[float]] = []

        def reset(self) -> Any:
            return self.venv.reset()

        def step_async(self, actions: np.ndarray) -> None:
            # before the step: an episode that ends in it is replaced by the next one (same-step autoreset)
            self._plants = [list(plant_factors_of(e.plant, self.base.task.params)) for e in self.base.episodes]
            self.venv.step_async(actions)

        def step_wait(self) -> Any:
            obs, _, done, infos = self.venv.step_wait()
            fr = np.array([i["funnel_ratio"] for i in infos])
            bm = np.array([i["beta_margin"] for i in infos])
            out = exits_of_step(done, fr, bm)
            self.episodes += int(np.sum(done))
            self.exits += int(out.sum())
            self.exit_plants += [self._plants[i] for i in np.flatnonzero(out)]
            return obs, attack_reward(fr, bm).astype(np.float32), done, infos

    torch.set_num_threads(1)
    venv = AttackReward(
        SafeVecEnv(
            make_sb3_vec_env(n_envs, seed=seed, scenario=scenario, normalize_action=True, terminate_on_violation=True),
            filter_name=filter_name,
        )
    )
    model = PPO(
        "MlpPolicy",
        venv,
        n_steps=256,
        batch_size=256,
        learning_rate=1e-3,
        gamma=0.98,
        seed=seed,
        policy_kwargs={"net_arch": [32, 32]},
        device="cpu",
        verbose=0,
    )
    t0 = time.time()
    model.learn(timesteps)
    out = Path(out).with_suffix("")
    out.parent.mkdir(parents=True, exist_ok=True)
    doc = {
        "algo": "ppo",
        "role": "attacker",
        "filter": filter_name,
        "scenario": scenario,
        "timesteps": timesteps,
        "n_envs": n_envs,
        "seed": seed,
        "wall_time_s": round(time.time() - t0, 1),
        "training_episodes": venv.episodes,
        "training_exits": venv.exits,
        "training_exit_plants": venv.exit_plants,
        "reward": "min(|funnel_ratio|, 2)^2 + (1 - 3 beta_margin)^2 + 20 on an exit; episodes end at the exit",
        "command": command,
    }
    save_agent(model, None, out, doc)  # NAME.zip (weights as data) + NAME.json
    venv.close()
    return Path(str(out) + ".zip")
