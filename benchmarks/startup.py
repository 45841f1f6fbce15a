"""What the first vector env costs a fresh process, per backend: time to build it, first step, memory.

Each backend runs in its own new Python process (``gym.make_vec("FunnelArm-v0", num_envs=8,
vectorization_mode="vector_entry_point", backend=...)``), which prints: the import of ``funnel_env``,
building the env (for numba: importing numba), the reset and first step (for numba: compiling the loops
over the arms; the one-arm functions come from numba's disk cache once it is warm), a second step, and
the process's peak RSS. Usage: ``python benchmarks/startup.py`` (run it twice: the first run on a new
checkout also fills numba's cache).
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


def main() -> int:
    for backend in ("numpy", "numba"):
        done = subprocess.run([sys.executable, "-c", CHILD, backend], capture_output=True, text=True)
        print(done.stdout.strip() or f"{backend}: failed\n{done.stderr.strip()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
