"""Figures of the studies (matplotlib, the ``plots`` extra): every plot of ``funnel-arm`` is drawn here.

The studies (:mod:`funnel_arm.experiments`) do not draw: they take a ``figures`` callback, and the commands
pass the matching one of this module (:func:`compare_figures`, :func:`robustness_figures`,
:func:`aggregate_figures`), which writes its PNG files into the study's output directory and returns
their names.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from baselines.reproduce import CONTROLLERS, Run
from funnel_arm.experiments.aggregate import CURVE_METRICS, REFERENCE
from funnel_arm.experiments.robustness import CRITERIA
from funnel_env.dynamics import BETA_COS_BOUND
from runner.rollout import EpisodeBatch

__all__ = [
    "plot_runs",
    "compare_figures",
    "plot_paper",
    "plot_shield",
    "plot_random",
    "plot_realtime",
    "robustness_figures",
    "plot_criteria",
    "plot_maps",
    "aggregate_figures",
    "plot_intervals",
    "plot_improvement",
    "plot_profiles",
    "plot_curves",
    "write_animation",
]


def plot_runs(runs: dict[str, Run], out: Path, title: str = "") -> list[Path]:
    """Write Figs. 4a, 4b, 4c and 5 of the paper as PNG files into ``out``; returns their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    style = {"lin": ("C0", "-"), "hg": ("C3", "--"), "naive": ("C2", "-."), "lqr": ("C1", ":")}
    paths = []

    def finish(fig: Any, ax: Any, name: str, ylabel: str) -> None:
        ax.set_xlabel("t in s")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        n_items = len(ax.get_legend_handles_labels()[0])
        ax.legend(loc="best", fontsize=7 if n_items > 5 else 8, ncol=2 if n_items > 5 else 1)
        if title:
            ax.set_title(title, fontsize=9)
        fig.tight_layout()
        path = out / name
        fig.savefig(path, dpi=90)
        plt.close(fig)
        paths.append(path)

    any_run = next(iter(runs.values()))
    fig, ax = plt.subplots(figsize=(6, 3.4))
    new_output = {n: r for n, r in runs.items() if n in CONTROLLERS}  # e0 of (20) exists for (23), (24) only
    emax = max([float(np.max(np.abs(r.e0))) for r in new_output.values()] or [0.5])
    for name, r in new_output.items():
        col, ls = style[name]
        ax.plot(r.t, r.e0, color=col, ls=ls, label=f"$e_0^{{{name}}}$")
    ax.plot(any_run.t, any_run.width0, "k", lw=0.8, label=r"$\pm 1/\varphi_0$")
    ax.plot(any_run.t, -any_run.width0, "k", lw=0.8)
    ax.set_ylim(-min(1.6, 3 * emax), min(1.6, 3 * emax))
    finish(fig, ax, "fig4a_e0.png", r"$e_0 = \Psi(x) - \bar y_{ref}$")

    fig, ax = plt.subplots(figsize=(6, 3.4))
    for name, r in runs.items():
        col, ls = style[name]
        ax.plot(r.t, r.x[:, 0], color=col, ls=ls, label=rf"$\alpha^{{{name}}}$")
        ax.plot(r.t, r.x[:, 1], color=col, ls=ls, alpha=0.6, lw=2, label=rf"$\beta^{{{name}}}$")
    bb = math.acos(BETA_COS_BOUND)
    ax.axhline(bb, color="gray", lw=0.6, ls=":", label=r"edge of $\mathfrak{B}$")
    ax.axhline(-bb, color="gray", lw=0.6, ls=":")
    finish(fig, ax, "fig4b_angles.png", "angle in rad")

    fig, ax = plt.subplots(figsize=(6, 3.4))
    for name, r in runs.items():
        col, ls = style[name]
        ax.plot(r.t, r.u, color=col, ls=ls, label=f"$u^{{{name}}}$")
    if max(float(np.max(np.abs(r.u))) for r in runs.values()) > 20.0:
        ax.set_yscale("symlog", linthresh=2.0)  # the gains blow up at a violation: keep the normal range readable
    finish(fig, ax, "fig4c_u.png", "u in N m")

    fig, ax = plt.subplots(figsize=(6, 3.4))
    ax.plot(any_run.t, any_run.y_ref, "k", lw=1.0, label=r"$y_{ref}$")
    for name, r in runs.items():
        col, ls = style[name]
        ax.plot(r.t, r.y, color=col, ls=ls, label=f"$y^{{{name}}}$")
    finish(fig, ax, "fig5_output.png", "y in rad")
    return paths


