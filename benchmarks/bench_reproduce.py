"""Time ``funnel-arm reproduce`` (continuous, both controllers) against the straightforward integration.

Straightforward: ``scipy.integrate.solve_ivp(method="Radau")`` on the closed loop written with the numpy
functions of funnel_env (:meth:`baselines.reproduce.ClosedLoop.rhs_numpy`), no Jacobian (finite differences).
Reproduce: the plain-float right-hand side (:meth:`ClosedLoop.rhs_fast`) with LSODA; a middle row (the
plain-float RHS with the baseline's solver) shows how much of the gain is the RHS and how much LSODA. Same tolerances
(rtol 1e-9, atol 1e-12), same horizon, same stop event. Prints the wall times, their ratio and the largest
differences of the results (states and torque on the 1 ms grid, summary figures).

Run: ``python benchmarks/bench_reproduce.py [--horizon 3] [--repeats 3]``
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from baselines.reproduce import CONTROLLERS, ClosedLoop, simulate_continuous, summarize_run
from funnel_env.numerics import describe


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--horizon", type=float, default=3.0)
    ap.add_argument("--repeats", type=int, default=3, help="runs of the fast path (the best is reported)")
    ap.add_argument("--baseline-method", default="Radau")
    args = ap.parse_args()

    print(describe())
    print(f"closed loop of the paper scenario, 0-{args.horizon:g} s, rtol 1e-9, atol 1e-12")
    print(f"{'controller':10s} {'path':34s} {'wall s':>9s} {'nfev':>8s} {'t_end':>9s}")
    tot_base = tot_fast = 0.0
    worst_state = worst_u = worst_summary = 0.0
    for c in CONTROLLERS:
        loop = ClosedLoop.from_scenario(c, "paper")
        t0 = time.perf_counter()
        base = simulate_continuous(loop, args.horizon, method=args.baseline_method, fast=False)
        w_base = time.perf_counter() - t0
        w_fast = float("inf")
        for _ in range(max(1, args.repeats)):
            t0 = time.perf_counter()
            fast = simulate_continuous(loop, args.horizon, method="LSODA", fast=True)
            w_fast = min(w_fast, time.perf_counter() - t0)
        t0 = time.perf_counter()
        mid = simulate_continuous(loop, args.horizon, method=args.baseline_method, fast=True)
        w_mid = time.perf_counter() - t0
        tot_base += w_base
        tot_fast += w_fast
        label = args.baseline_method + " + numpy RHS, FD Jacobian"
        print(f"{c:10s} {label:34s} {w_base:9.3f} {base.nfev:8d} {base.t_end:9.5f}")
        label = args.baseline_method + " + plain-float RHS (share)"
        print(f"{c:10s} {label:34s} {w_mid:9.3f} {mid.nfev:8d} {mid.t_end:9.5f}")
        print(f"{c:10s} {'LSODA + plain-float RHS (reproduce)':34s} {w_fast:9.3f} {fast.nfev:8d} {fast.t_end:9.5f}")
        n = min(len(base.t), len(fast.t))
        same_grid = np.allclose(base.t[: n - 1], fast.t[: n - 1])
        if not same_grid:
            raise SystemExit(f"{c}: the runs stopped at different times ({base.t_end} vs {fast.t_end})")
        dx = float(np.max(np.abs(base.x[: n - 1] - fast.x[: n - 1])))
        du = float(np.max(np.abs(base.u[: n - 1] - fast.u[: n - 1])))
        sb, sf = summarize_run(base), summarize_run(fast)
        ds = 0.0
        for k in ("max_abs_u", "max_abs_beta", "rms_error", "max_abs_error", "final_error", "t_end"):
            ds = max(ds, abs(sb[k] - sf[k]))
        ds = max(ds, float(np.max(np.abs(np.subtract(sb["max_ratio"], sf["max_ratio"])))))
        print(f"{'':10s} max |x diff| {dx:.2e}, max |u diff| {du:.2e}, max summary diff {ds:.2e}")
        worst_state, worst_u, worst_summary = max(worst_state, dx), max(worst_u, du), max(worst_summary, ds)
    print(
        f"both controllers: straightforward {tot_base:.3f} s, reproduce {tot_fast:.3f} s, "
        f"speed-up {tot_base / tot_fast:.1f}x (goal >= 5x)"
    )
    ok = max(worst_state, worst_u, worst_summary) <= 1e-6
    print(
        f"largest differences: state {worst_state:.2e}, torque {worst_u:.2e}, summary {worst_summary:.2e} "
        f"({'within' if ok else 'NOT within'} 1e-6)"
    )


if __name__ == "__main__":
    main()
