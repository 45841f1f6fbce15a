"""Compare every scripted baseline and every shipped agent on every scenario (the benchmark's main job).

``funnel-arm compare --out results`` runs each policy of :data:`baselines.POLICIES` and each agent in
``train/agents/`` on

==========  =========================================================================
paper       the paper's case study (deterministic, one episode)
long        the same over 8 s (one episode)
random      ``--episodes-random`` (default 100) held-out seeds ``COMPARE_SEED_BASE + i``
mismatch    ``--episodes-mismatch`` (default 20) held-out seeds ``COMPARE_SEED_BASE + i``
==========  =========================================================================

all at the same control period ``--dt``, and writes ``benchmark.csv`` / ``benchmark.md`` (one row per
policy and scenario), ``episodes.csv`` (one row per episode), ``paper_trajectories.png`` (y against
y_ref, the error against its funnel, u, beta), ``random_distribution.png`` (RMS error and
violations over the random seeds) and ``realtime.png`` (RMS error over the oracle's against the CPU time per
control step, :func:`funnel_arm.plots.plot_realtime`). ``--retrain`` first trains the shipped agents afresh with their
recorded configuration (and prints how long that took).

``funnel-arm compare --runs runs/ --out DIR`` instead evaluates the final model of every run of a
``funnel-arm sweep`` directory (and ``funnel-lin``) on the same held-out seeds, writes ``runs.csv``,
``episodes.csv`` and ``evals.csv`` (:func:`funnel_arm.experiments.sweep.evaluate_runs`) and aggregates them over the
seeds (:mod:`funnel_arm.experiments.aggregate`).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from funnel_arm.experiments.evaluate import (
    TABLE_COLUMNS,
    check_eval_task,
    check_scenario,
    format_table,
    shielded,
    table_row,
)
from funnel_arm.experiments.oracle import (
    MPC_DIR,
    oracle_episodes,
    oracle_summary_episodes,
    rms_over_oracle,
    shipped_mpc_episodes,
)
from funnel_env.checks import check_int
from funnel_env.errors import ParamError
from funnel_env.extras import require_extra
from funnel_env.numerics import NUMERICS_FILE
from runner.agents import AGENTS_DIR, agent_labels, shipped_agents
from runner.files import StagedDir, write_csv
from runner.netpolicy import shipped_nets
from runner.rollout import EpisodeBatch, PolicySpec, resolve_policy, run_episodes
from runner.seeds import COMPARE_SEED_BASE, check_episodes
from train.runs import read_retrain_config

if TYPE_CHECKING:
    from baselines.safety import SafetySpec

__all__ = ["SCENARIO_ORDER", "CompareConfig", "scenario_seeds", "compare"]


SCENARIO_ORDER = ("paper", "long", "random", "mismatch")

COMPARE_OUTPUTS = ("benchmark.csv", "benchmark.md", "episodes.csv", "*.png", "agents", "oracle", NUMERICS_FILE)
"""What ``funnel-arm compare --out DIR`` writes (``agents/``: the agents of ``--retrain``; ``oracle/``: the
oracle's solutions of seeds that the shipped results do not have)."""


def scenario_seeds(scenario: str, episodes_random: int, episodes_mismatch: int) -> list[int]:
    """The held-out seeds of each scenario (``paper`` and ``long`` are deterministic: one episode)."""
    if scenario in ("paper", "long"):
        return [COMPARE_SEED_BASE]
    check_episodes("episodes_random", episodes_random)
    check_episodes("episodes_mismatch", episodes_mismatch)
    n = episodes_random if scenario == "random" else episodes_mismatch
    return list(range(COMPARE_SEED_BASE, COMPARE_SEED_BASE + n))


def retrain_agents(agents: list[Path], out: Path, timesteps: int | None = None) -> list[Path]:
    """Train each agent afresh with the configuration recorded in its JSON; returns the new ``.zip`` paths.

    ``timesteps`` (>= 1) replaces the recorded steps of every agent. Every agent's
    :class:`~train.run_config.TrainConfig` is made (and so checked, a bad value a ParamError naming it) before
    the first one trains.
    """
    import yaml

    from baselines.safety import SafetySpec
    from train.run_config import TrainConfig
    from train.trainer import train

    runs = []
    for z, name in zip(agents, agent_labels(agents), strict=True):
        meta = read_retrain_config(z)
        hp_file = out / "agents" / f"{name}.yml"
        hp_file.parent.mkdir(parents=True, exist_ok=True)
        hp_file.write_text(yaml.safe_dump({"FunnelArm-v0": meta["hyperparams"]}))
        cfg = TrainConfig(
            algo=meta["algo"],
            scenario=meta["scenario"],
            timesteps=meta["timesteps_total"] if timesteps is None else timesteps,
            seed=meta["seed"],
            n_envs=meta["n_envs"],
            hyperparams=str(hp_file),
            env_overrides={k: v for k, v in meta["env_kwargs"].items() if k != "scenario"},
            safety=SafetySpec.from_dict(meta.get("safety")),
            intervention_penalty=meta.get("intervention_penalty", 0.0),
        )
        runs.append((name, cfg))
    fresh = []
    for name, cfg in runs:
        t0 = time.time()
        stem = train(cfg, out / "agents" / name, progress_bar=False, command=f"funnel-arm compare --retrain ({name})")
        print(f"retrained {name} ({cfg.algo}, {cfg.total} steps) in {time.time() - t0:.0f} s")
        fresh.append(stem.with_suffix(".zip"))
    return fresh


@dataclass(frozen=True)
class CompareConfig:
    """What one comparison runs, checked when made (every bad value is a ParamError naming its field).

    Parameters
    ----------
    policies : sequence of str, optional
        Scripted policy names, or user policies ``package.module:factory`` (default: :data:`baselines.POLICIES`
        but the MPCs, whose rows are shipped, and the shipped networks, ``mpc-net``).
    agents : sequence of path, optional
        Saved agents (default: :func:`shipped_agents`).
    scenarios : sequence of str
    episodes_random, episodes_mismatch : int
        Held-out seeds of ``random`` and ``mismatch``.
    dt : float
        The control period of every policy.
    horizon : float, optional
        Override every scenario's horizon (short test runs).
    oracle : bool
        Add the ``oracle`` row of each scenario (:mod:`funnel_arm.experiments.oracle`, read from the shipped
        results) and every row's ``rms_over_oracle`` (on the seeds that the oracle has).
    solve_oracle : bool
        Solve the oracle for the seeds that the shipped results lack (into ``out/oracle``; CasADi).
    """

    policies: tuple[str, ...] | None = None
    agents: tuple[str, ...] | None = None
    scenarios: tuple[str, ...] = SCENARIO_ORDER
    episodes_random: int = 100
    episodes_mismatch: int = 20
    dt: float = 0.01
    horizon: float | None = None
    oracle: bool = True
    solve_oracle: bool = False

    def __post_init__(self) -> None:
        for name in ("policies", "agents"):
            if getattr(self, name) is not None:
                object.__setattr__(self, name, tuple(str(v) for v in getattr(self, name)))
        for name in ("episodes_random", "episodes_mismatch"):
            check_int(name, getattr(self, name), 1)
        object.__setattr__(self, "scenarios", check_scenarios(self.scenarios))


def compare(
    config: CompareConfig,
    out: str | Path | StagedDir,
    figures: Callable[[Path, dict[tuple[str, str], EpisodeBatch]], list[str]] | None = None,
    safety: SafetySpec | None = None,
) -> list[dict[str, Any]]:
    """Run the comparison of ``config`` and write its files into ``out``; returns the table rows.

    Parameters
    ----------
    config : CompareConfig
        What to compare (checked when made).
    out : path or StagedDir
        Output directory; written in a temporary directory beside it and moved into place when complete.
    figures : callable, optional
        ``figures(out, batches)`` draws the figures into the output directory from the episodes of every
        ``(policy, scenario)`` and returns the file names (:func:`funnel_arm.plots.compare_figures`); default
        none.
    safety : SafetySpec, optional
        Put every policy and agent behind this shield (:func:`~funnel_arm.experiments.evaluate.shielded`).
        Agents trained behind one are always evaluated behind theirs.

    Notes
    -----
    With the default ``policies`` the MPCs (``mpc``, ``mpc-funnel``: :data:`baselines.SLOW_POLICIES`) are not run;
    their rows are read from the shipped results (``docs/results/mpc``) when they cover the seeds, ``dt`` and
    horizon.
    """
    from baselines import POLICIES, SLOW_POLICIES

    if not isinstance(config, CompareConfig):
        raise ParamError("config", f"{{param}} must be a CompareConfig, got {type(config).__name__}")
    c = config
    shipped_mpc = c.policies is None and c.dt == 0.01 and c.horizon is None and not safety
    if c.policies is None:  # every scripted policy but the MPCs (shipped rows), and the shipped networks (mpc-net)
        names = [n for n in POLICIES if n not in SLOW_POLICIES] + sorted(shipped_nets(AGENTS_DIR))
    else:
        names = list(c.policies)
    agent_list = [str(a) for a in (shipped_agents() if c.agents is None else c.agents)]
    if not names and not agent_list:
        raise ParamError("policies", "nothing to compare: {param} and {param:agents} are both empty")
    if figures is not None:
        require_extra("matplotlib", what="the figures")
    specs = [_resolved(n, "policies") for n in names] + resolve_agents(agent_list)
    specs = [shielded(spec, safety) for spec in specs]
    labels = [s.name for s in specs]
    dup = sorted({n for n in labels if labels.count(n) > 1})
    if dup:
        raise ParamError("agents", f"{{param:policies}}/{{param}}: {dup[0]!r} is given twice")
    for sc in c.scenarios:
        for kw in {tuple(sorted(spec.env_kwargs.items())) for spec in specs}:
            check_eval_task(sc, c.dt, c.horizon, dict(kw))
    if isinstance(out, StagedDir):
        stage = out
    else:
        stage = StagedDir(out, outputs=COMPARE_OUTPUTS, command="funnel-arm compare")
    with stage:
        return _compare(stage.path, specs, c, figures, shipped_mpc)


def check_scenarios(scenarios: Sequence[str]) -> tuple[str, ...]:
    """``scenarios`` as a tuple, each a scenario name; a ParamError of ``scenarios`` otherwise (none, or unknown)."""
    scenarios = tuple(scenarios)
    if not scenarios:
        raise ParamError("scenarios", f"{{param}}: give at least one of {list(SCENARIO_ORDER)}")
    for sc in scenarios:
        check_scenario(sc, "scenarios")
    return scenarios


def _resolved(ref: str, name: str, label: str | None = None) -> PolicySpec:
    """:func:`~runner.rollout.resolve_policy`, its refusal of ``ref`` told as one of the parameter ``name``."""
    try:
        return resolve_policy(ref, label)
    except ParamError as exc:
        raise (exc.renamed(name) if exc.param == "policy" else exc) from None


def resolve_agents(agents: Sequence[str | Path]) -> list[PolicySpec]:
    """The saved agents of :func:`compare`, labelled (:func:`~runner.agents.agent_labels`); each file checked.

    Raises
    ------
    ParamError
        Of ``agents``, for a name that is no agent (:class:`~runner.errors.CheckpointError` for a bad file).
    """
    refs = [str(a) for a in agents]
    return [_resolved(a, "agents", label) for a, label in zip(refs, agent_labels(refs), strict=True)]


def _compare(
    out: Path,
    specs: list[PolicySpec],
    config: CompareConfig,
    figures: Callable[[Path, dict[tuple[str, str], EpisodeBatch]], list[str]] | None,
    shipped_mpc: bool = False,
) -> list[dict[str, Any]]:
    from baselines import SLOW_POLICIES
    from funnel_env.metrics import aggregate

    scenarios, dt, horizon = config.scenarios, config.dt, config.horizon
    episodes_random, episodes_mismatch = config.episodes_random, config.episodes_mismatch
    oracle, solve_oracle = config.oracle, config.solve_oracle

    rows: list[dict[str, Any]] = []
    ep_rows: list[dict[str, Any]] = []
    batches: dict[tuple[str, str], EpisodeBatch] = {}
    mpc_shipped = False
    for sc in scenarios:
        seeds = scenario_seeds(sc, episodes_random, episodes_mismatch)
        orc = oracle_episodes(sc, seeds, dt, horizon, out / "oracle", solve_oracle) if oracle else {}
        for name in sorted(SLOW_POLICIES) if shipped_mpc else ():  # mpc, mpc-funnel: their shipped episodes
            mpc_eps = shipped_mpc_episodes(sc, seeds, policy=name)
            if not mpc_eps:
                continue
            mpc_shipped = True
            row = table_row(name, sc, aggregate(mpc_eps))
            row["rms_over_oracle"] = rms_over_oracle({e["seed"]: e["rms_error"] for e in mpc_eps}, orc)
            rows.append(row)
            for e in mpc_eps:
                ep_rows.append({"policy": name, "scenario": sc, **{k: v for k, v in e.items() if k != "policy"}})
        for spec in specs:
            t0 = time.time()
            b = run_episodes(spec, sc, seeds, horizon=horizon, dt=dt, record=(sc == "paper"))
            batches[(spec.name, sc)] = b
            row = table_row(spec.name, sc, b.summary())
            rms = {s: e["rms_error"] for s, e in zip(b.seeds, b.episodes, strict=True)}
            row["rms_over_oracle"] = rms_over_oracle(rms, orc)
            rows.append(row)
            for s, ep in zip(b.seeds, b.episodes, strict=True):
                ep_rows.append({"policy": spec.name, "scenario": sc, "seed": s, **ep})
            print(f"  {spec.name:>14s} on {sc:<8s} ({len(seeds)} episodes) {time.time() - t0:5.1f} s", flush=True)
        if orc:  # the ceiling closes each scenario's block
            rows.append({**table_row("oracle", sc, aggregate(oracle_summary_episodes(orc))), "rms_over_oracle": 1.0})
    write_csv(out / "benchmark.csv", rows, TABLE_COLUMNS)
    md = [
        "# funnel-arm benchmark",
        "",
        f"Control period {dt} s; seeds {COMPARE_SEED_BASE} + i (held out from training); "
        f"random: {episodes_random} episodes, mismatch: {episodes_mismatch} episodes. Means over episodes; "
        "first_violation_time is the mean over the episodes that had one (- if none). "
        "oracle: the optimal-control lower bound of each episode (known plant and disturbance, not a feedback "
        "controller); rms_over_oracle: a row's mean RMS error over the oracle's on the same seeds."
        + " tv_per_s: the torque's total variation per second (N m/s). cpu_us_median, cpu_us_p99: the policy's CPU "
        "time per control step and environment in µs (a batched policy's batch time over its batch size), "
        "measured live in this run"
        + (
            f"; mpc: shipped, its row read from {MPC_DIR.name}/episodes.csv of the shipped results (CPU times only "
            "if that file has them)."
            if mpc_shipped
            else "."
        ),
        "",
        format_table(rows, markdown=True),
        "",
    ]
    (out / "benchmark.md").write_text("\n".join(md))
    if ep_rows:
        write_csv(out / "episodes.csv", ep_rows, tuple(dict.fromkeys(k for r in ep_rows for k in r)))
    if figures is not None:
        figures(out, batches)
    return rows