# -- funnel-arm compare ----------------------------------------------------------------------------------------
def compare_figures(out: Path, batches: dict[tuple[str, str], EpisodeBatch]) -> list[str]:
    """The figures of :func:`funnel_arm.experiments.compare.compare` (its ``figures`` callback).

    Parameters
    ----------
    out : Path
        The output directory.
    batches : dict
        The episodes of every ``(policy, scenario)``.

    Returns
    -------
    list of str
        The names of the files written: ``paper_trajectories.png`` (and ``paper_shield.png`` if a policy
        acts behind a shield) with the ``paper`` scenario, ``random_distribution.png`` with ``random``, and
        ``realtime.png`` (:func:`plot_realtime` of ``benchmark.csv``, written before the figures).
    """
    written = []
    if any(s == "paper" for _, s in batches):
        plot_paper(out / "paper_trajectories.png", {n: b for (n, s), b in batches.items() if s == "paper"})
        written.append("paper_trajectories.png")
        shielded_paper = {n: b for (n, s), b in batches.items() if s == "paper" and b.shield is not None}
        if shielded_paper:
            plot_shield(out / "paper_shield.png", shielded_paper)
            written.append("paper_shield.png")
    if any(s == "random" for _, s in batches):
        plot_random(out / "random_distribution.png", {n: b for (n, s), b in batches.items() if s == "random"})
        written.append("random_distribution.png")
    table = out / "benchmark.csv"
    if batches and table.is_file():
        import csv

        with table.open(newline="") as fh:
            rows = list(csv.DictReader(fh))
        if plot_realtime(out / "realtime.png", rows, next(iter(batches.values())).dt):
            written.append("realtime.png")
    return written


def _cell(row: dict[str, Any], key: str) -> float:
    v = row.get(key)
    return float(v) if v not in (None, "") else math.nan


def plot_realtime(
    path: Path, rows: Sequence[dict[str, Any]], dt: float, scenarios: Sequence[str] = ("paper", "random")
) -> bool:
    """RMS error over the oracle's against the CPU time per control step (log-log), one point per policy.

    One panel per scenario of ``scenarios`` in the table (the table's first scenario if it has none of them):
    ``paper`` runs one episode, so its times are those of one controller on one arm; ``random`` runs its
    episodes as one batch, so its times are a batched policy's batch time over the batch size. Each point is
    at the row's median CPU time per step (``cpu_us_median``), with a bar to the 99th percentile
    (``cpu_us_p99``); the control period ``dt`` is the real-time limit. Rows without a CPU time or an
    ``rms_over_oracle`` (the oracle, shipped rows without timings) are named under the panel instead.
    Returns False (nothing written) if no row has both.
    """
    plt = _plt()
    have = list(dict.fromkeys(r["scenario"] for r in rows))
    panels = [s for s in scenarios if s in have] or have[:1]
    need = ("cpu_us_median", "cpu_us_p99", "rms_over_oracle")
    mine = {sc: [r for r in rows if r["scenario"] == sc and r["policy"] != "oracle"] for sc in panels}
    pts = {sc: [r for r in m if all(math.isfinite(_cell(r, k)) for k in need)] for sc, m in mine.items()}
    if not any(pts.values()):
        return False
    fig, axes = plt.subplots(1, len(panels), figsize=(6 * len(panels), 4.8), squeeze=False, sharey=True)
    policies = list(dict.fromkeys(r["policy"] for m in mine.values() for r in m))
    for ax, sc in zip(axes[0], panels, strict=True):
        for r in pts[sc]:
            med, p99, y = _cell(r, "cpu_us_median"), _cell(r, "cpu_us_p99"), _cell(r, "rms_over_oracle")
            i = policies.index(r["policy"])
            ax.errorbar(
                [med],
                [y],
                xerr=[[0.0], [max(p99 - med, 0.0)]],
                fmt=_MARKERS[i % len(_MARKERS)],
                color=f"C{i % 10}",
                capsize=3,
                label=r["policy"],
            )
        ax.axvline(dt * 1e6, color="k", ls="--", lw=1, label=f"control period {dt * 1e3:g} ms")
        ax.axhline(1.0, color="0.5", lw=1, label="the oracle (not real time)")
        ax.set_xscale("log")
        ax.set_yscale("log")
        n = int(float(mine[sc][0]["episodes"])) if mine[sc] else 0
        ax.set_title(f"{sc} ({n} episode{'s' if n != 1 else ''} per batch)", fontsize=10)
        ax.set_xlabel("CPU µs per control step and environment (median, bar to p99)")
        missing = [r["policy"] for r in mine[sc] if r not in pts[sc]]
        if missing:
            ax.text(0.01, 0.01, f"no CPU time: {', '.join(missing)}", transform=ax.transAxes, fontsize=8)
        ax.legend(fontsize=7, ncol=2)
    axes[0][0].set_ylabel("RMS error / the oracle's")
    axes[0][0].set_ylim(bottom=0.7)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return True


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


