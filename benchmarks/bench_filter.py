"""Cost of the predictive filter's look-ahead per control step, and what a random agent behind it achieves.

Printed, from one run:

1. **Cost** at ``N`` sub-environments (default 256) on ``random``: a uniformly random torque agent behind
   each filter of ``--filters`` (default ``predictive`` and ``robust``) for one episode; the time of the
   filter's batched ``certify`` per control step (mean over the episode, and at t = 0, where the window is
   longest) beside the time of one ``FunnelArmVectorEnv.step`` of the same ``N`` in the same loop, and
   their ratio (of wall-clock means, and of the process's CPU time, which a loaded machine disturbs
   less), and how often the search took (23)'s verdict from the look-ahead (``exit_counts``); the kernel
   (rows in lockstep, or ``--row-by-row``) and its threads (``--threads``) follow. With ``robust`` among
   ``--filters``, ``robust-single`` (its one-backup form) is timed beside it, and then both **paired**: in one
   loop, each on its own env with the same torques, alternating which goes first, so that the machine's load
   falls on both alike; printed: their ratio, the rows that needed a further backup, the torques each
   accepted and the ratio of CPU time per accepted torque.
2. **Random agent + predictive filter**: success on ``paper`` (one episode) and on ``random`` over the
   seeds ``--seed-base + i`` (default the compare seeds ``2*10**6 + i``, 100 of them), with the fraction
   of steps on which the filter replaced the torque, the steps whose applied torque was not verified,
   and funnel-lin alone on the same seeds.
3. ``long``: where (23) alone and the random agent behind the filter first leave the funnel.
4. With ``--residual-check``: (23) plus a uniformly random residual in [-r_max, r_max] on the same seeds.

Usage: ``python -m benchmarks.bench_filter [--n 256] [--episodes 100] [--seed-base S] [--backend auto]
[--window W] [--search M] [--filters predictive robust] [--threads T] [--row-by-row]``.
The agent's actions come from ``numpy.random.default_rng(--agent-seed)``.
"""

from __future__ import annotations

import argparse
import sys
import time
from typing import Any

import numpy as np

from funnel_env.numerics import describe

__all__ = ["time_filter", "random_agent", "main"]

COMPARE_SEED_BASE = 2_000_000


def time_filter(
    n: int,
    backend: str = "auto",
    window: int | None = None,
    agent_seed: int = 0,
    search: int | None = None,
    name: str = "predictive",
    scenario: str = "random",
    threads: int | None = None,
    lockstep: bool = True,
) -> dict[str, float]:
    """Seconds per control step of the filter ``name`` and of the vector env at ``n`` sub-envs (one episode).

    ``threads``: of the look-ahead (default: ``FUNNEL_ARM_FILTER_THREADS``, else 1); ``lockstep = False``:
    the row-by-row kernel (the same decisions) instead of the rows in lockstep.
    """
    from baselines.safety import make_filter
    from baselines.safety.lookahead import resolve_threads
    from funnel_env.vector import FunnelArmVectorEnv

    venv = FunnelArmVectorEnv(n, scenario=scenario)
    extra = {} if search is None else {"search": search}
    filt = make_filter(name, venv.task, window=window, backend=backend, **extra)
    if threads is not None:
        filt.loop.threads = resolve_threads(threads)
    filt.loop.lockstep = bool(lockstep)
    obs, _ = venv.reset(seed=COMPARE_SEED_BASE)
    filt.certify(obs, np.zeros((n, 1)))  # compile the look-ahead and the env's step
    if hasattr(filt, "search_torques"):  # and the search (its first use would fall in the timed loop)
        filt.search_torques(obs[:2], np.zeros(2))
    venv.step(np.zeros((n, 1)))
    obs, _ = venv.reset(seed=COMPARE_SEED_BASE)
    rng = np.random.default_rng(agent_seed)
    t_filter, t_env, first = [], [], None
    cpu_filter = cpu_env = 0.0
    for _ in range(venv.n_steps):
        a = rng.uniform(-venv.u_max, venv.u_max, (n, 1))
        c0, t0 = time.process_time(), time.perf_counter()
        act, _ = filt.certify(obs, a)
        c1, t1 = time.process_time(), time.perf_counter()
        obs, *_ = venv.step(act)
        c2, t2 = time.process_time(), time.perf_counter()
        t_filter.append(t1 - t0)
        t_env.append(t2 - t1)
        cpu_filter += c1 - c0
        cpu_env += c2 - c1
        if first is None:
            first = t1 - t0
    return {
        "n": n,
        "backend": filt.loop.backend,
        "filter_mean": float(np.mean(t_filter)),
        "filter_t0": float(first),
        "env_mean": float(np.mean(t_env)),
        "env_median": float(np.median(t_env)),
        "cpu_ratio": cpu_filter / cpu_env,
        "cpu_filter": cpu_filter,
        "exits": dict(getattr(filt, "exit_counts", {})),
        "threads": filt.loop.threads,
        "kernel": "lockstep" if filt.loop.lockstep else "row by row",
    }


