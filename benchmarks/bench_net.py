"""CPU time per environment step of the distilled MPC (``mpc-net``) against SAC's shipped network, in one run.

For each batch size of ``--n`` (default 1 and 256): the CPU time (``time.process_time``, so other processes
on a shared machine count less) of ``predict`` on ``n`` observations, per call and per row, for the
network policy (:class:`runner.netpolicy.NetPolicy`: one compiled kernel call for the features, the float32
MLP row by row and the clipping), for the same network computed in numpy as a stack of one-row matrix
products (``numpy``: the policy's arithmetic before the kernel, kept here as the baseline) and for the
shipped SAC agent (:class:`runner.inference.SB3Agent`: normalisation and the direct action network), alternating
in one loop on the same observations; and the ratios. Then the per-row cost at the largest ``n`` and the
latency of one observation through ``predict``, and whether a row's torque is the same bit for bit alone
and inside a batch of 256. Usage: ``python -m benchmarks.bench_net [--net PATH] [--n 1 256] [--repeat 2000]``.
"""

from __future__ import annotations

import argparse
import time
from typing import Any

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


def _numpy_stack_policy(task: Any, net: Any) -> Any:
    """The network policy as it was computed in numpy: a stack of one-row float32 matrix products (the baseline).

    Its own short path for finite observations of the known batch size, features written into a float32
    buffer, ``(N, 1, n_in) @ W`` per layer with ``np.tanh``, clipping; the input checks of
    :meth:`Policy.predict` as every policy has them.
    """
    from runner.netpolicy import _KEEP, _T, _X, NetPolicy

    class NumpyStack(NetPolicy):
        def _fast(self, obs: Any) -> None:
            return None

        def act(self, obs: Any) -> np.ndarray:
            o = np.asarray(obs, dtype=float) if isinstance(obs, np.ndarray) else None
            if o is None or o.shape[-1:] != (17,) or o.ndim > 2 or not np.isfinite(o).all():
                return super().act(obs)
            single = o.ndim == 1
            o2 = o[None, :] if single else o
            t = o2[:, _T]
            if o2.shape[0] != self.n_envs or self._fresh.any() or not (t >= self._t_prev).all():
                return super().act(obs)
            u = self._torque(o2)
            self._t_prev = t.copy()
            a = u / self.task.u_max if self.task.normalize_action else u
            return a[:1] if single else a[:, None]

        def _torque(self, obs: np.ndarray) -> np.ndarray:
            u_max, n, x = self.task.u_max, obs.shape[0], obs[:, _X]
            h = np.empty((n, len(self.net.mean)), dtype=np.float32)
            h[:, 0] = np.minimum(obs[:, _T], self._t_end)
            h[:, 1 : 1 + len(_KEEP)] = obs[:, _KEEP]
            h[:, 1 + len(_KEEP) : -1] = x - self._x_prev
            h[:, -1] = self._u_prev / u_max
            h -= self.net.mean
            h *= self.net.inv_std
            h = h.reshape(-1, 1, h.shape[1])
            for w, b in zip(self.net.weights[:-1], self.net.biases[:-1], strict=True):
                h = h @ w
                h += b
                np.tanh(h, out=h)
            u = (h @ self.net.weights[-1] + self.net.biases[-1]).reshape(-1).astype(float)
            u *= u_max
            np.minimum(u, u_max, out=u)
            np.maximum(u, -u_max, out=u)
            self._x_prev = x.copy()
            self._u_prev = u
            return u.copy()

    return NumpyStack(task, net.net, "numpy")


def main(argv: list[str] | None = None) -> None:
    import gymnasium as gym

    import funnel_env  # noqa: F401
    from runner.agents import AGENTS_DIR, load_agent
    from runner.netpolicy import load_net_policy, shipped_nets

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
    old = _numpy_stack_policy(task, net)
    print(
        f"{'n':>5s} {'mpc-net us/call':>16s} {'us/row':>8s} {'numpy us/call':>14s} {'us/row':>8s} "
        f"{'sac us/call':>12s} {'us/row':>8s} {'vs numpy':>9s} {'vs sac':>7s}"
    )
    times = {}
    for n in args.n:
        obs = _observations(n)
        r = times[n] = time_policies({"net": net, "numpy": old, "sac": sac}, obs, args.repeat)
        print(
            f"{n:5d} {r['net'] * 1e6:16.1f} {r['net'] * 1e6 / n:8.2f} {r['numpy'] * 1e6:14.1f} "
            f"{r['numpy'] * 1e6 / n:8.2f} {r['sac'] * 1e6:12.1f} {r['sac'] * 1e6 / n:8.2f} "
            f"{r['net'] / r['numpy']:9.2f} {r['net'] / r['sac']:7.2f}"
        )
    big = max(args.n)
    print(
        f"mpc-net per row at n = {big}: {times[big]['net'] * 1e6 / big:.2f} us (numpy stack "
        f"{times[big]['numpy'] * 1e6 / big:.2f} us)"
    )
    if 1 in times:
        print(
            f"mpc-net, one observation through predict: {times[1]['net'] * 1e6:.1f} us (numpy stack "
            f"{times[1]['numpy'] * 1e6:.1f} us)"
        )
    obs = _observations(256)
    net.reset(256)
    batch = net.predict(obs)[0]
    net.reset(1)
    alone = net.predict(obs[17])[0]
    print(f"row 17 alone and in a batch of 256: same torque bit for bit: {bool(np.array_equal(alone, batch[17]))}")
    old.reset(1)
    ref = old.predict(obs[17])[0][0]
    print(f"mpc-net against the numpy stack on row 17: {abs(float(alone[0]) - float(ref)):.2g} (action units)")


if __name__ == "__main__":
    main()
