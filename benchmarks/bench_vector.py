"""FunnelArmVectorEnv vs SyncVectorEnv and env-steps/s at N = 1, 64, 1024, 4096 (= ``funnel-arm bench-vector``).

Usage: ``python benchmarks/bench_vector.py --repeats 3 --seconds 1``.
"""

import sys

from funnel_env.vector_bench import main

if __name__ == "__main__":
    sys.exit(main())
