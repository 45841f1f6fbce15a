"""Episode metrics that every comparison reports (see the docs, RL agents and results).

They are computed from what the environment reports at each control step (its ``info``): the time,
the tracking error ``y - y_ref``, the funnel ratio ``phi0 |y - y_ref|``, the margin ``cos beta - 2/3``
and the applied torque ``u``. :func:`summarize` works on arrays; :class:`EpisodeRecorder` collects the
``info`` dicts of one episode and summarises them. :func:`cpu_stats` gives the cost of a controller per
control step (:data:`TIMING_COLUMNS`), the one kind of column that differs from run to run.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

__all__ = [
    "summarize",
    "EpisodeRecorder",
    "aggregate",
    "cpu_stats",
    "without_timing",
    "METRIC_KEYS",
    "SHIELD_KEYS",
    "TIMING_COLUMNS",
]

METRIC_KEYS = (
    "steps",
    "t_end",
    "completed",
    "rms_error",
    "max_abs_error",
    "final_abs_error",
    "violations",
    "violation_fraction",
    "first_violation_time",
    "max_funnel_ratio",
    "min_beta_margin",
    "left_B",
    "effort",
    "max_abs_u",
    "tv_per_s",
    "success",
)


SHIELD_KEYS = ("intervention_fraction", "mean_correction")
"""Per-episode metrics of a policy behind a residual or a safety filter (absent otherwise): the fraction
of steps on which the shield changed the agent's torque, and the mean ``|u_applied - u_agent|`` (N m)."""

TIMING_COLUMNS = ("cpu_us_median", "cpu_us_p99")
"""The cost of a controller: median and 99th percentile of its CPU time per control step and environment, in µs
(:func:`cpu_stats`). They are measurements of the machine, not results of the benchmark: they differ from run to
run, so every check that two runs' results are equal leaves them out (:func:`without_timing`)."""


def cpu_stats(cpu_us: ArrayLike) -> dict[str, float | None]:
    """:data:`TIMING_COLUMNS` of a controller's CPU times per control step.

    Parameters
    ----------
    cpu_us : array_like
        CPU time of each control step per environment, µs (a batched policy's batch time divided by its batch
        size); NaN entries (no measurement) are left out.

    Returns
    -------
    dict
        ``cpu_us_median`` and ``cpu_us_p99`` (None for no measurement).
    """
    c = np.asarray(cpu_us, dtype=float).reshape(-1)
    c = c[np.isfinite(c)]
    if c.size == 0:
        return dict.fromkeys(TIMING_COLUMNS)
    return {"cpu_us_median": float(np.median(c)), "cpu_us_p99": float(np.percentile(c, 99))}


def without_timing(row: dict[str, Any]) -> dict[str, Any]:
    """``row`` without the :data:`TIMING_COLUMNS` (what two runs of the same results agree on)."""
    return {k: v for k, v in row.items() if k not in TIMING_COLUMNS}


def summarize(
    t: ArrayLike,
    error: ArrayLike,
    funnel_ratio: ArrayLike,
    beta_margin: ArrayLike,
    u: ArrayLike,
    dt: float,
    horizon: float,
) -> dict[str, Any]:
    """Metrics of one episode from its per-step records.

    Parameters
    ----------
    t, error, funnel_ratio, beta_margin : array_like, shape (n,)
        At each control step after the initial state (``info`` of ``step``): time, ``y - y_ref``,
        ``phi0 |y - y_ref|`` and ``cos beta - 2/3``.
    u : array_like, shape (n,)
        Torque applied over the step that led to each record (held for ``dt``).
    dt : float
        Control period (for the effort integral of the held torque, sum u**2 dt).
    horizon : float
        Episode length; the episode counts as completed if it reached it.

    Returns
    -------
    dict
        ``steps``, ``t_end``, ``completed``, ``rms_error``, ``max_abs_error``, ``final_abs_error``,
        ``violations`` (count of steps with funnel_ratio >= 1), ``violation_fraction`` (of the steps
        taken), ``first_violation_time`` (None if none), ``max_funnel_ratio``, ``min_beta_margin``,
        ``left_B`` (margin <= 0 at some step), ``effort`` (integral of u**2), ``max_abs_u``, ``tv_per_s``
        (the torque's total variation per second, sum |u[k+1] - u[k]| / (n dt), N m/s: chatter) and
        ``success`` (completed, no violation, beta in B throughout).
    """
    t = np.asarray(t, dtype=float)
    e = np.asarray(error, dtype=float)
    r = np.asarray(funnel_ratio, dtype=float)
    m = np.asarray(beta_margin, dtype=float)
    u = np.asarray(u, dtype=float)
    n = len(t)
    if not (len(e) == len(r) == len(m) == len(u) == n):
        raise ValueError("t, error, funnel_ratio, beta_margin and u must have equal lengths")
    if n == 0:
        raise ValueError("an episode needs at least one step to be summarised")
    viol = ~(r < 1.0)  # NaN counts as a violation
    nviol = int(viol.sum())
    t_end = float(t[-1])
    completed = bool(t_end >= horizon - 1e-9 * max(1.0, horizon))
    left = bool(np.any(~(m > 0.0)))
    with np.errstate(invalid="ignore", over="ignore"):
        out = {
            "steps": n,
            "t_end": t_end,
            "completed": completed,
            "rms_error": float(np.sqrt(np.mean(e * e))),
            "max_abs_error": float(np.max(np.abs(e))),
            "final_abs_error": float(abs(e[-1])),
            "violations": nviol,
            "violation_fraction": nviol / n,
            "first_violation_time": float(t[np.argmax(viol)]) if nviol else None,
            "max_funnel_ratio": float(np.max(r)),
            "min_beta_margin": float(np.min(m)),
            "left_B": left,
            "effort": float(np.sum(u * u) * dt),
            "max_abs_u": float(np.max(np.abs(u))),
            "tv_per_s": float(np.sum(np.abs(np.diff(u))) / (n * dt)),
        }
    out["success"] = bool(completed and nviol == 0 and not left)
    return out