def time_pair(
    n: int,
    names: tuple[str, str] = ("robust-single", "robust"),
    backend: str = "auto",
    agent_seed: int = 0,
    scenario: str = "random",
) -> dict[str, Any]:
    """The filters ``names`` timed in one loop, each on its own vector env of ``n`` sub-envs (the same seeds and
    the same random torques): per control step one call of each, so that the machine's load varies for both
    alike. Returns per name the mean ms per step and the CPU seconds, and the exit counts."""
    from baselines.safety import make_filter
    from funnel_env.vector import FunnelArmVectorEnv

    envs = [FunnelArmVectorEnv(n, scenario=scenario) for _ in names]
    filts = [make_filter(name, e.task, backend=backend) for name, e in zip(names, envs, strict=True)]
    obs = []
    for e, f in zip(envs, filts, strict=True):
        o, _ = e.reset(seed=COMPARE_SEED_BASE)
        f.certify(o, np.zeros((n, 1)))  # compile and warm up
        f.search_torques(o[:2], np.zeros(2))
        o, _ = e.reset(seed=COMPARE_SEED_BASE)
        obs.append(o)
    for f in filts:
        for key in f.exit_counts:
            f.exit_counts[key] = 0
    rng = np.random.default_rng(agent_seed)
    wall, cpu, accepted = np.zeros(len(names)), np.zeros(len(names)), np.zeros(len(names), np.int64)
    steps = envs[0].n_steps
    for j in range(steps):
        a = rng.uniform(-envs[0].u_max, envs[0].u_max, (n, 1))
        for i in range(len(names)) if j % 2 == 0 else reversed(range(len(names))):  # alternate who goes first
            c0, t0 = time.process_time(), time.perf_counter()
            act, intervened = filts[i].certify(obs[i], a)
            cpu[i] += time.process_time() - c0
            wall[i] += time.perf_counter() - t0
            accepted[i] += int((~intervened).sum())
            obs[i], *_ = envs[i].step(act)
    return {
        name: {
            "ms": 1e3 * wall[i] / steps,
            "cpu": cpu[i],
            "exits": dict(filts[i].exit_counts),
            "accepted": int(accepted[i]),
            "rows": steps * n,
        }
        for i, name in enumerate(names)
    }


def random_agent(
    scenario: str,
    seeds: list[int],
    filter_name: str | None = "predictive",
    residual: str | None = None,
    agent_seed: int = 0,
    **kwargs: Any,
) -> dict[str, Any]:
    """A uniformly random agent (torques in [-u_max, u_max] or residuals in [-1, 1]) behind a shield, per seed."""
    from baselines.safety.wrappers import SafeVectorEnv
    from funnel_env.vector import FunnelArmVectorEnv

    n = len(seeds)
    venv = SafeVectorEnv(FunnelArmVectorEnv(n, scenario=scenario), residual=residual, filter_name=filter_name, **kwargs)
    task = venv.shield.task
    obs, _ = venv.reset(seed=seeds)
    rng = np.random.default_rng(agent_seed)
    ok, alive = np.ones(n, bool), np.ones(n, bool)
    t_fail = np.full(n, np.nan)
    steps = inter = unverified = 0
    corr = 0.0
    for _ in range(round(task.horizon / task.dt)):
        a = rng.uniform(-1.0, 1.0, (n, 1)) * (1.0 if residual else task.u_max)
        obs, _, term, trunc, info = venv.step(a)
        bad = alive & ((info["funnel_ratio"] >= 1.0) | (info["beta_margin"] <= 0.0))
        t_fail[bad & ok] = info["t"][bad & ok]
        ok &= ~bad
        steps += int(alive.sum())
        inter += int((alive & info["intervened"]).sum())
        corr += float(np.abs(info["u_applied"] - info["u_agent"])[alive].sum())
        if "filter_verified" in info:
            unverified += int((alive & ~info["filter_verified"]).sum())
        alive &= ~(term | trunc)
    return {
        "success": int(ok.sum()),
        "episodes": n,
        "failed": [(s, float(t)) for s, o, t in zip(seeds, ok, t_fail, strict=True) if not o],
        "intervention_fraction": inter / max(steps, 1),
        "mean_correction": corr / max(steps, 1),
        "unverified_steps": unverified,
        "steps": steps,
    }


