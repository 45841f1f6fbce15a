"""What the first vector env and the first safety-filter check cost a fresh process: time and memory.

Each backend runs in its own new Python process (``gym.make_vec("FunnelArm-v0", num_envs=8,
vectorization_mode="vector_entry_point", backend=...)``), which prints: the import of ``funnel_env``,
building the env (for numba: importing numba), the reset and first step (for numba: compiling the loops
over the arms; the one-arm functions come from numba's disk cache once it is warm), a second step, and
the process's peak RSS. Then the safety filters' look-ahead (numba): the first ``certify`` of the
``predictive`` filter in a new process, once with the kernel cache of :mod:`funnel_env.jitcache` (warm:
the kernels load from disk; cold: the process compiles them and fills the cache) and once with
``FUNNEL_ARM_CACHE_DIR=off`` (compiled in memory, as every process did without the cache), with their
ratio. Usage: ``python benchmarks/startup.py`` (run it twice: the first run on a new checkout also
fills numba's caches).
"""

from __future__ import annotations

import subprocess
import sys

CHILD = """
import resource, sys, time
t0 = time.perf_counter()
import numpy as np, gymnasium as gym, funnel_env
t1 = time.perf_counter()
env = gym.make_vec("FunnelArm-v0", num_envs=8, vectorization_mode="vector_entry_point", backend=sys.argv[1])
t2 = time.perf_counter()
env.reset(seed=0)
env.step(np.zeros((8, 1)))
t3 = time.perf_counter()
env.step(np.zeros((8, 1)))
t4 = time.perf_counter()
rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
print(f"{env.unwrapped.backend:<6} import funnel_env {t1 - t0:.2f} s, build {t2 - t1:.2f} s, "
      f"reset + first step {t3 - t2:.2f} s, second step {1e6 * (t4 - t3):.0f} us, peak RSS {rss:.0f} MiB")
"""

FILTER_CHILD = """
import time
t0 = time.perf_counter()
import numpy as np
from baselines.safety import make_filter
from baselines.safety import lookahead as la
from funnel_env.vector import FunnelArmVectorEnv
venv = FunnelArmVectorEnv(8, scenario="random")
obs, _ = venv.reset(seed=0)
venv.step(np.zeros((8, 1)))
filt = make_filter("predictive", venv.task)
t1 = time.perf_counter()
filt.certify(obs, np.full((8, 1), 0.5))
t2 = time.perf_counter()
filt.certify(obs, np.full((8, 1), 0.5))
t3 = time.perf_counter()
hits = sum(la._NUMBA["lock"].stats.cache_hits.values())
print(f"{t2 - t1:.3f} {1e3 * (t3 - t2):.2f} {hits}")
"""


def _filter_start(cache: str | None) -> tuple[float, float, int] | str:
    import os

    env = dict(os.environ)
    if cache is not None:
        env["FUNNEL_ARM_CACHE_DIR"] = cache
    done = subprocess.run([sys.executable, "-c", FILTER_CHILD], capture_output=True, text=True, env=env)
    if done.returncode != 0:
        return done.stderr.strip().splitlines()[-1] if done.stderr.strip() else "failed"
    first, second, hits = done.stdout.split()
    return float(first), float(second), int(hits)


def main() -> int:
    for backend in ("numpy", "numba"):
        done = subprocess.run([sys.executable, "-c", CHILD, backend], capture_output=True, text=True)
        print(done.stdout.strip() or f"{backend}: failed\n{done.stderr.strip()}")
    try:
        import numba  # noqa: F401
    except ImportError:
        print("filter: numba is not installed (pip install 'funnel-arm[fast]'): the look-ahead runs in numpy")
        return 0
    cached, off = _filter_start(None), _filter_start("off")
    if isinstance(cached, str) or isinstance(off, str):
        print(f"filter: failed ({cached if isinstance(cached, str) else off})")
        return 1
    how = "loaded from the disk cache" if cached[2] else "compiled, the cache filled: run again for the warm figure"
    print(
        f"filter: first predictive check (N = 8) {cached[0]:.2f} s with the kernel cache ({how}), "
        f"{off[0]:.2f} s with FUNNEL_ARM_CACHE_DIR=off (compiled in memory): {off[0] / cached[0]:.0f}x; "
        f"second check {cached[1]:.2f} ms and {off[1]:.2f} ms"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
