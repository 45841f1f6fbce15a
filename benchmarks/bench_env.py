"""FunnelArm-v0 vs Acrobot-v1 steps per second (the same as ``funnel-arm bench``).

Usage: ``python benchmarks/bench_env.py --steps 20000 --repeats 7``.
"""

import sys

from funnel_env.bench import main

if __name__ == "__main__":
    sys.exit(main())
