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
y_ref, the error against its funnel, u, beta) and ``random_distribution.png`` (RMS error and
violations over the random seeds). ``--retrain`` first trains the shipped agents afresh with their
recorded configuration (and prints how long that took).

``funnel-arm compare --runs runs/ --out DIR`` instead evaluates the final model of every run of a
``funnel-arm sweep`` directory (and ``funnel-lin``) on the same held-out seeds, writes ``runs.csv``,
``episodes.csv`` and ``evals.csv`` (:func:`funnel_arm.experiments.sweep.evaluate_runs`) and aggregates them over the
seeds (:mod:`funnel_arm.experiments.aggregate`).
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from funnel_arm.argtypes import finite_float, int_at_least
from funnel_arm.experiments.evaluate import (
    TABLE_COLUMNS,
    add_shield_arguments,
    check_eval_task,
    check_scenario,
    format_table,
    safety_from_args,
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
from funnel_env.extras import require_extra
from train.config import COMPARE_SEED_BASE
from train.files import StagedDir, write_csv
from train.rollout import EpisodeBatch, PolicySpec, resolve_policy, run_episodes
from train.store import agent_labels, read_retrain_config, shipped_agents

__all__ = ["SCENARIO_ORDER", "scenario_seeds", "compare", "add_arguments", "run"]


SCENARIO_ORDER = ("paper", "long", "random", "mismatch")

COMPARE_OUTPUTS = ("benchmark.csv", "benchmark.md", "episodes.csv", "*.png", "agents", "oracle")
"""What ``funnel-arm compare --out DIR`` writes (``agents/``: the agents of ``--retrain``; ``oracle/``: the
oracle's solutions of seeds that the shipped results do not have)."""


def scenario_seeds(scenario: str, episodes_random: int, episodes_mismatch: int) -> list[int]:
    """The held-out seeds of each scenario (``paper`` and ``long`` are deterministic: one episode)."""
    if scenario in ("paper", "long"):
        return [COMPARE_SEED_BASE]
    n = episodes_random if scenario == "random" else episodes_mismatch
    return list(range(COMPARE_SEED_BASE, COMPARE_SEED_BASE + n))


def _safety_kwargs(safety: dict[str, Any]) -> dict[str, Any]:
    """The :func:`train.trainer.train` keywords of a run's recorded ``safety``."""
    return {k: safety.get(k) for k in ("residual", "residual_bound", "filter")} if safety else {}


def retrain_agents(agents: list[Path], out: Path, timesteps: int | None = None) -> list[Path]:
    """Train each agent afresh with the configuration recorded in its JSON; returns the new ``.zip`` paths."""
    from train.trainer import train

    if timesteps is not None and (isinstance(timesteps, bool) or not isinstance(timesteps, int) or timesteps < 1):
        raise ValueError(f"--retrain-timesteps must be an integer >= 1, got {timesteps!r}")
    fresh = []
    for z, name in zip(agents, agent_labels(agents), strict=True):
        meta = read_retrain_config(z)
        t0 = time.time()
        hp_file = out / "agents" / f"{name}.yml"
        hp_file.parent.mkdir(parents=True, exist_ok=True)
        import yaml

        hp_file.write_text(yaml.safe_dump({"FunnelArm-v0": meta["hyperparams"]}))
        overrides = {k: v for k, v in meta["env_kwargs"].items() if k != "scenario"}
        stem = train(
            meta["algo"],
            meta["scenario"],
            meta["timesteps_total"] if timesteps is None else timesteps,
            meta["seed"],
            out / "agents" / name,
            n_envs=meta["n_envs"],
            hyperparams=hp_file,
            env_overrides=overrides,
            progress_bar=False,
            command=f"funnel-arm compare --retrain ({name})",
            **_safety_kwargs(meta.get("safety") or {}),
        )
        print(
            f"retrained {name} ({meta['algo']}, {meta['timesteps_total'] if timesteps is None else timesteps} steps) "
            f"in {time.time() - t0:.0f} s"
        )
        fresh.append(stem.with_suffix(".zip"))
    return fresh


def compare(
    out: str | Path | StagedDir,
    policies: list[str] | None = None,
    agents: list[str | Path] | None = None,
    scenarios: tuple[str, ...] = SCENARIO_ORDER,
    episodes_random: int = 100,
    episodes_mismatch: int = 20,
    dt: float = 0.01,
    horizon: float | None = None,
    plots: bool = True,
    safety: dict[str, Any] | None = None,
    oracle: bool = True,
    solve_oracle: bool = False,
) -> list[dict[str, Any]]:
    """Run the comparison and write its files into ``out``; returns the table rows.

    Parameters
    ----------
    out : path or StagedDir
        Output directory; written in a temporary directory beside it and moved into place when complete.
    policies : list of str, optional
        Scripted policy names (default: all of :data:`baselines.POLICIES`).
    agents : list of path, optional
        Saved agents (default: :func:`shipped_agents`).
    scenarios : tuple of str
    episodes_random, episodes_mismatch : int
        Held-out seeds of ``random`` and ``mismatch``.
    dt : float
        The control period of every policy.
    horizon : float, optional
        Override every scenario's horizon (short test runs).
    plots : bool
        Write the two figures.
    safety : dict, optional
        Put every policy and agent behind this shield (:func:`funnel_arm.experiments.evaluate.shielded`; ``--filter``,
        ``--residual``). Agents trained behind one are always evaluated behind theirs.
    oracle : bool
        Add the ``oracle`` row of each scenario (:mod:`funnel_arm.experiments.oracle`, read from the shipped
        results) and every row's ``rms_over_oracle`` (on the seeds that the oracle has).
    solve_oracle : bool
        Solve the oracle for the seeds that the shipped results lack (into ``out/oracle``; CasADi).

    With the default ``policies`` the MPC (slow, :data:`baselines.SLOW_POLICIES`) is not run; its rows are
    read from the shipped results (``docs/results/mpc``) when they cover the seeds, ``dt`` and horizon.
    """
    from baselines import POLICIES, SLOW_POLICIES

    shipped_mpc = policies is None and dt == 0.01 and horizon is None and safety is None

    for name, v in (("episodes_random", episodes_random), ("episodes_mismatch", episodes_mismatch)):
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be an integer >= 1, got {v!r}")
    scenarios = tuple(scenarios)
    if not scenarios:
        raise ValueError(f"--scenarios: give at least one of {list(SCENARIO_ORDER)}")
    for sc in scenarios:
        check_scenario(sc, "--scenarios")
    names = [n for n in POLICIES if n not in SLOW_POLICIES] if policies is None else list(policies)
    agent_list = [str(a) for a in (shipped_agents() if agents is None else agents)]
    if not names and not agent_list:
        raise ValueError("nothing to compare: --policies and --agents are both empty")
    if plots:
        require_extra("matplotlib", what="the figures (or --no-plots)")
    specs: list[PolicySpec] = [resolve_policy(n, flag="--policies/--policy") for n in names]
    labels = agent_labels(agent_list)
    specs += [resolve_policy(a, label, flag="--agents") for a, label in zip(agent_list, labels, strict=True)]
    specs = [shielded(spec, safety or {}) for spec in specs]
    labels = [s.name for s in specs]
    dup = sorted({n for n in labels if labels.count(n) > 1})
    if dup:
        raise ValueError(f"--policies/--agents: {dup[0]!r} is given twice")
    for sc in scenarios:
        for kw in {tuple(sorted(spec.env_kwargs.items())) for spec in specs}:
            check_eval_task(sc, dt, horizon, dict(kw))
    stage = out if isinstance(out, StagedDir) else StagedDir(out, outputs=COMPARE_OUTPUTS, command="funnel-arm compare")
    with stage:
        return _compare(
            stage.path, specs, scenarios, episodes_random, episodes_mismatch, dt, horizon, plots, oracle, shipped_mpc,
            solve_oracle,
        )  # fmt: skip


def _compare(
    out: Path,
    specs: list[PolicySpec],
    scenarios: tuple[str, ...],
    episodes_random: int,
    episodes_mismatch: int,
    dt: float,
    horizon: float | None,
    plots: bool,
    oracle: bool = True,
    shipped_mpc: bool = False,
    solve_oracle: bool = False,
) -> list[dict[str, Any]]:
    from funnel_env.metrics import aggregate

    rows: list[dict[str, Any]] = []
    ep_rows: list[dict[str, Any]] = []
    batches: dict[tuple[str, str], EpisodeBatch] = {}
    for sc in scenarios:
        seeds = scenario_seeds(sc, episodes_random, episodes_mismatch)
        orc = oracle_episodes(sc, seeds, dt, horizon, out / "oracle", solve_oracle) if oracle else {}
        mpc_eps = shipped_mpc_episodes(sc, seeds) if shipped_mpc else None
        if mpc_eps:
            row = table_row("mpc", sc, aggregate(mpc_eps))
            row["rms_over_oracle"] = rms_over_oracle({e["seed"]: e["rms_error"] for e in mpc_eps}, orc)
            rows.append(row)
            for e in mpc_eps:
                ep_rows.append({"policy": "mpc", "scenario": sc, **{k: v for k, v in e.items() if k != "policy"}})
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
        + (f" mpc: read from {MPC_DIR.name}/episodes.csv of the shipped results." if shipped_mpc else ""),
        "",
        format_table(rows, markdown=True),
        "",
    ]
    (out / "benchmark.md").write_text("\n".join(md))
    if ep_rows:
        write_csv(out / "episodes.csv", ep_rows, tuple(ep_rows[0].keys()))
    if plots:
        if "paper" in scenarios:
            plot_paper(out / "paper_trajectories.png", {n: b for (n, s), b in batches.items() if s == "paper"})
            shielded_paper = {n: b for (n, s), b in batches.items() if s == "paper" and b.shield is not None}
            if shielded_paper:
                plot_shield(out / "paper_shield.png", shielded_paper)
        if "random" in scenarios:
            plot_random(out / "random_distribution.png", {n: b for (n, s), b in batches.items() if s == "random"})
    return rows