# -- funnel-arm robustness -------------------------------------------------------------------------------------
def robustness_figures(
    out: Path, rows: Sequence[dict[str, Any]], cells: Sequence[dict[str, Any]], criteria: Sequence[str]
) -> list[str]:
    """The figures of :func:`funnel_arm.experiments.robustness.run_robustness` (its ``figures`` callback).

    Returns the names of the files written: :func:`plot_criteria`'s and :func:`plot_maps`'.
    """
    return plot_criteria(out, rows, criteria) + plot_maps(out, cells)


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


_MARKERS = ("o", "s", "^", "v", "D", "P", "X", "*")
_STYLES = ("-", "--", "-.", ":")
_OFFSET = 0.008
"""Vertical shift between the policies' lines in the criterion plots (for legibility only)."""


def _draw_criterion(ax: Any, name: str, rows: Sequence[dict[str, Any]]) -> None:
    crit = CRITERIA[name]
    policies = list(dict.fromkeys(r["policy"] for r in rows))
    for i, p in enumerate(policies):
        pts = sorted((float(r["value"]), float(r["success_rate"])) for r in rows if r["policy"] == p)
        if pts:
            x, y = zip(*pts, strict=True)
            # equal curves would hide each other: each policy's line is shifted by a few thousandths
            shift = _OFFSET * (i - (len(policies) - 1) / 2)
            ax.plot(
                x,
                np.asarray(y) + shift,
                marker=_MARKERS[i % len(_MARKERS)],
                ls=_STYLES[i % len(_STYLES)],
                ms=4,
                lw=1.2,
                label=p,
            )
    values = sorted({float(r["value"]) for r in rows})
    if crit.xscale == "symlog":
        positive = [v for v in values if v > 0]
        ax.set_xscale("symlog", linthresh=min(positive) if positive else 1.0)
    else:
        ax.set_xscale(crit.xscale)
    if crit.xscale != "linear":
        from matplotlib.ticker import FixedLocator, FormatStrFormatter, NullLocator

        step = max(1, math.ceil(len(values) / 6))
        ax.xaxis.set_major_locator(FixedLocator(values[::step]))
        ax.xaxis.set_major_formatter(FormatStrFormatter("%g"))
        ax.xaxis.set_minor_locator(NullLocator())
    ax.axvline(crit.nominal, color="0.6", ls=":", lw=1)
    ax.axhline(0.5, color="0.8", lw=0.8)
    ax.set_ylim(-0.05, 1.05)
    ax.set_xlabel(crit.label)
    ax.set_ylabel("success rate (lines shifted slightly apart)")
    ax.set_title(name)


