"""How close fixed-step integrators stay to a tight DOP853 solution over the paper episode.

The set-up of ``tests/funnel_env/test_env.py::test_integrator_within_1e8_of_dop853_over_the_paper_episode``:
torques U[-5, 5] N m (seed 2021) held over each 0.01 s, the paper's plant and disturbance; the
reference is scipy's DOP853 at rtol 1e-13, atol 1e-15 from each step's start. Printed: the max state
error of the env's integrator (one Dormand-Prince 5 step per 0.01 s) and, for comparison, of classical
RK4 (one and two steps) and of Fehlberg's 5-stage fourth-order formula, all written as Butcher tableaus
here; then the env's errors over 0.64 s at h = 0.04, 0.02, 0.01 and their ratios (fifth order: 32).

Usage: ``python benchmarks/integrator_accuracy.py`` (a few seconds).
"""

from __future__ import annotations

import numpy as np
from scipy.integrate import solve_ivp

from funnel_env.disturbances import paper_disturbance
from funnel_env.dynamics import DP5_A, DP5_B, DP5_C, dopri5_step, state_derivative
from funnel_env.params import PAPER_PARAMS

TABLEAUS = {
    "Dormand-Prince 5 (the env)": (DP5_C, DP5_A, DP5_B),
    "classical RK4": ((0, 0.5, 0.5, 1), ((), (0.5,), (0, 0.5), (0, 0, 1)), (1 / 6, 1 / 3, 1 / 3, 1 / 6)),
    "Fehlberg 4 (5 stages)": (
        (0, 1 / 4, 3 / 8, 12 / 13, 1),
        (
            (),
            (1 / 4,),
            (3 / 32, 9 / 32),
            (1932 / 2197, -7200 / 2197, 7296 / 2197),
            (439 / 216, -8, 3680 / 513, -845 / 4104),
        ),
        (25 / 216, 0, 1408 / 2565, 2197 / 4104, -1 / 5),
    ),
}


def rk_step(f, t, x, h, tableau):
    """One explicit Runge-Kutta step of ``x' = f(t, x)`` with the ``(c, A, b)`` tableau."""
    c, A, b = tableau
    K = []
    for i, ci in enumerate(c):
        xi = x + h * sum(a * k for a, k in zip(A[i], K, strict=False)) if i else x
        K.append(f(t + ci * h, xi))
    return x + h * sum(bi * k for bi, k in zip(b, K, strict=True))


def main() -> None:
    p, dist, dt = PAPER_PARAMS, paper_disturbance(), 0.01
    torques = np.random.default_rng(2021).uniform(-5.0, 5.0, size=300)
    ref, x = [], np.zeros(4)
    for k, u in enumerate(torques):
        x = solve_ivp(
            lambda t, z, u=u: state_derivative(p, z, u + dist(t)),
            (k * dt, (k + 1) * dt),
            x,
            method="DOP853",
            rtol=1e-13,
            atol=1e-15,
        ).y[:, -1]
        ref.append(x)
    print("max state error over the paper episode (300 steps of 0.01 s):")
    for name, tab in TABLEAUS.items():
        for sub in (1, 2) if name == "classical RK4" else (1,):
            x, worst, h = np.zeros(4), 0.0, dt / sub
            for k, u in enumerate(torques):
                for s in range(sub):
                    x = rk_step(lambda t, z, u=u: state_derivative(p, z, u + dist(t)), k * dt + s * h, x, h, tab)
                worst = max(worst, float(np.max(np.abs(x - ref[k]))))
            evals = len(tab[0]) * sub
            print(f"  {name:<28} x{sub}: {worst:.2e}  ({evals} evaluations of (5) per step)")
    x0, u, T = (0.1, -0.2, 0.5, 1.0), 1.5, 0.64
    end = solve_ivp(
        lambda t, z: state_derivative(p, z, u + dist(t)), (0, T), x0, method="DOP853", rtol=1e-13, atol=1e-15
    )
    errors = [
        float(np.max(np.abs(np.array(dopri5_step(p, x0, u, dist, 0.0, T, n)) - end.y[:, -1]))) for n in (16, 32, 64)
    ]
    print("dopri5_step over 0.64 s, h = 0.04, 0.02, 0.01: " + ", ".join(f"{e:.3e}" for e in errors))
    print(f"ratios when h is halved: {errors[0] / errors[1]:.1f}, {errors[1] / errors[2]:.1f} (fifth order: 32)")


if __name__ == "__main__":
    main()