# -- plots ---------------------------------------------------------------------------------------------
def plot_paper(path: Path, batches: dict[str, EpisodeBatch]) -> None:
    """y against y_ref, the error against the output funnel, u and beta over the paper episode."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from funnel_env.dynamics import BETA_COS_BOUND
    from funnel_env.env import OBS_INDEX

    fig, ax = plt.subplots(4, 1, figsize=(8, 9), sharex=True)
    first = True
    for name, b in batches.items():
        o = b.obs[0]
        t = o[:, OBS_INDEX["t"]]
        if first:
            ax[0].plot(t, o[:, OBS_INDEX["y_ref"]], "k--", lw=1.5, label="y_ref")
            w = o[:, OBS_INDEX["funnel_width"]]
            ax[1].fill_between(t, -w, w, color="0.9", label="funnel ±1/φ0")
            bb = math.acos(BETA_COS_BOUND)
            for s in (-1, 1):
                ax[3].axhline(s * bb, color="0.5", ls=":", lw=1)
            first = False
        (line,) = ax[0].plot(t, o[:, OBS_INDEX["y"]], lw=1.2, label=name)
        ax[1].plot(t, o[:, OBS_INDEX["error"]], lw=1.2, color=line.get_color())
        ax[2].step(t[1:], b.u[0], where="pre", lw=1.0, color=line.get_color())
        ax[3].plot(t, o[:, OBS_INDEX["beta"]], lw=1.2, color=line.get_color())
    ax[1].set_ylim(-0.3, 0.3)
    ax[0].set_ylabel("y (rad)")
    ax[1].set_ylabel("y - y_ref (rad)")
    ax[2].set_ylabel("u (N m)")
    ax[3].set_ylabel("β (rad); B: |β| < 0.841")
    ax[3].set_xlabel("t (s)")
    ax[0].legend(fontsize=8, ncol=3)
    ax[1].legend(fontsize=8, loc="upper right")
    ax[0].set_title("paper scenario")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def plot_shield(path: Path, batches: dict[str, EpisodeBatch]) -> None:
    """Per shielded policy on the paper episode: the agent's torque against the applied one, and where they differ."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from funnel_env.env import OBS_INDEX

    fig, axes = plt.subplots(len(batches), 1, figsize=(8, 2.6 * len(batches)), sharex=True, squeeze=False)
    for ax, (name, b) in zip(axes[:, 0], batches.items(), strict=True):
        t = b.obs[0][1:, OBS_INDEX["t"]]
        u, ua, hit = b.u[0], b.shield["u_agent"][0], b.shield["intervened"][0] > 0
        ax.step(t, ua, where="pre", lw=0.9, color="tab:orange", label="agent's torque u_agent")
        ax.step(t, u, where="pre", lw=1.1, color="tab:blue", label="applied torque u")
        ax.scatter(t[hit], u[hit], s=6, color="tab:red", zorder=3, label=f"shield acted ({hit.mean():.0%} of steps)")
        ax.set_ylabel("N m")
        ax.set_title(name, fontsize=9)
        ax.legend(fontsize=7, loc="upper right", ncol=3)
    axes[-1, 0].set_xlabel("t (s)")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def plot_random(path: Path, batches: dict[str, EpisodeBatch]) -> None:
    """Distribution of the RMS error and of the violation fraction over the random seeds."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(batches)
    rms = [np.array([e["rms_error"] for e in b.episodes]) for b in batches.values()]
    vf = [np.array([e["violation_fraction"] for e in b.episodes]) for b in batches.values()]
    fig, ax = plt.subplots(1, 3, figsize=(13, 4))
    ax[0].boxplot(rms, tick_labels=names)
    ax[0].set_yscale("log")
    ax[0].set_ylabel("RMS |y - y_ref| (rad), per episode")
    ax[1].boxplot(vf, tick_labels=names)
    ax[1].set_ylabel("fraction of steps outside the funnel")
    x = np.arange(len(names))
    outcomes = (
        ("success", lambda e: e["success"]),
        ("funnel violated", lambda e: e["violations"] > 0),
        ("left B (episode ended)", lambda e: e["left_B"]),
    )
    for j, (label, test) in enumerate(outcomes):
        frac = [np.mean([bool(test(e)) for e in b.episodes]) for b in batches.values()]
        ax[2].bar(x + (j - 1) * 0.27, frac, width=0.27, label=label)
    ax[2].set_xticks(x, names)
    ax[2].set_ylabel("fraction of episodes")
    ax[2].legend(fontsize=8)
    for a in ax:
        a.tick_params(axis="x", rotation=30)
    n = len(rms[0]) if rms else 0
    fig.suptitle(f"random scenario, {n} held-out seeds")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def _run_runs(args: argparse.Namespace) -> int:
    """``funnel-arm compare --runs DIR``: evaluate every run of a sweep, then aggregate over its seeds."""
    from funnel_arm.experiments.aggregate import AGGREGATE_OUTPUTS, write_aggregate
    from funnel_arm.experiments.sweep import evaluate_runs

    t0 = time.time()
    for flag, used in (("--retrain", args.retrain), ("--agents", args.agents is not None), ("--policy", args.policy)):
        if used:
            raise ValueError(f"--runs: cannot be combined with {flag}")
    shield = (("--filter", args.filter), ("--residual", args.residual), ("--residual-bound", args.residual_bound))
    for flag, value in shield:
        if value is not None:
            raise ValueError(
                f"--runs: cannot be combined with {flag} (each run is evaluated as it was trained, behind the "
                "safety configuration of its ALGO+res/+filter directory)"
            )
    require_extra("stable_baselines3", "torch", "rliable", what="--runs")
    if not args.scenarios:
        raise ValueError(f"--scenarios: give at least one of {list(SCENARIO_ORDER)}")
    for sc in args.scenarios:
        check_scenario(sc, "--scenarios")
    seeds = {sc: scenario_seeds(sc, args.episodes_random, args.episodes_mismatch) for sc in args.scenarios}
    refs = ["funnel-lin"] if args.policies is None else list(args.policies)
    with StagedDir(args.out, outputs=AGGREGATE_OUTPUTS, command="funnel-arm compare --runs") as stage:
        evaluate_runs(args.runs, stage.path, seeds, args.dt, args.horizon, refs, workers=args.workers)
        files = ["runs.csv", "episodes.csv"]
        files += write_aggregate(stage.path / "runs.csv", stage.path, plots=not args.no_plots)
    print(f"wrote {', '.join(str(Path(args.out) / f) for f in files)} in {time.time() - t0:.0f} s")
    return 0


# -- CLI ---------------------------------------------------------------------------------------------
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``funnel-arm compare``."""
    parser.add_argument("--out", default="results", help="output directory (default results), replaced when complete")
    parser.add_argument("--retrain", action="store_true", help="train the shipped agents afresh first")
    parser.add_argument(
        "--episodes-random", type=int_at_least(1), default=100, help="held-out seeds of random (default 100)"
    )
    parser.add_argument(
        "--episodes-mismatch", type=int_at_least(1), default=20, help="held-out seeds of mismatch (default 20)"
    )
    parser.add_argument(
        "--dt", type=finite_float(0.0), default=0.01, help="control period of every policy (default 0.01 s)"
    )
    parser.add_argument("--policies", nargs="*", default=None, help="scripted policies (default: all)")
    parser.add_argument(
        "--policy",
        action="append",
        default=[],
        metavar="MODULE:FACTORY",
        help="also a user policy: package.module:factory (a callable taking the env's TaskSpec and returning an "
        "object with SB3's predict); repeatable",
    )
    parser.add_argument("--agents", nargs="*", default=None, help="saved agents .zip (default: train/agents/*.zip)")
    parser.add_argument("--scenarios", nargs="*", default=list(SCENARIO_ORDER), help="scenarios (default: all)")
    parser.add_argument("--horizon", type=finite_float(0.0), default=None, help="override every scenario's horizon (s)")
    parser.add_argument(
        "--retrain-timesteps", type=int_at_least(1), default=None, help="with --retrain: steps per agent (>= 1)"
    )
    parser.add_argument("--no-plots", action="store_true", help="skip the figures")
    parser.add_argument("--no-oracle", action="store_true", help="skip the oracle row and rms_over_oracle")
    parser.add_argument(
        "--solve-oracle", action="store_true", help="solve the oracle for seeds the shipped results lack (CasADi)"
    )
    parser.add_argument(
        "--runs",
        default=None,
        metavar="DIR",
        help="instead: evaluate every run of a funnel-arm sweep directory and aggregate over seeds (train.aggregate)",
    )
    parser.add_argument("--workers", type=int_at_least(0), default=None, help="with --runs: worker processes")
    add_shield_arguments(parser)


