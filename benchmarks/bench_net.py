"""CPU time per environment step of the distilled MPC (``mpc-net``) against SAC's shipped network, in one run.

For each batch size of ``--n`` (default 1 and 256): the CPU time (``time.process_time``, so other processes
on a shared machine count less) of ``predict`` on ``n`` observations, per call and per row, for the
network policy (:class:`train.netpolicy.NetPolicy`: features, float32 MLP in blocks of 256 rows, clipping)
and for the shipped SAC agent (:class:`train.store.SB3Agent`: normalisation and the direct action
network), alternating in one loop on the same observations; and the ratio. Also whether a row's torque
is the same bit for bit alone and inside the batch. Usage:
``python -m benchmarks.bench_net [--net PATH] [--n 1 256] [--repeat 2000]``.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

__all__ = ["time_policies", "main"]


def _observations(n: int, seed: int = 0) -> np.ndarray:
    import gymnasium as gym

    import funnel_env  # noqa: F401

    env = gym.make("FunnelArm-v0", scenario="random")
    rows = []
    for i in range(n):
        obs, _ = env.reset(seed=seed + i)
        rows.append(obs)
    return np.array(rows)


def time_policies(policies: dict[str, object], obs: np.ndarray, repeat: int) -> dict[str, float]:
    """CPU seconds per ``predict`` call of each policy on ``obs``, the calls alternating."""
    single = obs.shape[0] == 1
    x = obs[0] if single else obs
    total = dict.fromkeys(policies, 0.0)
    for p in policies.values():
        p.predict(x)
    for _ in range(repeat):
        for name, p in policies.items():
            t0 = time.process_time()
            p.predict(x)
            total[name] += time.process_time() - t0
    return {k: v / repeat for k, v in total.items()}


def main(argv: list[str] | None = None) -> None:
    import gymnasium as gym

    import funnel_env  # noqa: F401
    from train.netpolicy import load_net_policy, shipped_nets
    from train.store import AGENTS_DIR, load_agent

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--net", default=None, help="network files NAME (.json + .npz); default the shipped mpc-net")
    ap.add_argument("--n", type=int, nargs="+", default=[1, 256], help="batch sizes (default 1 256)")
    ap.add_argument("--repeat", type=int, default=2000, help="calls of each per measurement (default 2000)")
    args = ap.parse_args(argv)
    if any(n < 1 for n in args.n) or args.repeat < 1:
        ap.error("--n and --repeat must be >= 1")
    net_path = args.net or shipped_nets(AGENTS_DIR).get("mpc-net")
    if net_path is None:
        ap.error("--net: no shipped mpc-net; give the network's files")
    task = gym.make("FunnelArm-v0", scenario="random").unwrapped.task
    net = load_net_policy(net_path, task)
    sac = load_agent(AGENTS_DIR / "sac.zip")
    print(f"{'n':>5s} {'mpc-net us/call':>16s} {'us/row':>8s} {'sac us/call':>12s} {'us/row':>8s} {'ratio':>6s}")
    for n in args.n:
        obs = _observations(n)
        r = time_policies({"net": net, "sac": sac}, obs, args.repeat)
        print(f"{n:5d} {r['net'] * 1e6:16.1f} {r['net'] * 1e6 / n:8.2f} {r['sac'] * 1e6:12.1f} "
              f"{r['sac'] * 1e6 / n:8.2f} {r['net'] / r['sac']:6.2f}")  # fmt: skip
    obs = _observations(256)
    net.reset(256)
    batch = net.predict(obs)[0]
    net.reset(1)
    alone = net.predict(obs[17])[0]
    print(f"row 17 alone and in a batch of 256: same torque bit for bit: {bool(np.array_equal(alone, batch[17]))}")


if __name__ == "__main__":
    main()
