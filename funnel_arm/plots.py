"""Figures of the studies (matplotlib, the ``plots`` extra): every plot of ``funnel-arm`` is drawn here."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from baselines.reproduce import CONTROLLERS, Run
from funnel_env.dynamics import BETA_COS_BOUND

__all__ = ["plot_runs"]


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