def run(args: argparse.Namespace) -> int:
    """``funnel-arm compare``."""
    from baselines import POLICIES, SLOW_POLICIES

    t0 = time.time()
    if args.runs is not None:
        return _run_runs(args)
    if args.retrain_timesteps is not None and not args.retrain:
        raise ValueError("--retrain-timesteps needs --retrain")
    default_policies = args.policies is None and not args.policy
    policies = [n for n in POLICIES if n not in SLOW_POLICIES] if args.policies is None else list(args.policies)
    policies += args.policy
    agents = args.agents if args.agents is not None else [str(a) for a in shipped_agents()]
    if agents:
        require_extra("stable_baselines3", "torch", what="saved agents (or --agents with none)")
    if args.retrain:
        require_extra("yaml", what="--retrain")
    if not args.scenarios:
        raise ValueError(f"--scenarios: give at least one of {list(SCENARIO_ORDER)}")
    for sc in args.scenarios:
        check_scenario(sc, "--scenarios")
    if not policies and not agents:
        raise ValueError("nothing to compare: --policies and --agents are both empty")
    if args.retrain:  # every agent file checked before the retraining (compare checks them again after it)
        for a in agents:
            resolve_policy(a, flag="--agents")
    if not args.no_plots:
        require_extra("matplotlib", what="the figures (or --no-plots)")
    safety = safety_from_args(args)
    stage = StagedDir(args.out, outputs=COMPARE_OUTPUTS, command="funnel-arm compare")
    try:
        if args.retrain:
            t1 = time.time()
            agents = retrain_agents([Path(a) for a in agents], stage.path, args.retrain_timesteps)
            print(f"retraining {len(agents)} agents took {time.time() - t1:.0f} s")
        rows = compare(
            stage,
            policies=None if default_policies else policies,
            agents=agents,
            scenarios=tuple(args.scenarios),
            episodes_random=args.episodes_random,
            episodes_mismatch=args.episodes_mismatch,
            dt=args.dt,
            horizon=args.horizon,
            plots=not args.no_plots,
            safety=safety or None,
            oracle=not args.no_oracle,
            solve_oracle=args.solve_oracle,
        )
    except BaseException:
        stage.discard()
        raise
    print(format_table(rows))
    out = Path(args.out)
    written = ["benchmark.csv", "benchmark.md", "episodes.csv"]
    if not args.no_plots:
        figs = ("paper_trajectories.png", "random_distribution.png", "paper_shield.png")
        written += [f for f in figs if (out / f).exists()]
    print(f"wrote {', '.join(str(out / f) for f in written)} in {time.time() - t0:.0f} s")
    return 0