def _funnel_lin(scenario: str, seeds: list[int]) -> dict[str, Any]:
    from baselines import make_policy
    from funnel_env.vector import FunnelArmVectorEnv

    n = len(seeds)
    venv = FunnelArmVectorEnv(n, scenario=scenario)
    pol = make_policy("funnel-lin", venv.task)
    obs, _ = venv.reset(seed=seeds)
    ok, alive, t_fail = np.ones(n, bool), np.ones(n, bool), np.full(n, np.nan)
    for _ in range(venv.n_steps):
        obs, _, term, trunc, info = venv.step(pol.act(obs))
        bad = alive & ((info["funnel_ratio"] >= 1.0) | (info["beta_margin"] <= 0.0))
        t_fail[bad & ok] = info["t"][bad & ok]
        ok &= ~bad
        alive &= ~(term | trunc)
    failed = [(s, float(t)) for s, o, t in zip(seeds, ok, t_fail, strict=True) if not o]
    return {"success": int(ok.sum()), "episodes": n, "failed": failed}


def main(argv: list[str] | None = None) -> int:
    """Run the measurements and print them."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=256, help="sub-environments for the cost (default 256)")
    p.add_argument("--episodes", type=int, default=100, help="random seeds 2e6 + i (default 100)")
    p.add_argument("--backend", default="auto", help="auto, numba or numpy")
    p.add_argument("--window", type=int, default=None, help="look-ahead window in steps (default: to the horizon)")
    p.add_argument("--agent-seed", type=int, default=0)
    p.add_argument(
        "--seed-base",
        type=int,
        default=COMPARE_SEED_BASE,
        help="first seed of the random episodes (default 2000000, the compare seeds)",
    )
    p.add_argument(
        "--search",
        type=int,
        default=None,
        help="grid torques of the filter's search (default the filter's; 0: (23) without search)",
    )
    p.add_argument("--residual-check", action="store_true", help="also (23) + a random residual in [-2, 2] N m")
    p.add_argument("--filters", nargs="+", default=["predictive", "robust"], help="filters whose cost is timed")
    p.add_argument(
        "--threads",
        type=int,
        default=None,
        help="threads of the look-ahead (default: FUNNEL_ARM_FILTER_THREADS, else 1)",
    )
    p.add_argument(
        "--row-by-row",
        action="store_true",
        help="time the row-by-row kernel (the same decisions) instead of the rows in lockstep",
    )
    p.add_argument("--skip-cost", action="store_true")
    args = p.parse_args(argv)
    kw: dict[str, Any] = {"backend": args.backend, "window": args.window}
    if args.search is not None:
        kw["search"] = args.search
    print(describe())
    targets = {"predictive": 15, "robust": 30}
    names = list(args.filters)
    if "robust" in names and "robust-single" not in names:  # the one-backup filter beside it, for the ratio
        names.insert(names.index("robust"), "robust-single")
    means: dict[str, float] = {}
    cpus: dict[str, float] = {}
    for name in names if not args.skip_cost else ():
        c = time_filter(
            args.n,
            args.backend,
            args.window,
            args.agent_seed,
            kw.get("search"),
            name,
            threads=args.threads,
            lockstep=not args.row_by_row,
        )
        target = f"; target <= {targets[name]}x" if name in targets else ""
        print(
            f"cost at N = {c['n']} ({c['backend']}, window {args.window or 'to the horizon'}) of the {name} "
            f"filter: {c['filter_mean'] * 1e3:.2f} ms per control step (mean over a random episode), "
            f"{c['filter_t0'] * 1e3:.2f} ms at t = 0; one vector-env step {c['env_mean'] * 1e3:.3f} ms "
            f"(median {c['env_median'] * 1e3:.3f} ms) "
            f"(filter / env step = {c['filter_mean'] / c['env_mean']:.0f}x{target}); in CPU time "
            f"{c['cpu_ratio']:.0f}x (steadier on a loaded machine); {c['kernel']}, "
            f"{c['threads']} thread(s)"
        )
        means[name], cpus[name] = c["filter_mean"], c["cpu_filter"]
        e = c["exits"]
        if "further_rows" in e:
            per = ", ".join(f"{k.split(':', 1)[1]} {v}" for k, v in e.items() if k.startswith("certified:"))
            app = ", ".join(f"{k.split(':', 1)[1]} {v}" for k, v in e.items() if k.startswith("applied:"))
            print(
                f"  {name}: {e['further_rows']} of {e['rows']} row checks needed a further backup; the agent's "
                f"torque certified by {per}; a backup's own torque applied (verified) {app}"
            )
        if name == "robust" and "robust-single" in means:
            print(
                f"  robust / robust-single (one backup, (23)) in the same run: "
                f"{means['robust'] / means['robust-single']:.2f}x per control step (wall clock), "
                f"{cpus['robust'] / cpus['robust-single']:.2f}x in CPU time"
            )
        if e:
            print(
                f"  {name}: {e['rows']} row checks (with the warm-up call), {e['searched']} searched; "
                f"{e['search_known']} of the searches took (23)'s verdict from the look-ahead instead of "
                f"simulating it again"
            )
    if "robust" in names and not args.skip_cost:
        pr = time_pair(args.n, backend=args.backend, agent_seed=args.agent_seed)
        one, two = pr["robust-single"], pr["robust"]
        print(
            f"paired (one loop, N = {args.n}, `random`, the same random torques): robust-single "
            f"{one['ms']:.2f} ms, robust {two['ms']:.2f} ms per control step; robust / robust-single = "
            f"{two['ms'] / one['ms']:.2f}x wall clock, {two['cpu'] / one['cpu']:.2f}x CPU time; "
            f"{two['exits']['further_rows']} of {two['exits']['rows']} rows needed a further backup"
        )
        per = (two["cpu"] / two["accepted"]) / (one["cpu"] / one["accepted"])
        print(
            f"  accepted torques (each checked to the horizon on every model): robust {two['accepted']} "
            f"({100 * two['accepted'] / two['rows']:.0f} %), robust-single {one['accepted']} "
            f"({100 * one['accepted'] / one['rows']:.0f} %); CPU time per accepted torque robust / robust-single "
            f"= {per:.2f}x"
        )
    seeds = [args.seed_base + i for i in range(args.episodes)]
    for scenario, sd in (("paper", [COMPARE_SEED_BASE]), ("random", seeds)) if seeds else ():
        r = random_agent(scenario, sd, agent_seed=args.agent_seed, **kw)
        base = _funnel_lin(scenario, sd)
        print(
            f"{scenario}: random agent + predictive filter {r['success']}/{r['episodes']} "
            f"(funnel-lin alone {base['success']}/{base['episodes']}); filter intervened on "
            f"{100 * r['intervention_fraction']:.1f} % of the steps, mean correction {r['mean_correction']:.3f} "
            f"N m, applied torque unverified on {r['unverified_steps']} of {r['steps']} steps; failed "
            f"{r['failed']} (funnel-lin: {base['failed']})"
        )
    r = random_agent("long", [COMPARE_SEED_BASE], agent_seed=args.agent_seed, **kw)
    base = _funnel_lin("long", [COMPARE_SEED_BASE])
    print(
        f"long: funnel-lin alone leaves at {base['failed']}; random agent + predictive filter "
        f"{r['success']}/1, first exit {r['failed']}, intervened {100 * r['intervention_fraction']:.1f} %, "
        f"unverified {r['unverified_steps']} of {r['steps']} steps"
    )
    if args.residual_check and seeds:
        r = random_agent(
            "random", seeds, filter_name=None, residual="funnel-lin", residual_bound=2.0, agent_seed=args.agent_seed
        )
        print(
            f"random: funnel-lin + uniform random residual in [-2, 2] N m: {r['success']}/{r['episodes']}, "
            f"failed {r['failed']}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
