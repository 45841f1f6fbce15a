"""Solve time of the nonlinear MPC per control step, and of the oracle per episode.

Printed, from one run:

1. **MPC** (``make_policy("mpc", task)``, its defaults) on ``paper`` and on ``--episodes`` seeds of ``random``
   (the compare seeds ``2*10**6 + i``): the wall time of ``act`` per control step (median, p99, max),
   its CPU time (median), IPOPT's iterations per step (mean), the **real-time factor** (the control
   period over the median step time: above 1 means faster than real time) and the ratio of the median
   step time to controller (23)'s ``act`` in the same loop; success and RMS error of each episode.
2. **Oracle** (:func:`baselines.oracle.solve_oracle`) on ``paper`` and on the first ``--oracle-episodes``
   seeds of ``random``: the time to build the problem (once per episode length) and IPOPT's solve time
   per episode, against the episode's length.

Usage: ``python -m benchmarks.bench_mpc [--episodes 3] [--oracle-episodes 2]``. Wall times depend on the
load of the machine; the CPU times less so.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from funnel_env.numerics import describe

__all__ = ["time_mpc_episode", "time_oracle", "main"]

COMPARE_SEED_BASE = 2_000_000


def time_mpc_episode(scenario: str, seed: int) -> dict[str, float]:
    """One MPC episode: per-step wall and CPU times, iterations, (23)'s step time, success and RMS error."""
    from baselines import make_policy
    from funnel_env.env import FunnelArmEnv
    from funnel_env.metrics import EpisodeRecorder

    env = FunnelArmEnv(scenario)
    obs, _ = env.reset(seed=seed)
    mpc = make_policy("mpc", env.task)
    lin = make_policy("funnel-lin", env.task)
    rec = EpisodeRecorder(env.dt, env.horizon)
    wall, cpu, iters, t_lin = [], [], [], []
    while True:
        t0, c0 = time.perf_counter(), time.process_time()
        a = mpc.act(obs)
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
        iters.append(mpc.last_iterations)
        t1 = time.perf_counter()
        lin.act(obs)
        t_lin.append(time.perf_counter() - t1)
        obs, _, term, trunc, info = env.step(a)
        rec.add(info)
        if term or trunc:
            break
    s = rec.summary()
    w = np.array(wall)
    return {
        "dt": env.dt,
        "median": float(np.median(w)),
        "p99": float(np.percentile(w, 99)),
        "max": float(w.max()),
        "cpu_median": float(np.median(cpu)),
        "iterations": float(np.mean(iters)),
        "lin_median": float(np.median(t_lin)),
        "fallbacks": mpc.fallbacks,
        "success": s["success"],
        "rms_error": s["rms_error"],
    }


def time_oracle(scenario: str, seed: int) -> dict[str, float]:
    """One oracle solve: build time (0 when the problem of this length was built before), solve time, result."""
    from baselines.oracle import solve_oracle

    t0 = time.perf_counter()
    res = solve_oracle(scenario, seed)
    total = time.perf_counter() - t0
    return {
        "horizon": res.horizon,
        "solve": res.solve_time,
        "build_and_guess": total - res.solve_time,
        "iterations": res.iterations,
        "status": res.status,
        "rms_error": res.metrics["rms_error"],
    }


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print its table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=3, help="random seeds for the MPC (default 3)")
    parser.add_argument("--oracle-episodes", type=int, default=2, help="random seeds for the oracle (default 2)")
    args = parser.parse_args(argv)
    if args.episodes < 0 or args.oracle_episodes < 0:
        raise SystemExit("--episodes and --oracle-episodes must be >= 0")

    print(describe())
    print("MPC: wall time of act() per control step (ms)")
    print(f"{'episode':<16s} {'median':>7s} {'p99':>7s} {'max':>7s} {'cpu med':>7s} {'iters':>6s} {'RT factor':>9s} "
          f"{'x (23)':>7s} {'success':>7s} {'rms':>9s} {'fallbacks':>9s}")  # fmt: skip
    runs = [("paper", COMPARE_SEED_BASE)] + [("random", COMPARE_SEED_BASE + i) for i in range(args.episodes)]
    for sc, seed in runs:
        r = time_mpc_episode(sc, seed)
        print(
            f"{sc + ' ' + str(seed):<16s} {1e3 * r['median']:7.1f} {1e3 * r['p99']:7.1f} {1e3 * r['max']:7.1f} "
            f"{1e3 * r['cpu_median']:7.1f} {r['iterations']:6.1f} {r['dt'] / r['median']:9.3f} "
            f"{r['median'] / r['lin_median']:7.0f} {str(r['success']):>7s} {r['rms_error']:9.6f} {r['fallbacks']:9d}",
            flush=True,
        )
    print("\nOracle: seconds per episode")
    print(f"{'episode':<16s} {'horizon':>7s} {'build+guess':>11s} {'solve':>7s} {'iters':>6s} {'rms':>9s}  status")
    for sc, seed in [("paper", COMPARE_SEED_BASE)] + [
        ("random", COMPARE_SEED_BASE + i) for i in range(args.oracle_episodes)
    ]:
        r = time_oracle(sc, seed)
        print(
            f"{sc + ' ' + str(seed):<16s} {r['horizon']:7.1f} {r['build_and_guess']:11.1f} {r['solve']:7.1f} "
            f"{r['iterations']:6d} {r['rms_error']:9.6f}  {r['status']}",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
