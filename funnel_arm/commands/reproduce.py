"""``funnel-arm reproduce``: the paper's case study with controllers (23) and (24) (:mod:`baselines.reproduce`)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from baselines.funnel import GAIN_CAP
from baselines.reproduce import (
    CONTROLLERS,
    SAMPLED_CONTROLLERS,
    SUMMARY_KEYS,
    ClosedLoop,
    Run,
    output_funnel_exit,
    simulate_continuous,
    simulate_sampled,
    summarize_run,
)
from funnel_arm.plots import plot_runs
from funnel_env.numerics import NUMERICS_FILE
from funnel_env.scenarios import SCENARIOS, get_scenario

__all__ = ["add_arguments", "run"]


SOLVE_IVP_METHODS = ("LSODA", "Radau", "BDF", "RK45", "RK23", "DOP853")
"""The ``scipy.integrate.solve_ivp`` methods that ``--method`` accepts."""


REPRODUCE_OUTPUTS = ("fig*.png", "summary.json", NUMERICS_FILE)
"""What ``funnel-arm reproduce --out DIR`` writes."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``funnel-arm reproduce``."""
    from funnel_arm.commands.argtypes import finite_float, int_at_least

    parser.add_argument("--mode", choices=("continuous", "sampled"), default="continuous")
    parser.add_argument(
        "--dt",
        type=finite_float(0.0),
        default=1e-3,
        help="control period of --mode sampled (s, the horizon a multiple of it), default 1e-3",
    )
    parser.add_argument("--horizon", type=finite_float(0.0), default=None, help="end time (s); default: the scenario's")
    parser.add_argument("--scenario", choices=sorted(SCENARIOS), default="paper")
    parser.add_argument("--seed", type=int_at_least(0), default=0, help="episode seed (for random/mismatch), >= 0")
    parser.add_argument(
        "--controllers", default="lin,hg", help="comma-separated subset of lin,hg (sampled mode also: naive,lqr)"
    )
    parser.add_argument("--rhs", choices=("fast", "numpy"), default="fast", help="continuous: right-hand side")
    parser.add_argument(
        "--method", choices=SOLVE_IVP_METHODS, default="LSODA", help="continuous: solve_ivp method (default LSODA)"
    )
    parser.add_argument("--rtol", type=finite_float(0.0), default=1e-9, help="continuous: relative tolerance")
    parser.add_argument("--atol", type=finite_float(0.0), default=1e-12, help="continuous: absolute tolerance")
    parser.add_argument("--u-max", type=finite_float(0.0), default=5.0, help="sampled: torque bound of the env (> 0)")
    parser.add_argument(
        "--gain-cap", type=finite_float(1.0), default=GAIN_CAP, help="cap of the funnel gains k_i, > 1 (default 1e3)"
    )
    parser.add_argument("--out", type=Path, default=None, help="directory for the PNG figures and summary.json")


def run(args: argparse.Namespace) -> int:
    """Run ``funnel-arm reproduce``; prints the summary table.

    Every flag is checked before any work (a ValueError naming it); ``--out`` is written in a temporary
    directory beside it and moved into place when complete.
    """
    from funnel_env.extras import require_extra
    from runner.files import StagedDir

    ctrls = [c.strip() for c in args.controllers.split(",") if c.strip()]
    allowed = CONTROLLERS if args.mode == "continuous" else SAMPLED_CONTROLLERS
    bad = [c for c in ctrls if c not in allowed]
    if bad or not ctrls or len(set(ctrls)) != len(ctrls):
        raise ValueError(
            f"--controllers must be a comma-separated subset of {','.join(allowed)} in {args.mode} mode "
            f"(each once), got {args.controllers!r}"
        )
    horizon = args.horizon if args.horizon is not None else get_scenario(args.scenario).horizon
    if args.mode == "sampled":  # the env's own checks (horizon a multiple of dt), before any work
        from funnel_env.env import FunnelArmEnv

        try:
            FunnelArmEnv(args.scenario, dt=args.dt, horizon=horizon, u_max=args.u_max).close()
        except ValueError as exc:
            raise ValueError(f"--dt {args.dt:g}, --horizon {horizon:g}, --u-max {args.u_max:g}: {exc}") from None
    stage = None
    if args.out is not None:
        stage = StagedDir(args.out, outputs=REPRODUCE_OUTPUTS, command="funnel-arm reproduce")
    try:
        if stage is not None:
            require_extra("matplotlib", what="the figures of --out")
        runs: dict[str, Run] = {}
        for c in ctrls:
            if args.mode == "continuous":
                loop = ClosedLoop.from_scenario(c, args.scenario, args.seed, gain_cap=args.gain_cap)
                runs[c] = simulate_continuous(
                    loop, horizon, method=args.method, fast=args.rhs == "fast", rtol=args.rtol, atol=args.atol
                )
            else:
                runs[c] = simulate_sampled(c, args.scenario, horizon, args.dt, args.seed, args.u_max, args.gain_cap)
        summary = {c: summarize_run(r) for c, r in runs.items()}
        how = f"{args.mode}" + (f", dt = {args.dt} s" if args.mode == "sampled" else f", {args.method}/{args.rhs}")
        print(f"funnel-arm reproduce: scenario {args.scenario}, 0-{horizon:g} s, {how}")
        extra = {c: {"output_funnel_left": output_funnel_exit(r)} for c, r in runs.items()}
        print(_table(summary, extra))
        for c, r in runs.items():
            if r.extra.get("status", 0) < 0:
                print(f"{c}: the solver gave up at t = {r.t_end:.6g} s: {r.extra['message']}")
        if stage is not None:
            paths = plot_runs(runs, stage.path, f"{args.scenario}, 0-{horizon:g} s, {how}")
            (stage.path / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
            stage.commit()
            out = stage.out
            print("wrote", ", ".join(str(out / p.name) for p in [*paths, out / "summary.json"]))
    finally:
        if stage is not None:
            stage.discard()
    return 0


def _table(summary: dict[str, dict[str, Any]], extra: dict[str, dict[str, Any]] | None = None) -> str:
    names = list(summary)
    rows = {n: {**summary[n], **(extra or {}).get(n, {})} for n in names}
    keys = list(SUMMARY_KEYS) + [k for k in next(iter((extra or {names[0]: {}}).values()))]
    lines = [f"{'':22s}" + "".join(f"{n:>26s}" for n in names)]
    for k in keys:
        cells = []
        for n in names:
            v = rows[n][k]
            if isinstance(v, list):
                cells.append(" ".join("-" if x is None else f"{x:.4g}" for x in v))
            elif isinstance(v, float):
                cells.append(f"{v:.6g}")
            else:
                cells.append(str(v))
        lines.append(f"{k:22s}" + "".join(f"{c:>26s}" for c in cells))
    return "\n".join(lines)
