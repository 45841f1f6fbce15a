"""CPU time of the MPCs per control step, their build times, and the oracle's solve time per episode.

Printed, from one run (one thread):

1. **Per control step**, on ``paper`` and on ``--episodes`` seeds of ``random`` (the compare seeds
   ``2*10**6 + i``), for the real-time MPC (``make_policy("mpc", task)``, its defaults), the IPOPT
   reference (``solver="ipopt"``), the real-time MPC on the reference's grid (``interval=0.01``) and the
   funnel MPC (``mpc-funnel``): the CPU time of ``act`` per step (median, p99, max; ``time.process_time``),
   the same over the steps that solve (the others apply the plan's torque), the wall time (median), SQP or
   IPOPT iterations per step
   (mean), the real-time factor (the control period over the median CPU time: above 1 is faster than
   real time), success, RMS error and solver fallbacks of each episode; then the ratios of IPOPT's and the
   10 ms grid's median per solve to the default real-time MPC's on the same episodes.
2. ``--build``: the time to build the real-time MPC (``MPCPolicy(task)``) in a fresh process with an
   empty cache directory (the C compiler included) and then in another fresh process from that cache,
   for ``mpc`` and ``mpc-funnel``; the whole process time beside it.
3. **Oracle** (:func:`baselines.oracle.solve_oracle`) on ``paper`` and on the first ``--oracle-episodes``
   seeds of ``random``: the time to build the problem (once per episode length) and IPOPT's solve time.

Usage: ``python -m benchmarks.bench_mpc [--episodes 3] [--oracle-episodes 0] [--build] [--skip-ipopt]``.
CPU times depend less on the machine's load than wall times do.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from funnel_env.numerics import describe  # noqa: E402

__all__ = ["time_mpc_episode", "time_build", "time_oracle", "main"]

COMPARE_SEED_BASE = 2_000_000

VARIANTS = {
    "mpc": ("mpc", {}),
    "mpc ipopt": ("mpc", {"solver": "ipopt"}),
    "mpc 10 ms": ("mpc", {"interval": 0.01}),
    "mpc-funnel": ("mpc-funnel", {}),
}
"""Row label -> (policy name, keyword arguments)."""


def time_mpc_episode(scenario: str, seed: int, name: str = "mpc", **kwargs) -> dict[str, float]:
    """One episode of the MPC ``name``: per-step CPU and wall times, iterations, success and RMS error."""
    from baselines import make_policy
    from funnel_env.env import FunnelArmEnv
    from funnel_env.metrics import EpisodeRecorder

    env = FunnelArmEnv(scenario)
    obs, _ = env.reset(seed=seed)
    mpc = make_policy(name, env.task, **kwargs)
    rec = EpisodeRecorder(env.dt, env.horizon)
    wall, cpu, iters, solved = [], [], [], []
    while True:
        t0, c0 = time.perf_counter(), time.process_time()
        a = mpc.act(obs)
        cpu.append(time.process_time() - c0)
        wall.append(time.perf_counter() - t0)
        held = str(mpc.diagnostics.get("status", [""])[0]) == "held"
        solved.append(not held)
        if not held:
            iters.append(mpc.last_iterations)
        obs, _, term, trunc, info = env.step(a)
        rec.add(info)
        if term or trunc:
            break
    s = rec.summary()
    c = np.array(cpu)
    cs = c[np.array(solved)]
    return {
        "dt": env.dt,
        "median": float(np.median(c)),
        "p99": float(np.percentile(c, 99)),
        "solve_median": float(np.median(cs)),
        "solve_p99": float(np.percentile(cs, 99)),
        "max": float(c.max()),
        "wall_median": float(np.median(wall)),
        "iterations": float(np.mean(iters)),
        "fallbacks": mpc.fallbacks,
        "success": s["success"],
        "rms_error": s["rms_error"],
    }


_BUILD = """
import time
t0 = time.perf_counter()
from baselines import make_policy
from funnel_env.env import FunnelArmEnv
task = FunnelArmEnv("paper").task
t1 = time.perf_counter()
pi = make_policy({name!r}, task)
print(time.perf_counter() - t1, pi.build)
"""


def time_build(name: str, cache: str) -> tuple[float, float, str]:
    """Build the MPC ``name`` in a fresh process with the cache ``cache``: (build s, process s, how built)."""
    env = {**os.environ, "FUNNEL_ARM_CACHE_DIR": cache, "OMP_NUM_THREADS": "1"}
    t0 = time.perf_counter()
    out = subprocess.run(
        [sys.executable, "-c", _BUILD.format(name=name)], env=env, check=True, capture_output=True, text=True
    ).stdout.split()
    return float(out[-2]), time.perf_counter() - t0, out[-1]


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
    """Run the benchmark and print its tables."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=3, help="random seeds for the MPCs (default 3)")
    parser.add_argument(
        "--oracle-episodes", type=int, default=0, help="the oracle on paper and N random seeds (default 0: none)"
    )
    parser.add_argument("--build", action="store_true", help="also time the first build and a cached start")
    parser.add_argument("--skip-ipopt", action="store_true", help="leave out the IPOPT reference")
    args = parser.parse_args(argv)
    if args.episodes < 0 or args.oracle_episodes < 0:
        raise SystemExit("--episodes and --oracle-episodes must be >= 0")

    print(describe())
    if args.build:
        print("Build of the real-time MPC (fresh processes; s)")
        print(f"{'policy':<12s} {'cache':<8s} {'build':>7s} {'process':>8s}  how")
        with tempfile.TemporaryDirectory(prefix="bench-mpc-cache-") as cache:
            for name in ("mpc", "mpc-funnel"):
                for label in ("empty", "warm"):
                    b, p, how = time_build(name, cache)
                    print(f"{name:<12s} {label:<8s} {b:7.2f} {p:8.2f}  {how}", flush=True)
        print()

    variants = {k: v for k, v in VARIANTS.items() if not (args.skip_ipopt and k == "mpc ipopt")}
    runs = [("paper", COMPARE_SEED_BASE)] + [("random", COMPARE_SEED_BASE + i) for i in range(args.episodes)]
    print("CPU time of act() per control step (ms, one thread)")
    print(
        f"{'policy':<11s} {'episode':<15s} {'median':>7s} {'p99':>7s} {'max':>7s} {'solve med':>9s} "
        f"{'solve p99':>9s} {'wall med':>8s} {'iters':>6s} {'RT factor':>9s} {'success':>7s} {'rms':>9s} "
        f"{'fallbacks':>9s}"
    )
    med: dict[str, list[float]] = {k: [] for k in variants}
    for label, (name, kw) in variants.items():
        for sc, seed in runs:
            r = time_mpc_episode(sc, seed, name, **kw)
            med[label].append(r["solve_median"])
            print(
                f"{label:<11s} {sc + ' ' + str(seed):<15s} {1e3 * r['median']:7.3f} {1e3 * r['p99']:7.3f} "
                f"{1e3 * r['max']:7.1f} {1e3 * r['solve_median']:9.3f} {1e3 * r['solve_p99']:9.3f} "
                f"{1e3 * r['wall_median']:8.3f} {r['iterations']:6.1f} "
                f"{r['dt'] / r['median']:9.1f} {str(r['success']):>7s} {r['rms_error']:9.6f} {r['fallbacks']:9d}",
                flush=True,
            )
    if "mpc ipopt" in med and med["mpc"]:
        ratio = np.array(med["mpc ipopt"]) / np.array(med["mpc"])
        print(
            f"\nIPOPT's median CPU per solve over the real-time MPC's, per episode: "
            f"{', '.join(f'{x:.1f}' for x in ratio)}"
        )
    if "mpc 10 ms" in med and med["mpc"]:
        ratio = np.array(med["mpc 10 ms"]) / np.array(med["mpc"])
        print(
            f"The 10 ms grid's median CPU per solve over the default's, per episode: "
            f"{', '.join(f'{x:.1f}' for x in ratio)}"
        )

    if args.oracle_episodes:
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
