"""The paper episode tracked by controller (23), the best shipped agent, the MPC and the oracle, in one figure.

``python -m examples.plot_ceiling [OUT.png]`` (default ``docs/figures/ceiling_paper.png``): runs (23)
(``funnel-lin``), the agent ``sac_filtered`` (SAC behind the predictive filter, the shipped agent with
the lowest RMS error on ``random``) and the MPC on ``paper``, replays the shipped oracle torques
(``docs/results/oracle/torques.npz``) open loop through ``FunnelArm-v0``, and draws |y - y_ref| against
the funnel (log scale), the torque and beta. Needs the ``opt``, ``rl`` and ``plots`` extras; the MPC
episode takes a minute or two.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np


def _trajectory_of(name: str) -> tuple[np.ndarray, np.ndarray]:
    """(observations (n + 1, 17), torques (n,)) of ``name`` on the paper episode (compare's seed)."""
    from runner.rollout import resolve_policy, run_episodes

    ref = str(Path("train/agents") / f"{name}.zip") if name.startswith("sac") else name
    b = run_episodes(resolve_policy(ref, name), "paper", [2_000_000], record=True)
    return b.obs[0], b.u[0]


def _oracle_trajectory() -> tuple[np.ndarray, np.ndarray]:
    from funnel_arm.experiments.oracle import ORACLE_DIR, torque_key
    from funnel_env.env import FunnelArmEnv

    with np.load(ORACLE_DIR / "torques.npz") as z:
        u = z[torque_key("paper", 2_000_000, 0.01, 3.0)]
    env = FunnelArmEnv("paper")
    obs, _ = env.reset(seed=2_000_000)
    rows = [obs]
    for uk in u:
        obs, *_ = env.step(np.array([uk]))
        rows.append(obs)
    return np.array(rows), u


def main(out: str = "docs/figures/ceiling_paper.png") -> None:
    """Draw the figure into ``out``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from funnel_env.env import OBS_INDEX

    runs = {
        "(23) funnel-lin": _trajectory_of("funnel-lin"),
        "sac_filtered (best agent)": _trajectory_of("sac_filtered"),
        "mpc": _trajectory_of("mpc"),
        "oracle (open-loop replay)": _oracle_trajectory(),
    }
    fig, ax = plt.subplots(3, 1, figsize=(8, 8), sharex=True)
    first = True
    for label, (o, u) in runs.items():
        t = o[:, OBS_INDEX["t"]]
        if first:
            ax[0].plot(t, o[:, OBS_INDEX["funnel_width"]], "k--", lw=1.2, label="funnel 1/φ0")
            ax[2].axhline(np.arccos(2 / 3), color="0.5", ls=":", lw=1)
            ax[2].axhline(-np.arccos(2 / 3), color="0.5", ls=":", lw=1)
            first = False
        rms = float(np.sqrt(np.mean(o[1:, OBS_INDEX["error"]] ** 2)))
        (line,) = ax[0].semilogy(t[1:], np.abs(o[1:, OBS_INDEX["error"]]), lw=1.0, label=f"{label}: RMS {rms:.4f}")
        ax[1].step(t[1:], u, where="pre", lw=0.9, color=line.get_color())
        ax[2].plot(t, o[:, OBS_INDEX["beta"]], lw=1.0, color=line.get_color())
    ax[0].set_ylim(1e-6, 3)
    ax[0].set_ylabel("|y - y_ref| (rad)")
    ax[1].set_ylabel("u (N m)")
    ax[2].set_ylabel("β (rad); B: |β| < 0.841")
    ax[2].set_xlabel("t (s)")
    ax[0].legend(fontsize=7, loc="lower right")
    ax[0].set_title("paper episode: the controllers against the oracle")
    fig.tight_layout()
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=80)
    plt.close(fig)
    print(f"wrote {out}")


if __name__ == "__main__":
    main(*sys.argv[1:2])
