"""Time the batched FunnelArmVectorEnv against Gymnasium's SyncVectorEnv over FunnelArm-v0, in one run.

Figures, all from the same process and load, with actions drawn beforehand (uniform torques in
``[-u_max, u_max]``, as ``funnel-arm bench``; under them episodes end after about 1 s, so autoresets
are part of the timing):

1. ``SyncVectorEnv`` of ``FunnelArm-v0`` (``gym.make_vec(..., vectorization_mode="sync")``) against
   ``FunnelArmVectorEnv`` at the same ``N`` (default 256), interleaved: env-steps per second and the
   ratio (goal >= 50x). When the timed backend (``--backend``, default ``auto``) is numba, the numpy
   backend is timed beside it, so that both ratios come from the same run.
2. ``FunnelArmVectorEnv`` env-steps per second at ``N`` = 1, 64, 1024, 4096 (goal >= 2e6 at 4096, default
   ``dt`` and integration: one Dormand-Prince step per 0.01 s), each as a ratio to the single
   ``gym.make("FunnelArm-v0")`` rate timed in the same run, with the peak memory that ``tracemalloc``
   traces while building the env and stepping it (a separate, untimed pass; numba's compiled code and
   buffers are not traced).

Each figure is the best and the median over ``--repeats`` timings of about ``--seconds`` each.
Usage: ``funnel-arm bench-vector`` (or ``python benchmarks/bench_vector.py``) ``--repeats 3 --seconds 1``.
"""

from __future__ import annotations

import argparse
import math
import platform
import resource
import statistics
import sys
import time
import tracemalloc
from dataclasses import dataclass, field
from typing import Any

from funnel_arm.commands.argtypes import finite_float, int_at_least
from funnel_env.extras import require_extra
from funnel_env.numerics import describe

__all__ = ["VectorBenchResult", "time_vector", "benchmark", "format_report", "add_arguments", "run", "main"]

SYNC_GOAL = 50.0
"""Target ratio of FunnelArmVectorEnv to SyncVectorEnv env-steps per second at the same N."""
RATE_GOAL = 2e6
"""Target env-steps per second of FunnelArmVectorEnv at N = 4096."""
SIZES = (1, 64, 1024, 4096)


@dataclass
class VectorBenchResult:
    """Env-steps per second of every timing (in the order they ran) and the peak memory per N."""

    scenario: str
    sync_n: int
    backend: str = ""
    sync: list[float] = field(default_factory=list)
    vector_at_sync_n: list[float] = field(default_factory=list)
    numpy_at_sync_n: list[float] = field(default_factory=list)
    single: list[float] = field(default_factory=list)
    rates: dict[int, list[float]] = field(default_factory=dict)
    peak_mib: dict[int, float] = field(default_factory=dict)
    sync_peak_mib: float = 0.0
    episode_ends_per_env_step: float = 0.0
    parts_us: dict[str, float] = field(default_factory=dict)


def time_vector(env: Any, actions: Any) -> tuple[float, int]:
    """Env-steps per second of a Gymnasium vector env over ``actions`` (shape (steps, N, 1)), and the episode ends."""
    step = env.step
    ends = 0
    start = time.perf_counter()
    for a in actions:
        _, _, term, trunc, _ = step(a)
        ends += int(term.sum() + trunc.sum())
    elapsed = time.perf_counter() - start
    return actions.shape[0] * actions.shape[1] / elapsed, ends


def _time_single(env: Any, actions: Any) -> float:
    step, reset = env.step, env.reset
    start = time.perf_counter()
    for a in actions:
        _, _, term, trunc, _ = step(a)
        if term or trunc:
            reset()
    return len(actions) / (time.perf_counter() - start)


def _steps_for(rate_env_steps: float, n: int, seconds: float) -> int:
    return max(20, int(rate_env_steps * seconds / n))


def _parts_us(env: Any, actions: Any) -> dict[str, float]:
    """Microseconds per call of the whole step and of its integrator (and the numba observation), best of 3."""
    hooks = env.step_parts(actions[0])
    parts = {"step": lambda: [env.step(a) for a in actions]}
    for name, hook in hooks.items():
        parts[name] = lambda hook=hook: [hook() for _ in actions]
    out = {}
    for name, run in parts.items():
        best = math.inf
        for _ in range(3):
            start = time.perf_counter()
            run()
            best = min(best, time.perf_counter() - start)
        out[name] = best / len(actions) * 1e6
    return out


def _peak_mib(make: Any, actions: Any) -> float:
    """Peak traced memory (MiB) while building an env with ``make()``, resetting it and stepping ``actions``."""
    tracemalloc.start()
    try:
        env = make()
        env.reset(seed=0)
        for a in actions:
            env.step(a)
        env.close()
        return tracemalloc.get_traced_memory()[1] / 2**20
    finally:
        tracemalloc.stop()