def plot_criteria(out: Path, rows: Sequence[dict[str, Any]], criteria: Sequence[str]) -> list[str]:
    """``criterion_<name>.png`` per criterion and ``criteria.png`` with all of them; returns the file names."""
    plt = _plt()
    written = []
    for name in criteria:
        sub = [r for r in rows if r["criterion"] == name]
        if not sub:
            continue
        fig, ax = plt.subplots(figsize=(6, 4))
        _draw_criterion(ax, name, sub)
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(out / f"criterion_{name}.png", dpi=80)
        plt.close(fig)
        written.append(f"criterion_{name}.png")
    present = [c for c in criteria if any(r["criterion"] == c for r in rows)]
    if present:
        ncol = 3
        nrow = math.ceil(len(present) / ncol)
        fig, axes = plt.subplots(nrow, ncol, figsize=(5 * ncol, 3.4 * nrow), squeeze=False)
        for ax, name in zip(axes.flat, present, strict=False):
            _draw_criterion(ax, name, [r for r in rows if r["criterion"] == name])
        for ax in list(axes.flat)[len(present) :]:
            ax.axis("off")
        handles, labels = axes.flat[0].get_legend_handles_labels()
        fig.legend(handles, labels, loc="upper center", ncol=len(labels), fontsize=9)
        fig.tight_layout(rect=(0, 0, 1, 0.97))
        fig.savefig(out / "criteria.png", dpi=70)
        plt.close(fig)
        written.append("criteria.png")
    return written


def _draw_map(ax: Any, policy: str, cells: Sequence[dict[str, Any]]) -> Any:
    scales = sorted({float(c["mismatch_scale"]) for c in cells})
    dists = sorted({float(c["disturbance_scale"]) for c in cells})
    grid = np.full((len(dists), len(scales)), np.nan)
    for c in cells:
        grid[dists.index(float(c["disturbance_scale"])), scales.index(float(c["mismatch_scale"]))] = float(
            c["success_rate"]
        )
    im = ax.imshow(grid, origin="lower", vmin=0, vmax=1, cmap="RdYlGn", aspect="auto")
    ax.set_xticks(range(len(scales)), [f"{s:g}" for s in scales])
    ax.set_yticks(range(len(dists)), [f"{d:g}" for d in dists])
    for i in range(len(dists)):
        for j in range(len(scales)):
            if not math.isnan(grid[i, j]):
                ax.text(j, i, f"{grid[i, j]:.2f}", ha="center", va="center", fontsize=7)
    ax.set_xlabel("mismatch scale (m, c, d x)")
    ax.set_ylabel("disturbance strength (x d(t))")
    ax.set_title(policy)
    return im


def plot_maps(out: Path, cells: Sequence[dict[str, Any]]) -> list[str]:
    """``map_<policy>.png`` per policy and ``maps.png`` with all of them; returns the file names."""
    if not cells:
        return []
    plt = _plt()
    policies = list(dict.fromkeys(c["policy"] for c in cells))
    written = []
    for p in policies:
        fig, ax = plt.subplots(figsize=(5.5, 4.2))
        im = _draw_map(ax, p, [c for c in cells if c["policy"] == p])
        fig.colorbar(im, ax=ax, label="success rate")
        fig.tight_layout()
        fig.savefig(out / f"map_{p}.png", dpi=80)
        plt.close(fig)
        written.append(f"map_{p}.png")
    ncol = min(4, len(policies))
    nrow = math.ceil(len(policies) / ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(4.6 * ncol, 4.0 * nrow), squeeze=False, layout="constrained")
    im = None
    for ax, p in zip(axes.flat, policies, strict=False):
        im = _draw_map(ax, p, [c for c in cells if c["policy"] == p])
    for ax in list(axes.flat)[len(policies) :]:
        ax.axis("off")
    fig.colorbar(im, ax=axes, label="success rate", shrink=0.8)
    fig.savefig(out / "maps.png", dpi=75)
    plt.close(fig)
    written.append("maps.png")
    return written


# -- funnel-arm aggregate --------------------------------------------------------------------------------------
def aggregate_figures(
    out: Path, agg: list[dict[str, str]], profiles: list[dict[str, Any]], curves: list[dict[str, Any]]
) -> list[str]:
    """The figures of :func:`funnel_arm.experiments.aggregate.write_aggregate` (its ``figures`` callback).

    Parameters
    ----------
    out : Path
        The output directory.
    agg : list of dict
        The rows of ``aggregate.csv`` (as read back).
    profiles, curves : list of dict
        The rows of ``profiles.csv`` and ``sample_efficiency.csv`` (empty: no figure).

    Returns
    -------
    list of str
        The names of the files written.
    """
    files = plot_intervals(out / "intervals.png", agg)
    files += plot_improvement(out / "improvement.png", agg)
    if profiles:
        files += plot_profiles(out / "profiles.png", profiles)
    if curves:
        files += plot_curves(out / "sample_efficiency.png", curves)
    return files


