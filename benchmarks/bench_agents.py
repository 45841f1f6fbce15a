"""Time of a shipped agent's deterministic actions: the direct action network against stable-baselines3's ``predict``.

For every shipped agent (``train/agents/*.zip``) and each batch size of ``--n`` (default 1, 20, 256): the
mean wall time of ``SB3Agent.predict(obs)`` (observation normalisation, then the policy's action network
called directly on blocks of ``BLOCK_ROWS`` rows, :func:`runner.inference.deterministic_action_net`) and of the same
normalisation followed by ``model.predict(obs, deterministic=True)`` on the whole batch, alternating in one
loop on the same observations, with their ratio; and whether the actions are equal bit for bit to
``model.predict`` on the same blocks (:func:`runner.inference.in_blocks`). Usage: ``python -m
benchmarks.bench_agents [--n 1 20 256] [--repeat 2000]``.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from funnel_env.numerics import describe

__all__ = ["time_agent", "main"]


def time_agent(agent, n: int, repeat: int, seed: int = 0) -> dict[str, float]:
    """Mean seconds per call of the agent's ``predict`` and of SB3's, alternating, on ``n`` observations."""
    obs = np.random.default_rng(seed).normal(size=(n, 17))
    if n == 1:
        obs = obs[0]
    from runner.inference import in_blocks

    fast = lambda: agent.predict(obs)  # noqa: E731
    slow = lambda: agent.model.predict(agent.normalize_obs(obs), deterministic=True)  # noqa: E731
    blocks = in_blocks(lambda x: agent.model.predict(x, deterministic=True)[0], agent.normalize_obs(obs).reshape(n, -1))
    same = bool(np.array_equal(fast()[0].reshape(n, -1), blocks))
    t_fast = t_slow = 0.0
    for _ in range(repeat):
        t0 = time.perf_counter()
        fast()
        t1 = time.perf_counter()
        slow()
        t2 = time.perf_counter()
        t_fast += t1 - t0
        t_slow += t2 - t1
    return {"fast": t_fast / repeat, "predict": t_slow / repeat, "same": same}


def main(argv: list[str] | None = None) -> None:
    from runner.agents import load_agent, shipped_agents

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, nargs="+", default=[1, 20, 256], help="batch sizes (default 1 20 256)")
    ap.add_argument("--repeat", type=int, default=2000, help="calls of each per measurement (default 2000)")
    args = ap.parse_args(argv)
    if any(n < 1 for n in args.n) or args.repeat < 1:
        ap.error("--n and --repeat must be >= 1")
    print(describe())
    print(f"{'agent':24s} {'n':>5s} {'predict us':>11s} {'direct us':>10s} {'ratio':>6s}  same actions")
    for path in shipped_agents():
        agent = load_agent(path)
        for n in args.n:
            r = time_agent(agent, n, args.repeat)
            print(
                f"{path.stem:24s} {n:5d} {r['predict'] * 1e6:11.1f} {r['fast'] * 1e6:10.1f} "
                f"{r['fast'] / r['predict']:6.2f}  {r['same']}"
            )


if __name__ == "__main__":
    main()