def benchmark(
    sizes: tuple[int, ...] = SIZES,
    sync_n: int = 256,
    seconds: float = 1.0,
    repeats: int = 3,
    seed: int = 0,
    scenario: str = "paper",
    backend: str = "auto",
) -> VectorBenchResult:
    """Run all timings (see the module docstring).

    Raises
    ------
    ValueError
        If ``repeats`` or a size is not an integer >= 1, ``seconds`` is not > 0, or ``backend`` is not
        one of :data:`~funnel_env.backends.BACKENDS` (or is ``"numba"`` without numba).
    """
    for name, v in (("repeats", repeats), ("sync_n", sync_n), *(("sizes", s) for s in sizes)):
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ValueError(f"{name} must be integers >= 1, got {v!r}")
    if not (isinstance(seconds, (int, float)) and seconds > 0):
        raise ValueError(f"seconds must be a number > 0, got {seconds!r}")
    import gymnasium as gym
    import numpy as np

    import funnel_env  # noqa: F401  (registers FunnelArm-v0)
    from funnel_env.vector import FunnelArmVectorEnv

    rng = np.random.default_rng(seed)
    probe = FunnelArmVectorEnv(1, scenario=scenario, backend=backend)
    u_max = probe.u_max

    def draw(steps: int, n: int) -> Any:
        return rng.uniform(-u_max, u_max, size=(steps, n, 1))

    res = VectorBenchResult(scenario, sync_n, probe.backend)
    # calibration runs (also the warm-up): the number of steps that takes about `seconds`
    single = gym.make("FunnelArm-v0", scenario=scenario)
    single.reset(seed=seed)
    r1 = _time_single(single, list(draw(2000, 1)[:, 0]))
    single_actions = list(draw(max(200, int(r1 * seconds)), 1)[:, 0])
    sync = gym.make_vec("FunnelArm-v0", num_envs=sync_n, vectorization_mode="sync", scenario=scenario)
    sync.reset(seed=seed)
    rs, _ = time_vector(sync, draw(5, sync_n))
    sync_actions = draw(_steps_for(rs, sync_n, seconds), sync_n)
    venvs, acts = {}, {}
    for n in sorted({*sizes, sync_n}):
        venvs[n] = FunnelArmVectorEnv(n, scenario=scenario, backend=backend)
        venvs[n].reset(seed=seed)
        rv, _ = time_vector(venvs[n], draw(max(5, 20_000 // n), n))
        acts[n] = draw(_steps_for(rv, n, seconds), n)
    alt = None
    if probe.backend != "numpy":  # the numpy backend beside the compiled one
        alt = FunnelArmVectorEnv(sync_n, scenario=scenario, backend="numpy")
        alt.reset(seed=seed)
        ra, _ = time_vector(alt, draw(max(5, 20_000 // sync_n), sync_n))
        alt_actions = draw(_steps_for(ra, sync_n, seconds), sync_n)
    ends = steps = 0
    for _ in range(repeats):
        single.reset(seed=seed)
        res.single.append(_time_single(single, single_actions))
        res.sync.append(time_vector(sync, sync_actions)[0])
        rate, e = time_vector(venvs[sync_n], acts[sync_n])
        res.vector_at_sync_n.append(rate)
        if alt is not None:
            res.numpy_at_sync_n.append(time_vector(alt, alt_actions)[0])
        for n in sizes:
            rate, e = time_vector(venvs[n], acts[n])
            res.rates.setdefault(n, []).append(rate)
            ends, steps = ends + e, steps + acts[n].size
    res.episode_ends_per_env_step = ends / steps
    res.parts_us = _parts_us(venvs[sync_n], acts[sync_n][:200])
    sync.close()
    single.close()
    for n in sizes:
        res.peak_mib[n] = _peak_mib(lambda n=n: FunnelArmVectorEnv(n, scenario=scenario, backend=backend), acts[n][:20])
    res.sync_peak_mib = _peak_mib(
        lambda: gym.make_vec("FunnelArm-v0", num_envs=sync_n, vectorization_mode="sync", scenario=scenario),
        sync_actions[:20],
    )
    return res


def _bm(v: list[float]) -> tuple[float, float]:
    return max(v), statistics.median(v)


def format_report(res: VectorBenchResult) -> str:
    """The figures as a small table with ratios."""
    import gymnasium as gym
    import numpy as np

    sb, sm = _bm(res.sync)
    vb, vm = _bm(res.vector_at_sync_n)
    s1b, s1m = _bm(res.single)
    rb, rm = vb / sb, vm / sm
    n_rep = len(res.sync)
    lines = [
        f"FunnelArmVectorEnv ({res.scenario}, dt 0.01, one Dormand-Prince step per dt, backend {res.backend}) - "
        f"{n_rep} interleaved repeats, uniform random torques, autoresets included "
        f"({res.episode_ends_per_env_step:.4f} episode ends per env-step)",
        f"python {platform.python_version()}, numpy {np.__version__}, gymnasium {gym.__version__}, "
        f"{platform.machine()}",
        "",
        f"N = {res.sync_n}{'':<20}{'best env-steps/s':>18}{'median':>14}",
        f"{'SyncVectorEnv(FunnelArm-v0)':<28}{sb:>18,.0f}{sm:>14,.0f}",
        f"{'FunnelArmVectorEnv':<28}{vb:>18,.0f}{vm:>14,.0f}",
        f"ratio vector / sync: best {rb:.1f}x, median {rm:.1f}x (goal >= {SYNC_GOAL:g}x: "
        f"{'met' if min(rb, rm) >= SYNC_GOAL else 'NOT met'})",
    ]
    if res.numpy_at_sync_n:
        nb, nm = _bm(res.numpy_at_sync_n)
        lines += [
            f"{'  numpy backend':<28}{nb:>18,.0f}{nm:>14,.0f}",
            f"ratio numpy backend / sync: best {nb / sb:.1f}x, median {nm / sm:.1f}x",
        ]
    if res.parts_us:
        lines.append(
            f"N = {res.sync_n}, us per call: "
            + ", ".join(f"{name} {us:.1f}" for name, us in res.parts_us.items())
            + " (best of 3 x 200 calls)"
        )
    lines += [
        "",
        f"single gym.make('FunnelArm-v0'): best {s1b:,.0f} steps/s, median {s1m:,.0f}",
        f"{'N':>6}{'best env-steps/s':>18}{'median':>14}{'us/batch step':>15}{'x single':>10}{'peak MiB':>10}",
    ]
    for n, rates in res.rates.items():
        b, m = _bm(rates)
        lines.append(f"{n:>6}{b:>18,.0f}{m:>14,.0f}{n / b * 1e6:>15.1f}{b / s1b:>10.1f}{res.peak_mib[n]:>10.1f}")
    lines.append(f"(SyncVectorEnv at N = {res.sync_n}: peak {res.sync_peak_mib:.1f} MiB)")
    if 4096 in res.rates:
        b, m = _bm(res.rates[4096])
        lines.append(
            f"N = 4096: best {b:.3g}, median {m:.3g} env-steps/s (goal >= {RATE_GOAL:.0e}: "
            f"{'met' if min(b, m) >= RATE_GOAL else 'NOT met'})"
        )
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    lines.append(f"process peak RSS {rss:.0f} MiB")
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``funnel-arm bench-vector``."""
    from funnel_env.backends import BACKENDS

    parser.add_argument(
        "--repeats", type=int_at_least(1), default=3, help="interleaved repeats of every timing (default 3)"
    )
    parser.add_argument(
        "--seconds", type=finite_float(0.0), default=1.0, help="approximate length of one timing (default 1)"
    )
    parser.add_argument(
        "--sync-n", type=int_at_least(1), default=256, help="N of the SyncVectorEnv comparison (default 256)"
    )
    parser.add_argument(
        "--sizes",
        type=int_at_least(1),
        nargs="+",
        default=list(SIZES),
        help="N of the rate table (default 1 64 1024 4096)",
    )
    parser.add_argument("--seed", type=int_at_least(0), default=0, help="seed of the actions and resets (default 0)")
    parser.add_argument("--scenario", default="paper", help="FunnelArm-v0 scenario (default paper)")
    parser.add_argument(
        "--backend",
        choices=BACKENDS,
        default="auto",
        help="integrator of the vector env: auto (default), numba or numpy",
    )


def run(args: argparse.Namespace) -> int:
    """Run the benchmark and print the report."""
    try:
        from funnel_env.scenarios import get_scenario

        try:
            get_scenario(args.scenario)
        except ValueError as exc:
            raise ValueError(f"--scenario: {exc}") from None
        if args.backend == "numba":
            require_extra("numba", what="--backend numba")
        res = benchmark(
            tuple(args.sizes), args.sync_n, args.seconds, args.repeats, args.seed, args.scenario, args.backend
        )
    except (ValueError, ImportError) as exc:
        print(f"funnel-arm bench-vector: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    print(describe())
    print(format_report(res))
    return 0


def main(argv: list[str] | None = None) -> int:
    """Stand-alone entry point (``python -m benchmarks.bench_vector``, ``benchmarks/bench_vector.py``)."""
    parser = argparse.ArgumentParser(prog="bench_vector", description=(__doc__ or "").splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