class EpisodeRecorder:
    """Collects the ``info`` dicts of one FunnelArm episode and summarises them.

    Examples
    --------
    >>> rec = EpisodeRecorder(dt=env.unwrapped.dt, horizon=env.unwrapped.horizon)  # doctest: +SKIP
    >>> obs, info = env.reset(seed=0); done = False                                 # doctest: +SKIP
    >>> while not done:                                                             # doctest: +SKIP
    ...     obs, r, term, trunc, info = env.step(policy(obs)); rec.add(info); done = term or trunc
    >>> rec.summary()                                                               # doctest: +SKIP
    """

    _FIELDS = ("t", "error", "funnel_ratio", "beta_margin", "u")

    def __init__(self, dt: float, horizon: float) -> None:
        self.dt = dt
        self.horizon = horizon
        self.records: dict[str, list[float]] = {k: [] for k in self._FIELDS}

    def add(self, info: dict[str, Any]) -> None:
        """Record the ``info`` of one ``step``."""
        for k in self._FIELDS:
            self.records[k].append(float(info[k]))

    def summary(self) -> dict[str, Any]:
        """The metrics of :func:`summarize` over what was recorded."""
        r = self.records
        return summarize(r["t"], r["error"], r["funnel_ratio"], r["beta_margin"], r["u"], self.dt, self.horizon)


def aggregate(episodes: list[dict[str, Any]], cpu_us: ArrayLike | None = None) -> dict[str, Any]:
    """Mean over episodes of each numeric metric (and ``<key>_std``), rates for the booleans.

    ``first_violation_time`` is averaged over the episodes that had one (None if none had);
    ``success_rate`` is the fraction of successful episodes. A metric that some episodes lack (None or absent:
    read from a file written before it existed) is averaged over those that have it (None if none has).

    Parameters
    ----------
    episodes : list of dict
        Per-episode metrics (:func:`summarize`).
    cpu_us : array_like, optional
        Every CPU time per control step and environment of the episodes (µs): the :data:`TIMING_COLUMNS` are
        their median and 99th percentile. Without, the median over the episodes of each episode's own
        ``cpu_us_median`` and ``cpu_us_p99`` (None if an episode has none).
    """
    if not episodes:
        raise ValueError("aggregate needs at least one episode")
    out: dict[str, Any] = {"episodes": len(episodes)}
    for k in METRIC_KEYS:
        vals: list[Any] = [ep.get(k) for ep in episodes]
        if k == "first_violation_time" or (None in vals and not any(isinstance(x, bool) for x in vals)):
            v = [x for x in vals if x is not None]
            out[k] = float(np.mean(v)) if v else None
            if k != "first_violation_time":
                out[k + "_std"] = float(np.std(v)) if v else None
        elif isinstance(vals[0], bool):
            out[k + "_rate" if k != "left_B" else "left_B_rate"] = float(np.mean(vals))
        else:
            arr = np.asarray(vals, dtype=float)
            out[k] = float(np.mean(arr))
            out[k + "_std"] = float(np.std(arr))
    out["success_rate"] = out.pop("success_rate")
    out["max_funnel_ratio_max"] = float(np.max([ep["max_funnel_ratio"] for ep in episodes]))
    out["min_beta_margin_min"] = float(np.min([ep["min_beta_margin"] for ep in episodes]))
    if not math.isfinite(out["rms_error"]):
        out["rms_error"] = float("nan")
    for k in SHIELD_KEYS:  # recorded only behind a residual or a safety filter
        vals = [ep[k] for ep in episodes if ep.get(k) is not None]
        out[k] = float(np.mean(vals)) if vals else None
    if cpu_us is not None:
        out.update(cpu_stats(cpu_us))
    else:
        for k in TIMING_COLUMNS:
            times: list[Any] = [ep.get(k) for ep in episodes]
            out[k] = float(np.median(times)) if all(v is not None for v in times) else None
    return out