def plot_intervals(path: Path, agg: list[dict[str, str]]) -> list[str]:
    """IQM (dot) and mean (cross) with 95 % CIs, per scenario, for RMS error and success rate."""
    rows = [r for r in agg if r["metric"] in ("rms_error", "success_rate") and r["estimator"] in ("iqm", "mean")]
    scenarios = list(dict.fromkeys(r["scenario"] for r in rows))
    algos = list(dict.fromkeys(r["algo"] for r in rows))
    if not rows:
        return []
    plt = _plt()
    fig, axes = plt.subplots(
        2, len(scenarios), figsize=(3.2 * len(scenarios), 1.2 + 0.45 * len(algos) * 2), squeeze=False
    )
    for i, metric in enumerate(("rms_error", "success_rate")):
        for j, sc in enumerate(scenarios):
            ax = axes[i][j]
            for k, algo in enumerate(algos):
                for est, off, mk in (("iqm", 0.15, "o"), ("mean", -0.15, "x")):
                    r = next(
                        (
                            r
                            for r in rows
                            if (r["algo"], r["scenario"], r["metric"], r["estimator"]) == (algo, sc, metric, est)
                        ),
                        None,
                    )
                    if r is None:
                        continue
                    v, lo, hi = float(r["value"]), float(r["ci_low"]), float(r["ci_high"])
                    ax.errorbar(v, k + off, xerr=[[max(v - lo, 0)], [max(hi - v, 0)]], fmt=mk, color=f"C{k}", capsize=3)
            ax.set_yticks(range(len(algos)), algos if j == 0 else [""] * len(algos))
            ax.set_title(f"{sc}: {metric}", fontsize=9)
            if metric == "rms_error":
                ax.set_xscale("log")
                ax.xaxis.set_minor_formatter(plt.NullFormatter())
            else:
                ax.set_xlim(-0.05, 1.05)
    fig.suptitle("IQM (o) and mean (x) over training seeds, 95 % stratified-bootstrap CIs", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return [path.name]


def plot_improvement(path: Path, agg: list[dict[str, str]]) -> list[str]:
    """Probability of improvement (lower RMS error) over funnel-lin, per algorithm and scenario, with CIs."""
    rows = [r for r in agg if r["estimator"] == f"poi_over_{REFERENCE}"]
    if not rows:
        return []
    plt = _plt()
    scenarios = list(dict.fromkeys(r["scenario"] for r in rows))
    algos = list(dict.fromkeys(r["algo"] for r in rows))
    fig, ax = plt.subplots(figsize=(7, 1.0 + 0.5 * len(algos)))
    w = 0.8 / len(scenarios)
    for j, sc in enumerate(scenarios):
        for k, algo in enumerate(algos):
            r = next((r for r in rows if r["algo"] == algo and r["scenario"] == sc), None)
            if r is None:
                continue
            v, lo, hi = float(r["value"]), float(r["ci_low"]), float(r["ci_high"])
            ax.errorbar(
                v,
                k + (j - (len(scenarios) - 1) / 2) * w,
                xerr=[[v - lo], [hi - v]],
                fmt="o",
                color=f"C{j}",
                capsize=3,
                label=sc if k == 0 else None,
            )
    ax.axvline(0.5, color="0.5", ls=":")
    ax.set_xlim(-0.02, 1.02)
    ax.set_yticks(range(len(algos)), algos)
    ax.set_xlabel(f"P(RMS error of a run < {REFERENCE}'s), 95 % CI")
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return [path.name]


def _band(ax: Any, rs: list[dict[str, Any]], x: str, k: int, algo: str) -> None:
    """One algorithm's curve ``value`` against ``x`` with its ``ci_low``-``ci_high`` band, in colour ``Ck``."""
    t = [r[x] for r in rs]
    ax.plot(t, [r["value"] for r in rs], color=f"C{k}", label=f"{algo} ({rs[0]['n_runs']} runs)")
    ax.fill_between(t, [r["ci_low"] for r in rs], [r["ci_high"] for r in rs], color=f"C{k}", alpha=0.2)


def plot_profiles(path: Path, prof: list[dict[str, Any]]) -> list[str]:
    """Performance profiles (fraction of episodes with RMS error <= tau) per scenario, with bands."""
    plt = _plt()
    scenarios = list(dict.fromkeys(r["scenario"] for r in prof))
    fig, axes = plt.subplots(1, len(scenarios), figsize=(5.5 * len(scenarios), 4), squeeze=False)
    for ax, sc in zip(axes[0], scenarios, strict=True):
        for k, algo in enumerate(dict.fromkeys(r["algo"] for r in prof if r["scenario"] == sc)):
            _band(ax, [r for r in prof if r["scenario"] == sc and r["algo"] == algo], "tau", k, algo)
        ax.set_xscale("log")
        ax.xaxis.set_minor_formatter(plt.NullFormatter())
        ax.set_xlabel("τ: RMS |y - y_ref| (rad)")
        ax.set_ylabel("fraction of episodes with RMS error ≤ τ")
        ax.set_title(f"{sc} (held-out seeds)")
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return [path.name]


def plot_curves(path: Path, curves: list[dict[str, Any]]) -> list[str]:
    """Sample-efficiency curves: IQM over seeds of the periodic held-out evaluation, with bands."""
    plt = _plt()
    fig, axes = plt.subplots(1, len(CURVE_METRICS), figsize=(6 * len(CURVE_METRICS), 4))
    for ax, metric in zip(axes, CURVE_METRICS, strict=True):
        for k, algo in enumerate(dict.fromkeys(r["algo"] for r in curves)):
            _band(ax, [r for r in curves if r["algo"] == algo and r["metric"] == metric], "timesteps", k, algo)
        ax.set_xlabel("training steps")
        ax.set_ylabel(f"{metric} (IQM over seeds)")
        if metric == "rms_error":
            ax.set_yscale("log")
        ax.legend(fontsize=8)
    fig.suptitle("periodic held-out evaluation during training, 95 % bootstrap bands", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return [path.name]


def write_animation(recordings: Sequence[Any], path: Path, fps: float, scale: float = 0.5) -> Path:
    """The recordings side by side, each under its label, as an animated GIF or WebP (by ``path``'s suffix).

    Parameters
    ----------
    recordings : sequence of Recording
        From :func:`funnel_arm.experiments.animate.record_frames`; a shorter one (an episode that ended
        early) holds its last frame.
    path : Path
        ``.gif`` or ``.webp``.
    fps : float
        Frames per second of the file, > 0.
    scale : float
        Size of each panel relative to the renderer's frame, in (0, 1].

    Returns
    -------
    Path
        ``path``.
    """
    from PIL import Image, ImageDraw

    n = max(len(r.frames) for r in recordings)
    h0, w0 = recordings[0].frames[0].shape[:2]
    w, h, band = max(1, round(w0 * scale)), max(1, round(h0 * scale)), 18
    pictures = []
    for k in range(n):
        canvas = Image.new("RGB", (w * len(recordings), h + band), (250, 250, 247))
        draw = ImageDraw.Draw(canvas)
        for i, r in enumerate(recordings):
            frame = Image.fromarray(r.frames[min(k, len(r.frames) - 1)]).resize((w, h), Image.LANCZOS)
            canvas.paste(frame, (i * w, band))
            verdict = "success" if r.success else "failure"
            draw.text((i * w + 6, 3), f"{r.label}: RMS {r.rms_error:.2e} rad, {verdict}", fill=(30, 30, 30))
        pictures.append(canvas)
    duration = round(1000.0 / fps)
    if path.suffix.lower() == ".webp":
        pictures[0].save(path, save_all=True, append_images=pictures[1:], duration=duration, loop=0, quality=70)
        return path
    # GIF: one palette for every frame (the renderer draws few colours), a much smaller file than one per frame
    first = pictures[-1].quantize(colors=64, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE)
    frames = [p.quantize(palette=first, dither=Image.Dither.NONE) for p in pictures]
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=duration, loop=0, optimize=True)
    return path
