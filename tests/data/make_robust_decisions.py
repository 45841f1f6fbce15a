"""Write ``robust_decisions.json``: the robust filters' decisions over random agents' episodes, one digest per step.

``tests/baselines/safety/test_backups.py::test_the_robust_filters_give_the_recorded_decisions`` checks that
``robust`` and
``robust-single`` still give them bit for bit (a change of the look-ahead's order of work, or of its glue, must
not change a decision). Per filter and scenario (``random``, ``mismatch``): a uniformly random torque agent
(``numpy.random.default_rng(7)``) behind the filter on :class:`~funnel_env.vector.FunnelArmVectorEnv` of 16
sub-environments reset with the seeds ``3000000 + i``, one full episode; per control step the SHA-256 of the
applied actions, ``intervened`` and the filter's details (:data:`KEYS` of ``filter.last``), and the filter's
``exit_counts`` at the end. Run ``python tests/data/make_robust_decisions.py`` (with the project on
``PYTHONPATH``) only where the decisions are meant to change.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import funnel_env  # noqa: F401 - pins the numerics (funnel_env.numerics) before numpy loads

# isort: split
import numpy as np

FIXTURE = Path(__file__).with_name("robust_decisions.json")
KEYS = ("u_in", "u", "u23", "code", "verified", "violation_time", "code_fallback", "ratios", "fallback", "backup")
"""The details of each step that enter the digest (with the applied action and ``intervened``)."""
RUNS = tuple((name, scenario) for name in ("robust", "robust-single") for scenario in ("random", "mismatch"))


def decisions(name: str, scenario: str, n: int = 16, seed: int = 3_000_000, agent_seed: int = 7) -> dict:
    """``{"steps": [digest per control step], "exit_counts": {...}}`` of filter ``name`` on ``scenario``."""
    from baselines.safety import make_filter
    from funnel_env.vector import FunnelArmVectorEnv

    venv = FunnelArmVectorEnv(n, scenario=scenario)
    filt = make_filter(name, venv.task)
    obs, _ = venv.reset(seed=seed)
    rng = np.random.default_rng(agent_seed)
    steps = []
    for _ in range(venv.n_steps):
        act, intervened = filt.certify(obs, rng.uniform(-venv.u_max, venv.u_max, (n, 1)))
        h = hashlib.sha256()
        for v in (act, intervened, *(filt.last[key] for key in KEYS)):
            v = np.asarray(v)
            h.update("|".join(map(str, v.ravel())).encode() if v.dtype == object else np.ascontiguousarray(v).tobytes())
        steps.append(h.hexdigest()[:16])
        obs, *_ = venv.step(act)
    return {"steps": steps, "exit_counts": {k: int(v) for k, v in filt.exit_counts.items()}}


def main() -> None:
    out = {f"{name}/{scenario}": decisions(name, scenario) for name, scenario in RUNS}
    FIXTURE.write_text(json.dumps(out, indent=0) + "\n")
    print(f"wrote {FIXTURE}")


if __name__ == "__main__":
    main()
