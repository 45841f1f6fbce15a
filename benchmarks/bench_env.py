"""Time FunnelArm-v0 steps against Acrobot-v1 steps in the same run and print both rates and their ratio.

Both environments come from ``gym.make`` with their default wrappers. Each repeat times ``steps``
steps of FunnelArm-v0 and then of Acrobot-v1 (interleaved, so that both see the same machine load),
with actions drawn beforehand (uniform torques in ``[-u_max, u_max]`` / uniform discrete actions) and
resets on episode end included. Reported: the best and the median rate over the repeats, and their
ratio (goal: FunnelArm >= 3x Acrobot). Usage: ``funnel-arm bench --steps 20000 --repeats 7``.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from funnel_arm.commands.argtypes import int_at_least
from funnel_env.numerics import describe

__all__ = ["BenchResult", "time_steps", "benchmark", "format_report", "add_arguments", "run", "main"]

GOAL = 3.0
"""Target ratio of FunnelArm-v0 to Acrobot-v1 steps per second."""


@dataclass(frozen=True)
class BenchResult:
    """Rates (steps per second) of every repeat, in the order they ran."""

    steps: int
    repeats: int
    scenario: str
    funnel: tuple[float, ...]
    acrobot: tuple[float, ...]

    @property
    def best(self) -> tuple[float, float, float]:
        """(FunnelArm best, Acrobot best, ratio of the bests)."""
        f, a = max(self.funnel), max(self.acrobot)
        return f, a, f / a

    @property
    def median(self) -> tuple[float, float, float]:
        """(FunnelArm median, Acrobot median, ratio of the medians)."""
        f, a = statistics.median(self.funnel), statistics.median(self.acrobot)
        return f, a, f / a


def time_steps(env: Any, actions: Sequence[Any], seed: int = 0) -> float:
    """Steps per second of ``env`` over ``actions`` (reset with ``seed`` first; resets on episode end are timed)."""
    env.reset(seed=seed)
    step, reset = env.step, env.reset
    start = time.perf_counter()
    for a in actions:
        _, _, terminated, truncated, _ = step(a)
        if terminated or truncated:
            reset()
    return len(actions) / (time.perf_counter() - start)


def benchmark(steps: int = 20_000, repeats: int = 5, seed: int = 0, scenario: str = "paper") -> BenchResult:
    """Time ``gym.make("FunnelArm-v0", scenario=...)`` and ``gym.make("Acrobot-v1")``, interleaved.

    Raises
    ------
    ValueError
        If ``steps`` or ``repeats`` is not an integer >= 1.
    """
    for name, v in (("steps", steps), ("repeats", repeats)):
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
    import gymnasium as gym
    import numpy as np

    import funnel_env  # noqa: F401  (registers FunnelArm-v0)

    funnel = gym.make("FunnelArm-v0", scenario=scenario)
    acrobot = gym.make("Acrobot-v1")
    rng = np.random.default_rng(seed)
    u_max = funnel.unwrapped.u_max
    torques = [np.array([u]) for u in rng.uniform(-u_max, u_max, size=steps)]
    discrete = [int(a) for a in rng.integers(0, acrobot.action_space.n, size=steps)]
    time_steps(funnel, torques[: min(steps, 200)], seed)  # warm-up
    time_steps(acrobot, discrete[: min(steps, 200)], seed)
    f_rates, a_rates = [], []
    for r in range(repeats):
        f_rates.append(time_steps(funnel, torques, seed + r))
        a_rates.append(time_steps(acrobot, discrete, seed + r))
    funnel.close()
    acrobot.close()
    return BenchResult(steps, repeats, scenario, tuple(f_rates), tuple(a_rates))


def format_report(res: BenchResult) -> str:
    """A small table of both rates and their ratio."""
    import gymnasium as gym
    import numpy as np

    fb, ab, rb = res.best
    fm, am, rm = res.median
    lines = [
        f"FunnelArm-v0 ({res.scenario}) vs Acrobot-v1: {res.steps} steps x {res.repeats} repeats, interleaved, "
        "random actions, resets included",
        f"python {platform.python_version()}, numpy {np.__version__}, gymnasium {gym.__version__}, "
        f"{platform.machine()}",
        f"{'env':<14}{'best steps/s':>14}{'median steps/s':>16}{'us/step (best)':>16}",
        f"{'FunnelArm-v0':<14}{fb:>14,.0f}{fm:>16,.0f}{1e6 / fb:>16.1f}",
        f"{'Acrobot-v1':<14}{ab:>14,.0f}{am:>16,.0f}{1e6 / ab:>16.1f}",
        f"ratio FunnelArm / Acrobot: best {rb:.2f}x, median {rm:.2f}x (goal >= {GOAL:g}x: "
        f"{'met' if rb >= GOAL and rm >= GOAL else 'NOT met'})",
    ]
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``funnel-arm bench``."""
    parser.add_argument("--steps", type=int_at_least(1), default=20_000, help="steps per timing (default 20000)")
    parser.add_argument("--repeats", type=int_at_least(1), default=5, help="interleaved repeats per env (default 5)")
    parser.add_argument("--seed", type=int_at_least(0), default=0, help="seed of the actions and resets (default 0)")
    parser.add_argument("--scenario", default="paper", help="FunnelArm-v0 scenario (default paper)")


def run(args: argparse.Namespace) -> int:
    """Run the benchmark and print the report."""
    try:
        _check_scenario(args.scenario)
        res = benchmark(args.steps, args.repeats, args.seed, args.scenario)
    except ValueError as exc:
        print(f"funnel-arm bench: {exc}", file=sys.stderr)
        return 2
    print(describe())
    print(format_report(res))
    return 0


def _check_scenario(scenario: str) -> None:
    from funnel_env.scenarios import get_scenario

    try:
        get_scenario(scenario)
    except ValueError as exc:
        raise ValueError(f"--scenario: {exc}") from None


def main(argv: list[str] | None = None) -> int:
    """Stand-alone entry point (``python -m benchmarks.bench_env``, ``benchmarks/bench_env.py``)."""
    parser = argparse.ArgumentParser(prog="bench_env", description=(__doc__ or "").splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
